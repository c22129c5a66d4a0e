"""Turning a validated workflow config into the concrete scans, photo sets and datasets.

The Snakemake workflow validates ``config/config.yaml`` against
``workflow/schemas/config.schema.yaml`` (which also fills the defaults) and then calls
:func:`resolve_config` to get the exact list of scans the DAG works on: a multi-scan E57 or
PTX file with ``scan_index: null`` becomes one scan per contained scan, named
``NAME_INDEX``.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cubeseg.errors import ConfigError, CubesegError
from cubeseg.io.formats import GRID_FORMATS, SCAN_SUFFIXES

__all__ = [
    "RESERVED_NAMES",
    "canonical",
    "InputEntry",
    "ScanEntry",
    "PhotoSetEntry",
    "PlotEntry",
    "ResolvedConfig",
    "SelfModel",
    "resolve_config",
    "NAME_PATTERN",
]

log = logging.getLogger(__name__)

NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_-]*"
#: Names the workflow uses for its own outputs, so no scan or dataset may take them: the
#: value says what uses the name. ``all`` is :data:`cubeseg.evaluation.tables.ALL`,
#: ``color_baseline`` :data:`cubeseg.segmentation.baseline.BASELINE_DATASET`, ``3dfin``
#: :data:`cubeseg.peers.threedfin.PEER_NAME` (reserved whether or not the peer is enabled).
RESERVED_NAMES: Mapping[str, str] = {
    "all": "the per-dataset summary rows of results/metrics.csv and inventory_metrics.csv",
    "color_baseline": "the colour-only baseline's model, predictions and table rows",
    "3dfin": "the 3DFin peer's labelled scans, inventories and table rows",
}


def canonical(value: Any) -> Any:
    """``value`` with the keys of every mapping in it sorted (lists keep their order).

    Snakemake records a rule's ``params`` by their ``repr``, and a dict's ``repr`` follows
    its key order: a config rewritten with the same values in another key order would look
    changed and rerun every job after it. The workflow sorts its config once, before
    anything reads it, so that only values count.

    >>> canonical({"b": 1, "a": {"d": [2, {"f": 0, "e": 1}], "c": 3}})
    {'a': {'c': 3, 'd': [2, {'e': 1, 'f': 0}]}, 'b': 1}
    """
    if isinstance(value, Mapping):
        return {k: canonical(value[k]) for k in sorted(value, key=str)}
    if isinstance(value, list):
        return [canonical(v) for v in value]
    if isinstance(value, tuple):
        return tuple(canonical(v) for v in value)
    return value


@dataclass(frozen=True)
class InputEntry:
    """One input of the DAG: rendered by the workflow (``kind`` ``"synthetic"``, ``path``
    None, ``settings`` its synthetic settings) or a user's file or folder at ``path``."""

    name: str
    kind: str
    path: str | None
    settings: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ScanEntry(InputEntry):
    """One scan of the DAG.

    ``kind`` is ``"synthetic"`` (rendered by the workflow into ``results/scans/``) or
    ``"file"`` (a user's scan file at ``path``); ``settings`` holds the synthetic scene
    settings, or ``origin``/``yaw_deg``/``color``/``scan_index`` for a file.
    """


@dataclass(frozen=True)
class PhotoSetEntry(InputEntry):
    """One photo set: ``"synthetic"`` (rendered into ``results/photos/``) or ``"dir"`` (a
    user's folder at ``path``)."""


@dataclass(frozen=True)
class SelfModel:
    """A self-trained model (config ``selftrain``, docs/segmentation.md).

    ``teacher`` is the model whose labelled scans it learns from (a dataset's model, or the
    previous round's self-trained model), ``regime`` ``held_out`` (one checkpoint per scan,
    trained on the other scans' pseudo-labels) or ``transductive`` (one checkpoint, trained
    on every scan's), ``round`` 1, 2, ...; ``agree_with`` the datasets whose models'
    labelled scans must agree with the teacher's for a pixel to teach (config
    ``selftrain.agree_with``; empty: the teacher's labels alone).
    """

    name: str
    teacher: str
    regime: str
    round: int
    agree_with: tuple[str, ...] = ()


@dataclass(frozen=True)
class PlotEntry:
    """A plot of several stations (config ``plots``, docs/plots.md).

    ``stations`` are scan names (each a scan of :attr:`ResolvedConfig.scans`, registered in
    one plot frame), in the order of the plot's ``station`` dimension; ``centre`` is the
    plot centre in that frame (the evaluation's origin); ``synthetic`` whether the stations
    were expanded from ``plots.NAME.synthetic``.

    A merged cloud (``plots.NAME.merged``) has virtual stations: ``stations`` are then the
    viewpoints ``NAME_v0``, ``NAME_v1``, ..., each a scan of the same file ``merged`` (the
    user's file, or ``results/plots/{merged_of}.merged.laz``: the stations of the plot
    ``merged_of`` merged into one cloud), placed ``viewpoint_height_m`` above the ground.
    """

    name: str
    stations: tuple[str, ...]
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    synthetic: bool = False
    merged: str | None = None
    merged_of: str | None = None
    viewpoint_height_m: float = 1.5


@dataclass(frozen=True)
class ResolvedConfig:
    scans: dict[str, ScanEntry]
    photos: dict[str, PhotoSetEntry]
    datasets: dict[str, dict[str, Any]]
    self_models: dict[str, SelfModel] = field(default_factory=dict)
    plots: dict[str, PlotEntry] = field(default_factory=dict)

    def plot_of(self, scan: str) -> str | None:
        """The plot a scan is a station of, or None."""
        for plot in self.plots.values():
            if scan in plot.stations:
                return plot.name
        return None


def _count_scans_default(path: str) -> int:
    from cubeseg.io.source import count_scans

    return count_scans(path)


#: The folder, relative to the working directory, that holds every output of the workflow.
RESULTS_DIR = "results"


def _refuse_own_output(key: str, path: str) -> None:
    """An input inside the workflow's own ``results/`` (a link to it included) would be read
    and rewritten by the same DAG: refuse it before any job runs."""
    results = Path(RESULTS_DIR).resolve()
    target = Path(path).resolve()
    if target == results or results in target.parents:
        raise ConfigError(
            f"{key}: {path!r} lies in the workflow's own output folder {RESULTS_DIR}/ "
            f"({target}); the workflow writes there and would overwrite or derive it from "
            "itself. Copy the file out of results/ (or run in another working directory) "
            "and point the config at the copy."
        )


def resolve_config(
    config: Mapping[str, Any],
    *,
    count_scans: Callable[[str], int] | None = None,
) -> ResolvedConfig:
    """Resolve a validated config into scans, photo sets and datasets.

    Parameters
    ----------
    config
        The config after schema validation (defaults filled).
    count_scans
        Function giving the number of scans in an E57/PTX file; defaults to
        :func:`cubeseg.io.source.count_scans`. Only called for files with
        ``scan_index: null`` (it reads their headers). A file it cannot read stays one
        scan (a warning is logged): the jobs that read it fail, with the reader's message,
        and no other.

    Raises
    ------
    ConfigError
        Unknown scan file suffix, a dataset naming a photo set that does not exist, a
        scan or dataset taking a reserved name (:data:`RESERVED_NAMES`), two scans
        resolving to the same name, or a scan or photo folder inside the workflow's own
        ``results/`` (:data:`RESULTS_DIR`).
    """
    scans = _resolve_scans(config["scans"], count_scans or _count_scans_default)
    plots = _resolve_plots(config.get("plots") or {}, config["scans"], scans)
    photos: dict[str, PhotoSetEntry] = {}
    for name, entry in config["photos"].items():
        if "synthetic" in entry:
            photos[name] = PhotoSetEntry(name, "synthetic", None, dict(entry["synthetic"]))
        else:
            _refuse_own_output(f"photos.{name}.dir", str(entry["dir"]))
            photos[name] = PhotoSetEntry(name, "dir", str(entry["dir"]))
    datasets: dict[str, dict[str, Any]] = {}
    for name, entry in config["datasets"].items():
        if entry["photos"] not in photos:
            raise ConfigError(
                f"datasets.{name}.photos: no photo set named {entry['photos']!r}; "
                f"defined photo sets: {', '.join(sorted(photos))}"
            )
        datasets[name] = {"augment": False, "seed": 0, **entry}
    _check_names(scans, photos, datasets)
    _check_plot_names(plots, scans, datasets)
    units = _held_out_units(scans, plots)
    self_models = _self_models(config.get("selftrain", {}), units, datasets)
    return ResolvedConfig(
        scans=scans, photos=photos, datasets=datasets, self_models=self_models, plots=plots
    )


def _held_out_units(scans: Mapping[str, ScanEntry], plots: Mapping[str, PlotEntry]) -> list[str]:
    """What the held-out self-training leaves out, one at a time: a plot's stations see the
    same trees, so a plot is held out whole (with the merged cloud of its stations, if
    the config has one); every scan of no plot is its own unit."""
    in_plot = {s for p in plots.values() for s in p.stations}
    return [s for s in scans if s not in in_plot] + [p for p in plots if not plots[p].merged_of]


#: The name suffix of each self-training regime's models.
_REGIME_SUFFIX: Mapping[str, str] = {"held_out": "_self", "transductive": "_self_td"}


def _self_models(
    selftrain: Mapping[str, Any], scans: list[str], datasets: Mapping[str, Any]
) -> dict[str, SelfModel]:
    """The self-trained models of config ``selftrain``: per teacher and regime, one model a
    round, named ``TEACHER_self`` (held out) or ``TEACHER_self_td`` (transductive), with
    the round number appended from round 2 on.

    ``teachers: null`` takes the datasets with ``augment: true`` (the first dataset when
    none is); ``agree_with: null`` every dataset but the teacher's. With fewer than two
    scans the held-out regime cannot be run: it is left out with a warning (``both`` keeps
    the transductive model), so a one-scan config runs.
    """
    if not selftrain.get("enabled", False) or not datasets:
        return {}
    regime = selftrain.get("regime", "held_out")
    regimes = ["held_out", "transductive"] if regime == "both" else [regime]
    if "held_out" in regimes and len(scans) < 2:
        log.warning(
            "selftrain: the held-out regime labels each scan with a model trained on the "
            "other scans, but the config has %d scan; no held-out self-trained model (add a "
            "scan, or set selftrain.regime: transductive)",
            len(scans),
        )
        regimes.remove("held_out")
    teachers = selftrain.get("teachers")
    if teachers is None:
        teachers = [d for d, e in datasets.items() if e.get("augment")] or [next(iter(datasets))]
    agree = selftrain.get("agree_with")
    for other in agree or ():
        if other not in datasets:
            raise ConfigError(
                f"selftrain.agree_with: no dataset named {other!r}; defined datasets: "
                f"{', '.join(sorted(datasets))}"
            )
    models: dict[str, SelfModel] = {}
    for teacher in teachers:
        if teacher not in datasets:
            raise ConfigError(
                f"selftrain.teachers: no dataset named {teacher!r}; defined datasets: "
                f"{', '.join(sorted(datasets))}"
            )
        others = tuple(d for d in (datasets if agree is None else agree) if d != teacher)
        for kind in regimes:
            previous = teacher
            for r in range(1, int(selftrain.get("rounds", 1)) + 1):
                name = f"{teacher}{_REGIME_SUFFIX[kind]}{r if r > 1 else ''}"
                if name in datasets or name in RESERVED_NAMES:
                    raise ConfigError(
                        f"selftrain: the self-trained model {name!r} would take the name of "
                        "a dataset or a reserved name; rename that dataset"
                    )
                models[name] = SelfModel(name, previous, kind, r, others)
                previous = name
    return models


def _resolve_scans(
    entries: Mapping[str, Mapping[str, Any]], counter: Callable[[str], int]
) -> dict[str, ScanEntry]:
    """The scans of the config, a multi-scan E57/PTX file expanded into NAME_INDEX scans."""
    scans: dict[str, ScanEntry] = {}

    def add(entry: ScanEntry) -> None:
        if entry.name in scans:
            raise ConfigError(
                f"scan name {entry.name!r} is produced twice (a multi-scan file expands to "
                "NAME_INDEX names); rename one of the scans in the config"
            )
        scans[entry.name] = entry

    for name, entry in entries.items():
        if "synthetic" in entry:
            add(ScanEntry(name, "synthetic", None, dict(entry["synthetic"])))
            continue
        path = str(entry["path"])
        _refuse_own_output(f"scans.{name}.path", path)
        suffix = Path(path).suffix.lower()
        if suffix not in SCAN_SUFFIXES:
            raise ConfigError(
                f"scans.{name}.path: {path!r} has an unsupported extension {suffix!r}; "
                f"supported are {', '.join(sorted(SCAN_SUFFIXES))}"
            )
        settings = {
            "origin": list(entry.get("origin", [0, 0, 0])),
            "yaw_deg": float(entry.get("yaw_deg", 0.0)),
            "color": entry.get("color", "rgb"),
            "scan_index": entry.get("scan_index"),
            "bad_points": entry.get("bad_points", "error"),
        }
        multi = SCAN_SUFFIXES[suffix] in GRID_FORMATS
        if not (multi and settings["scan_index"] is None):
            add(ScanEntry(name, "file", path, settings))
            continue
        if not Path(path).exists():
            raise ConfigError(
                f"scans.{name}.path: {path!r} does not exist; put the scan there or fix "
                "the path (relative to the working directory)"
            )
        try:
            n = counter(path)
        except (CubesegError, OSError) as exc:
            # a damaged file must not stop the targets that do not need it: it stays one
            # scan, whose own job (spherical) then fails with the reader's message
            log.warning(
                "scans.%s: the scans of %s cannot be counted (%s); it is taken as one scan, "
                "and the jobs that read it will fail",
                name,
                path,
                exc,
            )
            add(ScanEntry(name, "file", path, settings))
            continue
        if n == 1:
            add(ScanEntry(name, "file", path, {**settings, "scan_index": 0}))
        else:
            for i in range(n):
                add(ScanEntry(f"{name}_{i}", "file", path, {**settings, "scan_index": i}))
    return scans


def _resolve_plots(
    entries: Mapping[str, Mapping[str, Any]],
    raw_scans: Mapping[str, Mapping[str, Any]],
    scans: dict[str, ScanEntry],
) -> dict[str, PlotEntry]:
    """The plots of config ``plots``; a synthetic plot's stations are added to ``scans`` as
    ``NAME_0``, ``NAME_1``, ... (one synthetic scan per station, in the plot frame)."""
    plots: dict[str, PlotEntry] = {}
    owner: dict[str, str] = {}
    for name, entry in entries.items():
        if "merged" in entry:
            continue  # after the plots it may merge
        if "synthetic" in entry:
            stations = _synthetic_stations(name, dict(entry["synthetic"]), scans)
        else:
            stations = [str(s) for s in entry["stations"]]
            _check_stations(name, stations, raw_scans, scans)
        if len(stations) < 2:
            raise ConfigError(
                f"plots.{name}: {len(stations)} station; a plot needs at least two (a single "
                "scan is evaluated on its own under scans)"
            )
        for s in stations:
            if s in owner:
                raise ConfigError(
                    f"plots.{name}: station {s!r} is already a station of plot {owner[s]!r}; a "
                    "scan belongs to one plot at most"
                )
            owner[s] = name
        centre = tuple(float(v) for v in entry.get("centre", (0.0, 0.0, 0.0)))
        plots[name] = PlotEntry(name, tuple(stations), centre, "synthetic" in entry)  # type: ignore[arg-type]
    for name, entry in entries.items():
        if "merged" in entry:
            plots[name] = _merged_plot(name, entry, plots, scans)
    return plots


#: Where the workflow writes the merged cloud of a plot's stations (``merged: {plot: P}``).
MERGED_CLOUD = "results/plots/{plot}.merged.laz"


def _merged_plot(
    name: str, entry: Mapping[str, Any], plots: Mapping[str, PlotEntry], scans: dict[str, ScanEntry]
) -> PlotEntry:
    """A merged cloud's plot: one scan of the file per viewpoint, ``NAME_v0`` ...; the
    viewpoints' positions are chosen from the cloud by the workflow (rule viewpoints)."""
    m = entry["merged"]
    of = m.get("plot")
    if of is not None:
        if of not in plots or plots[of].merged is not None:
            raise ConfigError(
                f"plots.{name}.merged.plot: no plot of stations named {of!r}; defined: "
                f"{', '.join(sorted(p for p in plots if plots[p].merged is None)) or 'none'}"
            )
        path = MERGED_CLOUD.format(plot=of)
    else:
        path = str(m["path"])
        _refuse_own_output(f"plots.{name}.merged.path", path)
        if Path(path).suffix.lower() not in (".las", ".laz"):
            raise ConfigError(
                f"plots.{name}.merged.path: {path!r} is not a LAS/LAZ file; a merged cloud is "
                "read as LAS/LAZ (convert an E57 or PTX with its poses applied)"
            )
    settings = {"origin": [0.0, 0.0, 0.0], "yaw_deg": 0.0, "color": m.get("color", "rgb"),
                "scan_index": None, "bad_points": m.get("bad_points", "error")}  # fmt: skip
    stations = []
    for i in range(int(m.get("viewpoints", 9))):
        station = f"{name}_v{i}"
        if station in scans:
            raise ConfigError(
                f"plots.{name}.merged: its viewpoint {i} takes the name {station!r}, which "
                "scans already has; rename that scan or the plot"
            )
        scans[station] = ScanEntry(station, "file", path, dict(settings))
        stations.append(station)
    centre = tuple(float(v) for v in entry.get("centre", (0.0, 0.0, 0.0)))
    return PlotEntry(
        name, tuple(stations), centre, merged=path, merged_of=of,  # type: ignore[arg-type]
        viewpoint_height_m=float(m.get("viewpoint_height_m", 1.5)),
    )  # fmt: skip


def _synthetic_stations(
    plot: str, settings: dict[str, Any], scans: dict[str, ScanEntry]
) -> list[str]:
    """The synthetic scans of ``plots.NAME.synthetic``, added to ``scans``: one seed and
    forest, one station at each ``stations_xy_m``, every scan in the plot frame."""
    positions = settings.pop("stations_xy_m")
    names = []
    for i, xy in enumerate(positions):
        station = f"{plot}_{i}"
        if station in scans:
            raise ConfigError(
                f"plots.{plot}.synthetic: its station {i} takes the name {station!r}, which "
                "scans already has; rename that scan or the plot"
            )
        if any(_same_xy(xy, positions[j]) for j in range(i)):
            raise ConfigError(
                f"plots.{plot}.synthetic.stations_xy_m: station {i} at {list(xy)} stands where "
                "an earlier station stands; give every station its own position"
            )
        station_settings = {**settings, "station_xy_m": [float(v) for v in xy], "frame": "plot"}
        scans[station] = ScanEntry(station, "synthetic", None, station_settings)
        names.append(station)
    return names


def _same_xy(a: Any, b: Any) -> bool:
    return abs(float(a[0]) - float(b[0])) < 1e-9 and abs(float(a[1]) - float(b[1])) < 1e-9


def _check_stations(
    plot: str,
    stations: list[str],
    raw_scans: Mapping[str, Mapping[str, Any]],
    scans: Mapping[str, ScanEntry],
) -> None:
    """Every station a scan of the config, named once, with a pose in the plot frame."""
    seen: set[str] = set()
    for s in stations:
        if s in seen:
            raise ConfigError(
                f"plots.{plot}.stations: {s!r} is listed twice; each station is one scan, "
                "named once"
            )
        seen.add(s)
        if s not in scans:
            raise ConfigError(
                f"plots.{plot}.stations: no scan named {s!r}; defined scans: "
                f"{', '.join(sorted(scans))}"
            )
        entry = scans[s]
        if entry.kind == "synthetic":
            if entry.settings.get("frame", "scanner") != "plot":
                raise ConfigError(
                    f"plots.{plot}.stations: the synthetic scan {s!r} is written in its own "
                    f"scanner frame; set scans.{s}.synthetic.frame: plot (or describe the "
                    f"whole plot under plots.{plot}.synthetic)"
                )
            continue
        grid = SCAN_SUFFIXES[Path(str(entry.path)).suffix.lower()] in GRID_FORMATS
        if not grid and "origin" not in raw_scans.get(s, {}):
            raise ConfigError(
                f"plots.{plot}.stations: scan {s!r} ({entry.path}) has no pose: a LAS/LAZ "
                f"station needs its scanner position in the plot frame; add "
                f"scans.{s}.origin: [x, y, z] (and yaw_deg)"
            )


def _check_plot_names(
    plots: Mapping[str, PlotEntry],
    scans: Mapping[str, ScanEntry],
    datasets: Mapping[str, Any],
) -> None:
    """A plot's name is a name of its own: the plot's labelled LAZ and table rows use it
    where a scan's use the scan's name."""
    for n in plots:
        if not re.fullmatch(NAME_PATTERN, n):
            raise ConfigError(f"plots: name {n!r} may hold only letters, digits, '_' and '-'")
        if n in RESERVED_NAMES or n in scans or n in datasets:
            raise ConfigError(
                f"plots.{n}: the name {n!r} is taken (by a scan, a dataset or the workflow: "
                f"{', '.join(sorted(RESERVED_NAMES))}); choose another plot name"
            )


def _check_names(
    scans: Mapping[str, ScanEntry],
    photos: Mapping[str, PhotoSetEntry],
    datasets: Mapping[str, Any],
) -> None:
    """Every name is made of letters, digits, '_' and '-'; no scan or dataset is reserved."""
    for group, names in (("scans", scans), ("photos", photos), ("datasets", datasets)):
        for n in names:
            if not re.fullmatch(NAME_PATTERN, n):
                raise ConfigError(f"{group}: name {n!r} may hold only letters, digits, '_' and '-'")
    for group, names in (("scans", scans), ("datasets", datasets)):
        for n in names:
            if n in RESERVED_NAMES:
                raise ConfigError(
                    f"{group}.{n}: the name {n!r} is reserved for {RESERVED_NAMES[n]} "
                    f"(reserved scan and dataset names: {', '.join(sorted(RESERVED_NAMES))}); "
                    "choose another name in the config"
                )
