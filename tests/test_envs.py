"""The conda environments of the rules (workflow/envs/) against pyproject.toml.

Every package an environment shares with pyproject.toml has pyproject's range; PyTorch is
only in the environment of the rules that import it; cubeseg itself comes from the
environment's post-deploy script, which installs it without dependencies from the folder
in CUBESEG_SOURCE (set by the Snakefile), so that nothing depends on the working directory.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet

REPO = Path(__file__).resolve().parents[1]
ENVS = REPO / "workflow" / "envs"
#: conda-forge's names of the PyPI packages that are named otherwise there.
CONDA_NAMES = {"pytorch": "torch", "matplotlib-base": "matplotlib", "lazrs-python": "lazrs"}
#: Packages of an environment that are not cubeseg's dependencies: the interpreter and
#: what builds cubeseg (the compiler, setuptools from [build-system]) and PDAL's engine.
BUILD_AND_TOOLS = {"python", "c-compiler", "setuptools", "pip", "pdal", "python-pdal"}
#: The rules whose scripts import PyTorch (cubeseg.segmentation.train, .infer and .selftrain).
TORCH_RULES = {"train", "infer", "selftrain"}


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _dependencies() -> dict[str, SpecifierSet]:
    reqs = [Requirement(r) for r in _pyproject()["project"]["dependencies"]]
    return {r.name.lower(): r.specifier for r in reqs}


def _env_packages(path: Path) -> dict[str, SpecifierSet]:
    """name -> range of every conda and pip package of an environment file."""
    env = yaml.safe_load(path.read_text())
    out: dict[str, SpecifierSet] = {}
    for dep in env["dependencies"]:
        if isinstance(dep, dict):
            for line in dep["pip"]:
                r = Requirement(line)
                out[r.name.lower()] = r.specifier
            continue
        name, _, spec = dep.partition(" ")
        out[CONDA_NAMES.get(name, name)] = SpecifierSet(spec.replace(" ", ""))
    return out


def _rule_envs() -> dict[str, str]:
    """rule name -> the environment files its conda directive can name."""
    out = {}
    for smk in sorted((REPO / "workflow" / "rules").glob("*.smk")):
        for block in re.split(r"\n(?=rule )", smk.read_text()):
            m = re.match(r"rule (\w+):", block)
            if m:
                out[m.group(1)] = " ".join(re.findall(r'"\.\./envs/([\w-]+\.yaml)"', block))
    return out


ENV_FILES = sorted(ENVS.glob("*.yaml"))


@pytest.mark.parametrize("env", ENV_FILES, ids=lambda p: p.name)
def test_ranges_are_pyproject_s(env: Path) -> None:
    deps = _dependencies()
    build = {Requirement(r).name: Requirement(r).specifier
             for r in _pyproject()["build-system"]["requires"]}  # fmt: skip
    for name, spec in _env_packages(env).items():
        if name == "python":
            assert spec == SpecifierSet(_pyproject()["project"]["requires-python"]), env.name
        elif name in build:
            assert spec == build[name], f"{env.name}: {name} {spec}, pyproject {build[name]}"
        elif name == "lazrs":
            assert "laspy" in deps  # laspy[lazrs]: the range is laspy's
        elif name not in BUILD_AND_TOOLS:
            assert name in deps, f"{env.name}: {name} is not a dependency in pyproject.toml"
            assert spec == deps[name], f"{env.name}: {name} {spec}, pyproject.toml {deps[name]}"


def test_every_dependency_is_in_an_environment() -> None:
    names = set().union(*(_env_packages(e) for e in ENV_FILES))
    missing = set(_dependencies()) - names
    assert not missing, f"pyproject.toml dependencies in no workflow/envs file: {missing}"


def test_pytorch_only_where_a_rule_imports_it() -> None:
    rule_envs = _rule_envs()
    assert {"spherical", "cubemap", "reproject", "train", "infer", "evaluate"} <= set(rule_envs)
    for rule, envs in rule_envs.items():
        if not envs:
            continue  # rule all and the like: no job of their own
        for env in envs.split():
            has_torch = "torch" in _env_packages(ENVS / env)
            assert has_torch == (rule in TORCH_RULES), f"rule {rule}: {env}"
    # reproject: the laspy engine's environment unless the config asks for PDAL
    assert rule_envs["reproject"] == "pdal.yaml cubeseg.yaml"


def test_every_environment_installs_cubeseg_from_cubeseg_source() -> None:
    for env in ENV_FILES:
        text = env.read_text()
        assert "../.." not in text and "-e " not in text  # no path from the working directory
        script = env.with_suffix(".post-deploy.sh")
        assert script.is_file(), f"{env.name}: no {script.name} beside it"
        body = script.read_text()
        assert 'pip install --no-deps --no-build-isolation "$CUBESEG_SOURCE"' in body


def test_post_deploy_script_needs_cubeseg_source(tmp_path: Path) -> None:
    script = ENVS / "cubeseg.post-deploy.sh"
    proc = subprocess.run(
        ["bash", str(script)], capture_output=True, text=True, cwd=tmp_path,
        env={"PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert proc.returncode != 0
    assert "CUBESEG_SOURCE: is not set" in proc.stderr


def test_snakefile_sets_cubeseg_source_to_its_checkout(tmp_path: Path) -> None:
    """A run from another folder gives the conda environments the checkout's path."""
    probe = tmp_path / "probe.smk"
    probe.write_text(
        f'include: "{REPO / "Snakefile"}"\n\n\n'
        'print("CUBESEG_SOURCE=" + os.environ["CUBESEG_SOURCE"])\n'
    )
    proc = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(probe), "-d", str(tmp_path), "-n",
         "--configfile", str(REPO / "config" / "test.yaml"), "--replace-workflow-config",
         "results/metrics.csv"],
        capture_output=True, text=True, cwd=tmp_path,
        env={k: v for k, v in os.environ.items() if k != "CUBESEG_SOURCE"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"CUBESEG_SOURCE={REPO}" in proc.stdout
