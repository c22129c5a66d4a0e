"""The config schema and its resolution into scans, photo sets and datasets."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

from cubeseg.config import RESERVED_NAMES, resolve_config
from cubeseg.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SCHEMA = str(REPO / "workflow" / "schemas" / "config.schema.yaml")


def load(name: str) -> dict:
    return yaml.safe_load((REPO / "config" / name).read_text())


@pytest.mark.parametrize(
    "name",
    ["config.yaml", "test.yaml", "paper.yaml", "multistation.yaml", "validation_multistation.yaml"],
)
def test_shipped_configs_validate(name: str) -> None:
    cfg = load(name)
    validate(cfg, SCHEMA)
    resolved = resolve_config(cfg)
    assert resolved.scans and resolved.photos and resolved.datasets


def test_a_seed_alone_is_a_valid_scan_and_defaults_are_filled() -> None:
    cfg = {
        "scans": {"p": {"synthetic": {"seed": 3}}},
        "photos": {"s": {"synthetic": {"seed": 9}}},
        "datasets": {"d": {"photos": "s"}},
    }
    validate(cfg, SCHEMA)
    syn = cfg["scans"]["p"]["synthetic"]
    assert syn["angular_step_deg"] == pytest.approx(0.1)
    assert syn["vertical_fov_deg"] == [-40, 60]
    assert cfg["projection"]["face_size"] == 512
    assert cfg["projection"]["faces"] == ["px", "py", "nx", "ny"]
    assert cfg["model"]["train_size"] == 224
    assert cfg["reprojection"]["mode"] == "depth"
    assert cfg["evaluation"]["detection_range_m"] == pytest.approx(15.0)
    assert cfg["photos"]["s"]["synthetic"]["count"] == 150


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"scans": {"p": {"synthetic": {"seed": "one"}}}}, r"'one' is not of type 'integer'"),
        ({"scans": {"p": {"synthetic": {"seed": 1, "sead": 2}}}}, r"'sead' was unexpected"),
        ({"projection": {"face_siz": 64}}, r"'face_siz' was unexpected"),
        ({"projection": {"faces": ["px", "up"]}}, r"'up' is not one of"),
        ({"model": {"train_size": 100}}, r"100 is not a multiple of 32"),
        ({"scans": {"../escape": {"synthetic": {"seed": 1}}}}, r"does not match"),
        ({"scans": {"a b": {"synthetic": {"seed": 1}}}}, r"does not match"),
        ({"datasets": {"d/x": {"photos": "s"}}}, r"does not match"),
        ({"scans": {"p": {"synthetic": {"seed": 1}, "path": "x.laz"}}}, r"not valid under any"),
        ({"scans": {"p": {"origin": [0, 0, 0]}}}, r"not valid under any"),
        ({"reprojection": {"mode": "nearest"}}, r"'nearest' is not one of"),
        ({"reprojection": {"las_classes": {"stem": 2}}}, r"should not be valid under"),
        ({"reprojection": {"las_classes": {"stem_legacy": 64}}}, r"64 is greater than"),
        ({"bogus": 1}, r"'bogus' was unexpected"),
    ],
)
def test_schema_rejects_bad_configs_naming_the_key(patch: dict, message: str) -> None:
    cfg = {
        "scans": {"p": {"synthetic": {"seed": 1}}},
        "photos": {"s": {"synthetic": {"seed": 9}}},
        "datasets": {"d": {"photos": "s"}},
    }
    cfg.update(copy.deepcopy(patch))
    with pytest.raises(WorkflowError, match=message):
        validate(cfg, SCHEMA)


def _validated(**overrides: dict) -> dict:
    cfg = {
        "scans": {"p": {"synthetic": {"seed": 1}}},
        "photos": {"s": {"synthetic": {"seed": 9}}},
        "datasets": {"d": {"photos": "s"}},
        **overrides,
    }
    validate(cfg, SCHEMA)
    return cfg


def test_resolve_expands_multi_scan_files(tmp_path: Path) -> None:
    e57 = tmp_path / "site.e57"
    e57.write_bytes(b"")
    cfg = _validated(scans={"site": {"path": str(e57)}, "one": {"path": str(e57), "scan_index": 1}})
    resolved = resolve_config(cfg, count_scans=lambda path: 3)
    assert list(resolved.scans) == ["site_0", "site_1", "site_2", "one"]
    assert resolved.scans["site_2"].settings["scan_index"] == 2
    assert resolved.scans["one"].settings["scan_index"] == 1
    assert resolved.scans["one"].kind == "file"


def test_resolve_rejects_unknown_extension_and_missing_photo_set(tmp_path: Path) -> None:
    cfg = _validated(scans={"x": {"path": "scan.xyz"}})
    with pytest.raises(ConfigError, match=r"unsupported extension '.xyz'.*\.e57"):
        resolve_config(cfg)
    cfg = _validated(datasets={"d": {"photos": "nope"}})
    with pytest.raises(ConfigError, match=r"no photo set named 'nope'"):
        resolve_config(cfg)


@pytest.mark.parametrize("name", ["all", "color_baseline", "3dfin"])
@pytest.mark.parametrize("group", ["scans", "datasets"])
def test_resolve_rejects_reserved_scan_and_dataset_names(group: str, name: str) -> None:
    entry = {"synthetic": {"seed": 1}} if group == "scans" else {"photos": "s"}
    cfg = _validated(**{group: {name: entry}})
    with pytest.raises(ConfigError, match=rf"{group}\.{name}: the name '{name}' is reserved for"):
        resolve_config(cfg)


def test_reserved_names_are_the_names_the_workflow_writes() -> None:
    from cubeseg.evaluation.tables import ALL as _ALL
    from cubeseg.peers.threedfin import PEER_NAME
    from cubeseg.segmentation.baseline import BASELINE_DATASET

    assert set(RESERVED_NAMES) == {_ALL, BASELINE_DATASET, PEER_NAME}


def _dry_run(tmp_path: Path, scans: str) -> subprocess.CompletedProcess:
    """``snakemake -n`` in tmp_path with a config of these scans (YAML flow mapping)."""
    cfg = tmp_path / "dry.yaml"
    cfg.write_text(
        f"scans: {scans}\n"
        "photos: {s: {synthetic: {seed: 2}}}\n"
        "datasets: {d: {photos: s}}\n"
    )
    return subprocess.run(
        [sys.executable, "-m", "snakemake", "-n", "-s", str(REPO / "Snakefile"), "-d", str(tmp_path),
         "--configfile", str(cfg), "--replace-workflow-config"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_reserved_scan_name_stops_the_workflow_before_any_job(tmp_path: Path) -> None:
    proc = _dry_run(tmp_path, "{all: {synthetic: {seed: 1}}}")
    assert proc.returncode != 0
    assert "scans.all: the name 'all' is reserved" in proc.stdout + proc.stderr
    assert not (tmp_path / "results").exists()


def test_an_input_in_the_workflows_own_results_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A scan inside results/, or a link elsewhere to one, would be overwritten or derived
    from itself by the same DAG."""
    monkeypatch.chdir(tmp_path)
    labeled = tmp_path / "results" / "labeled" / "dataset2" / "plot1.laz"
    labeled.parent.mkdir(parents=True)
    labeled.write_bytes(b"")
    (tmp_path / "mine.laz").symlink_to(labeled)
    for path in ("results/labeled/dataset2/plot1.laz", "mine.laz", str(labeled)):
        cfg = _validated(scans={"p": {"path": path}})
        with pytest.raises(ConfigError, match=r"scans\.p\.path: .* own output folder results/"):
            resolve_config(cfg)
    cfg = _validated(photos={"s": {"dir": "results/photos/conifers"}})
    with pytest.raises(ConfigError, match=r"photos\.s\.dir: .* own output folder"):
        resolve_config(cfg)
    (tmp_path / "elsewhere.laz").write_bytes(b"")
    resolve_config(_validated(scans={"p": {"path": "elsewhere.laz"}}))


def test_a_scan_in_results_stops_the_workflow_before_any_job(tmp_path: Path) -> None:
    scan = tmp_path / "results" / "scans" / "plot1.laz"
    scan.parent.mkdir(parents=True)
    scan.write_bytes(b"")
    proc = _dry_run(tmp_path, "{p: {path: results/scans/plot1.laz}}")
    assert proc.returncode != 0
    assert "scans.p.path: 'results/scans/plot1.laz' lies in the workflow's own output" in (
        proc.stdout + proc.stderr
    )
    assert sorted(p.name for p in (tmp_path / "results").rglob("*")) == ["plot1.laz", "scans"]


def test_resolve_reports_missing_multi_scan_file(tmp_path: Path) -> None:
    cfg = _validated(scans={"x": {"path": str(tmp_path / "absent.e57")}})
    with pytest.raises(ConfigError, match=r"does not exist"):
        resolve_config(cfg, count_scans=lambda path: 1)


def test_resolve_rejects_colliding_expanded_names(tmp_path: Path) -> None:
    e57 = tmp_path / "a.e57"
    e57.write_bytes(b"")
    cfg = _validated(scans={"a": {"path": str(e57)}, "a_1": {"synthetic": {"seed": 1}}})
    with pytest.raises(ConfigError, match=r"'a_1' is produced twice"):
        resolve_config(cfg, count_scans=lambda path: 2)


def _schema_keys(node: dict, prefix: str, defs: dict) -> list[str]:
    keys = []
    for name, sub in node.get("properties", {}).items():
        path = f"{prefix}.{name}" if prefix else name
        keys.append(path)
        if "$ref" in sub:
            sub = defs[sub["$ref"].split("/")[-1]]
        keys += _schema_keys(sub, path, defs)
        extra = sub.get("additionalProperties")
        if isinstance(extra, dict):
            if "$ref" in extra:
                extra = defs[extra["$ref"].split("/")[-1]]
            keys += _schema_keys(extra, f"{path}.NAME", defs)
    return keys


def test_config_readme_describes_every_key() -> None:
    schema = yaml.safe_load(Path(SCHEMA).read_text())
    readme = (REPO / "config" / "README.md").read_text()
    keys = _schema_keys(schema, "", schema["$defs"])
    assert len(keys) > 50
    missing = [k for k in keys if k.count(".") and f"`{k}`" not in readme]
    assert not missing, f"config/README.md does not describe: {missing}"


def test_las_classes_defaults_are_filled() -> None:
    cfg = _validated(reprojection={"las_classes": {"stem": 100}})
    assert cfg["reprojection"]["las_classes"] == {"enabled": True, "stem": 100, "stem_legacy": 5}
    assert _validated()["reprojection"]["las_classes"]["stem"] == 64


def test_self_trained_models_are_named_per_teacher_regime_and_round(
    caplog: pytest.LogCaptureFixture,
) -> None:
    two = {"a": {"synthetic": {"seed": 1}}, "b": {"synthetic": {"seed": 2}}}
    sets = {"plain": {"photos": "s"}, "aug": {"photos": "s", "augment": True}}
    cfg = _validated(scans=two, datasets=sets, selftrain={"regime": "both", "rounds": 2})
    models = resolve_config(cfg).self_models
    assert list(models) == ["aug_self", "aug_self2", "aug_self_td", "aug_self_td2"]
    assert models["aug_self2"].teacher == "aug_self" and models["aug_self2"].round == 2
    assert models["aug_self"].teacher == "aug" and models["aug_self_td"].regime == "transductive"
    # one scan: no held-out model, and a warning says why; the transductive one stays
    cfg = _validated(scans={"a": two["a"]}, datasets=sets, selftrain={"regime": "both"})
    assert list(resolve_config(cfg).self_models) == ["aug_self_td"]
    assert "held-out regime" in caplog.text
    cfg = _validated(scans=two, datasets=sets, selftrain={"teachers": ["nope"]})
    with pytest.raises(ConfigError, match="selftrain.teachers: no dataset named 'nope'"):
        resolve_config(cfg)
    cfg = _validated(scans=two, datasets={"plain": {"photos": "s"}})
    assert list(resolve_config(cfg).self_models) == ["plain_self"]  # no augmented dataset
    assert resolve_config(cfg).self_models["plain_self"].agree_with == ()  # no other dataset


def test_the_other_datasets_agree_with_the_teacher_unless_told() -> None:
    two = {"a": {"synthetic": {"seed": 1}}, "b": {"synthetic": {"seed": 2}}}
    sets = {"plain": {"photos": "s"}, "aug": {"photos": "s", "augment": True}}
    models = resolve_config(
        _validated(scans=two, datasets=sets, selftrain={"rounds": 2})
    ).self_models
    assert models["aug_self"].agree_with == ("plain",)
    assert models["aug_self2"].agree_with == ("plain",)  # every round, the first one's datasets
    alone = _validated(scans=two, datasets=sets, selftrain={"agree_with": []})
    assert resolve_config(alone).self_models["aug_self"].agree_with == ()
    bad = _validated(scans=two, datasets=sets, selftrain={"agree_with": ["nope"]})
    with pytest.raises(ConfigError, match="selftrain.agree_with: no dataset named 'nope'"):
        resolve_config(bad)
