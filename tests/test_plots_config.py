"""Plots of several stations in the config (config ``plots``, docs/plots.md)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from snakemake.utils import validate

from cubeseg.config import resolve_config
from cubeseg.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SCHEMA = str(REPO / "workflow" / "schemas" / "config.schema.yaml")


def _validated(**overrides: dict) -> dict:
    cfg = {
        "scans": {},
        "photos": {"s": {"synthetic": {"seed": 9}}},
        "datasets": {"d": {"photos": "s"}},
        **overrides,
    }
    validate(cfg, SCHEMA)
    return cfg


def test_the_shipped_multistation_config_resolves_into_stations() -> None:
    cfg = yaml.safe_load((REPO / "config" / "multistation.yaml").read_text())
    validate(cfg, SCHEMA)
    resolved = resolve_config(cfg)
    assert list(resolved.plots) == ["mplot1", "mplot2", "mplot2m"]
    assert resolved.plots["mplot2m"].merged_of == "mplot2"
    plot = resolved.plots["mplot1"]
    assert plot.stations == tuple(f"mplot1_{i}" for i in range(5)) and plot.synthetic
    station = resolved.scans["mplot1_1"].settings
    assert station["frame"] == "plot" and station["station_xy_m"] == [10.0, 0.0]
    assert "stations_xy_m" not in station and station["seed"] == 21
    assert resolved.plot_of("mplot2_3") == "mplot2" and resolved.plot_of("nope") is None
    # a plot is held out whole: two plots make the held-out regime possible
    assert "dataset2_self" in resolved.self_models


def test_a_plot_of_registered_files_keeps_its_stations_and_centre(tmp_path: Path) -> None:
    scans = {n: {"path": str(tmp_path / f"{n}.laz"), "origin": [i, 0, 1.5]}
             for i, n in enumerate(["a", "b", "c"])}  # fmt: skip
    cfg = _validated(scans=scans, plots={"p": {"stations": ["b", "a"], "centre": [1, 2, 0]}})
    resolved = resolve_config(cfg)
    assert resolved.plots["p"].stations == ("b", "a")
    assert resolved.plots["p"].centre == (1.0, 2.0, 0.0)
    assert resolved.plot_of("c") is None


@pytest.mark.parametrize(
    ("plots", "message"),
    [
        ({"p": {"stations": ["a", "a"]}}, r"plots\.p\.stations: 'a' is listed twice"),
        ({"p": {"stations": ["a", "x"]}}, r"plots\.p\.stations: no scan named 'x'"),
        ({"p": {"stations": ["a", "nopose"]}}, r"scan 'nopose' .* has no pose.*scans\.nopose\.origin"),
        ({"p": {"stations": ["a", "b"]}, "q": {"stations": ["b", "c"]}},
         r"plots\.q: station 'b' is already a station of plot 'p'"),
        ({"a": {"stations": ["b", "c"]}}, r"plots\.a: the name 'a' is taken"),
        ({"p": {"stations": ["a", "own"]}}, r"synthetic scan 'own' is written in its own scanner frame"),
    ],
)  # fmt: skip
def test_bad_plots_are_refused_before_any_job(tmp_path: Path, plots: dict, message: str) -> None:
    scans = {n: {"path": str(tmp_path / f"{n}.laz"), "origin": [0, 0, 0]} for n in "abc"}
    scans["nopose"] = {"path": str(tmp_path / "nopose.laz")}
    scans["own"] = {"synthetic": {"seed": 3}}
    cfg = _validated(scans=scans, plots=plots)
    with pytest.raises(ConfigError, match=message):
        resolve_config(cfg)


def test_synthetic_stations_must_stand_apart_and_not_take_a_scans_name() -> None:
    same = {"seed": 1, "stations_xy_m": [[0, 0], [5, 5], [5, 5]]}
    with pytest.raises(ConfigError, match=r"station 2 at \[5, 5\] stands where an earlier"):
        resolve_config(_validated(plots={"p": {"synthetic": same}}))
    taken = {"seed": 1, "stations_xy_m": [[0, 0], [5, 5]]}
    cfg = _validated(scans={"p_1": {"synthetic": {"seed": 2}}}, plots={"p": {"synthetic": taken}})
    with pytest.raises(ConfigError, match=r"takes the name 'p_1', which scans already has"):
        resolve_config(cfg)


def test_the_schema_refuses_a_one_station_plot_and_station_keys_of_a_synthetic_plot() -> None:
    from snakemake.exceptions import WorkflowError

    with pytest.raises(WorkflowError):
        _validated(plots={"p": {"synthetic": {"seed": 1, "stations_xy_m": [[0, 0]]}}})
    with pytest.raises(WorkflowError):
        _validated(plots={"p": {"synthetic": {"seed": 1, "frame": "scanner",
                                              "stations_xy_m": [[0, 0], [1, 1]]}}})  # fmt: skip


def test_a_merged_cloud_becomes_one_scan_per_viewpoint(tmp_path: Path) -> None:
    cloud = tmp_path / "merged.laz"
    cfg = _validated(plots={"m": {"merged": {"path": str(cloud), "viewpoints": 3}}})
    resolved = resolve_config(cfg)
    plot = resolved.plots["m"]
    assert plot.stations == ("m_v0", "m_v1", "m_v2") and plot.merged == str(cloud)
    assert {resolved.scans[s].path for s in plot.stations} == {str(cloud)}
    assert resolved.plot_of("m_v2") == "m"


def test_the_merged_twin_of_a_plot_is_held_out_with_it() -> None:
    cfg = yaml.safe_load((REPO / "config" / "multistation.yaml").read_text())
    cfg["plots"]["twin"] = {"merged": {"plot": "mplot1", "viewpoints": 2}}
    validate(cfg, SCHEMA)
    resolved = resolve_config(cfg)
    assert resolved.plots["twin"].merged == "results/plots/mplot1.merged.laz"
    assert resolved.plots["twin"].merged_of == "mplot1"


@pytest.mark.parametrize(
    ("merged", "message"),
    [
        ({"plot": "nope"}, r"plots\.m\.merged\.plot: no plot of stations named 'nope'"),
        ({"path": "cloud.e57"}, r"plots\.m\.merged\.path: 'cloud\.e57' is not a LAS/LAZ file"),
    ],
)
def test_bad_merged_clouds_are_refused(merged: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        resolve_config(_validated(plots={"m": {"merged": merged}}))
