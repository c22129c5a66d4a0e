# Helpers shared by every stage: the resolved config, wildcard constraints, input functions.
import errno
import math
import os
import re
from collections import namedtuple
from pathlib import Path

from cubeseg.config import canonical, resolve_config

# Snakemake records params by their repr, which follows a dict's key order: with the
# config's keys sorted once, here, a config rewritten in another key order reruns nothing.
_SORTED_CONFIG = canonical(config)
config.clear()
config.update(_SORTED_CONFIG)

# resolve_config checks the names before any job runs: no scan or dataset may take a
# reserved name (all, color_baseline, 3dfin: cubeseg.config.RESERVED_NAMES).
RESOLVED = resolve_config(config)
SCANS = RESOLVED.scans
PHOTOS = RESOLVED.photos
DATASETS = RESOLVED.datasets
BASELINE = "color_baseline"
# Self-trained models (config selftrain, docs/segmentation.md): name -> SelfModel.
SELF_MODELS = RESOLVED.self_models
# The networks: a checkpoint and face predictions each (rule infer).
NETWORKS = list(DATASETS) + list(SELF_MODELS)
# The models evaluated: every network, plus the colour-only baseline when enabled.
MODELS = NETWORKS + ([BASELINE] if config["evaluation"]["color_baseline"] else [])


# Peers: other methods that label the scans' points (no faces, no predictions store); they
# are evaluated with the models but get no overlays (docs/threedfin.md).
THREEDFIN = "3dfin"
PEERS = [THREEDFIN] if config["peers"]["threedfin"]["enabled"] else []


# Plots of several stations (config plots, docs/plots.md): each station is a scan of SCANS,
# processed as one; the plot's labels are fused into one cloud (rule fuse).
PLOTS = RESOLVED.plots
STATION_OF = {s: p for p, entry in PLOTS.items() for s in entry.stations}
# Merged clouds, labelled through virtual stations (viewpoints chosen from the cloud), and the
# plots of registered stations.
MERGED = [p for p, entry in PLOTS.items() if entry.merged]
STATION_PLOTS = [p for p in PLOTS if p not in MERGED]
# The plots whose stations the workflow merges into one cloud (a merged plot's `plot:`).
MERGED_OF = sorted({PLOTS[p].merged_of for p in MERGED if PLOTS[p].merged_of})
# What the held-out self-training leaves out together: a plot's stations, with the
# viewpoints of the merged cloud made of them.
HOLDOUT_OF = {s: (PLOTS[p].merged_of or p) for s, p in STATION_OF.items()}
# What the tables score: every scan of no plot, then every plot (its stations are not scored
# one by one: they see the plot's trees).
UNITS = [s for s in SCANS if s not in STATION_OF] + list(PLOTS)


def _check_overlaps():
    """Stations of a plot of registered files that overlap no other station stop the run
    before any job (from the LAS headers' bounds)."""
    from cubeseg.io.lasplot import check_stations_overlap

    for p in STATION_PLOTS:
        files = [SCANS[s].path for s in PLOTS[p].stations if SCANS[s].kind == "file"]
        if len(files) == len(PLOTS[p].stations):
            check_stations_overlap(p, PLOTS[p].stations, files)


_check_overlaps()


def unit_scans(unit):
    """The scans of a unit: a plot's stations, or the scan itself."""
    return list(PLOTS[unit].stations) if unit in PLOTS else [unit]


# Every (model, unit) pair the evaluation covers, in one fixed order; IMAGE_PAIRS are the
# (model, scan) face predictions of the pairs with a predictions store (the image IoU: the
# models but not the peers), a plot's in station order. A peer runs on a plot's merged
# cloud (rule threedfin_plot).
EVAL_PAIRS = [(m, u) for m in MODELS + PEERS for u in UNITS]
IMAGE_PAIRS = [(m, s) for m, u in EVAL_PAIRS if m in MODELS for s in unit_scans(u)]


def scan_origin(scan):
    """The scanner position of a scan in its file's coordinates (0, 0, 0 unless configured);
    a plot's centre."""
    if scan in PLOTS:
        return [float(v) for v in PLOTS[scan].centre]
    entry = SCANS[scan]
    if entry.kind == "synthetic":
        return [0.0, 0.0, 0.0]
    return [float(v) for v in entry.settings["origin"]]


def station_pose(wildcards):
    """The pose file of a synthetic scan written in a plot frame, or of a merged cloud's
    viewpoint (its origin and yaw for the spherical rule), else nothing."""
    plot = STATION_OF.get(wildcards.scan)
    if plot in MERGED:
        return f"results/plots/{plot}/viewpoints"  # its viewpoint's {scan}.pose.json inside
    entry = SCANS[wildcards.scan]
    if entry.kind == "synthetic" and entry.settings.get("frame", "scanner") == "plot":
        return f"results/scans/{wildcards.scan}.pose.json"
    return []


def _alternatives(names):
    """A regex matching exactly one of the given names (nothing when there is none)."""
    return "|".join(re.escape(n) for n in names) or "(?!)"


wildcard_constraints:
    scan=_alternatives(SCANS),
    plot=_alternatives(PLOTS),
    photoset=_alternatives(PHOTOS),
    dataset=_alternatives(DATASETS),
    model=_alternatives(MODELS),
    net=_alternatives(NETWORKS),
    selfmodel=_alternatives(SELF_MODELS),
    heldout=_alternatives([*UNITS, "all"]),


def scan_source(wildcards):
    """The scan file a scan's points come from: rendered (synthetic) or the user's file."""
    entry = SCANS[wildcards.scan]
    if entry.kind == "synthetic":
        return f"results/scans/{wildcards.scan}.laz"
    return entry.path


def scan_read_settings(wildcards):
    """Reader settings (origin, yaw, colour source, scan index, bad points) of a scan."""
    entry = SCANS[wildcards.scan]
    if entry.kind == "synthetic":
        return {
            "origin": [0.0, 0.0, 0.0],
            "yaw_deg": 0.0,
            "color": "rgb",
            "scan_index": None,
        }
    return dict(entry.settings)


def photo_source(photoset):
    """The folder holding a photo set's images/ and masks/."""
    entry = PHOTOS[photoset]
    if entry.kind == "synthetic":
        return f"results/photos/{photoset}"
    return entry.path


def dataset_photos(wildcards):
    return photo_source(DATASETS[wildcards.dataset]["photos"])


def baseline_photos(wildcards):
    """The colour baseline learns from the photo set of the first dataset."""
    first = next(iter(DATASETS.values()))
    return photo_source(first["photos"])


def model_predictions(wildcards):
    return f"results/predictions/{wildcards.model}/{wildcards.scan}.zarr"


def network_checkpoint(wildcards):
    """The checkpoint that labels a scan: a dataset's model, or a self-trained model's
    checkpoint held out for that scan (or trained on all scans: transductive)."""
    if wildcards.net in DATASETS:
        return f"results/models/{wildcards.net}.pt"
    held_out = SELF_MODELS[wildcards.net].regime == "held_out"
    unit = HOLDOUT_OF.get(wildcards.scan, wildcards.scan)  # a plot is held out whole
    return f"results/models/{wildcards.net}/{unit if held_out else 'all'}.pt"


def selftrain_scans(wildcards):
    """The scans a self-trained checkpoint learns from: every scan but the held-out unit's
    (a scan, or every station of a plot)."""
    if wildcards.heldout == "all":
        return list(SCANS)
    return [s for s in SCANS if HOLDOUT_OF.get(s, s) != wildcards.heldout]


def selftrain_inputs(wildcards):
    """The teacher's checkpoint for the same held-out scan, and the training scans' faces
    and labelled scans from the teacher."""
    teacher = SELF_MODELS[wildcards.selfmodel].teacher
    scans = selftrain_scans(wildcards)
    return {
        "teacher": (
            f"results/models/{teacher}.pt"
            if teacher in DATASETS
            else f"results/models/{teacher}/{wildcards.heldout}.pt"
        ),
        "faces": [f"results/faces/{s}.zarr" for s in scans],
        "labeled": [f"results/labeled/{teacher}/{s}.laz" for s in scans],
        # the models that must agree with the teacher, scan by scan (selftrain.agree_with)
        "agree": [
            f"results/labeled/{m}/{s}.laz"
            for s in scans
            for m in SELF_MODELS[wildcards.selfmodel].agree_with
        ],
        "label_faces": [
            f"results/faces/{s}.zarr"
            for s in SCANS
            if wildcards.heldout in (HOLDOUT_OF.get(s, s), "all")
        ],
    }


def encoder_weights_file(wildcards):
    """A local encoder state dict named by model.encoder_weights, so that a new file retrains."""
    weights = config["model"]["encoder_weights"]
    if weights is None or weights == "imagenet":
        return []
    return [weights]


def ground_scan_source(wildcards):
    """The scan file, for the ground rule's class2 method only (its LAS classes)."""
    if config["ground"]["method"] != "class2":
        return []
    return scan_source(wildcards)


def ground_of(scan):
    """A scan's ground file; a merged cloud's viewpoints share their first viewpoint's (the
    same points in the same order)."""
    plot = STATION_OF.get(scan)
    if plot in MERGED:
        scan = PLOTS[plot].stations[0]
    return f"results/ground/{scan}.parquet"


def ground_for_reproject(wildcards):
    """The ground file when ground points must not be stem, the refinement needs heights
    or the LAS classes mark ground (reprojection.las_classes).

    The colour baseline stays colour-only: no ground, no refinement."""
    g = config["ground"]
    if g["method"] == "none" or wildcards.model == BASELINE:
        return []
    if not (g["forbid_stem"] or config["refinement"]["enabled"] or las_ground()):
        return []
    return ground_of(wildcards.scan)


def las_ground():
    """Whether the labelled LAZ marks ground points with LAS class 2 (needs the ground file)."""
    return bool(config["reprojection"]["las_classes"]["enabled"])


def ground_for_peer(wildcards):
    """The ground file for a peer's labelled LAZ when its LAS classes mark ground."""
    if config["ground"]["method"] == "none" or not las_ground():
        return []
    return ground_of(wildcards.scan)


def refinement_settings(wildcards):
    """Settings of the 3D refinement, or None when it is off (and for the colour baseline)."""
    r = config["refinement"]
    if not r["enabled"] or wildcards.model == BASELINE:
        return None
    if STATION_OF.get(getattr(wildcards, "scan", None)) in MERGED:
        return None  # a merged cloud's viewpoint: refined once, on the fused cloud
    return {k: v for k, v in r.items() if k != "enabled"}


def forbid_ground(wildcards):
    """Whether ground points lose their stem label (never for the colour baseline)."""
    return bool(config["ground"]["forbid_stem"]) and wildcards.model != BASELINE


def ground_for_infer(wildcards):
    """The ground file when ground pixels are masked before inference."""
    g = config["ground"]
    if g["method"] == "none" or not g["mask_faces"]:
        return []
    return ground_of(wildcards.scan)


def threedfin_python():
    """The 3DFin peer's interpreter (peers.threedfin.python, relative to the Snakefile's folder).

    Checked when the peer is enabled, so that a missing environment stops the run at once
    with the install command."""
    from cubeseg.peers.threedfin import resolve_peer_python

    return str(
        resolve_peer_python(config["peers"]["threedfin"]["python"], workflow.basedir)
    )


# Tree inventory (docs/inventory.md): every model, plus the peers that write an inventory
# (read defensively: the peers section may be absent from older configs).
INVENTORY_PEERS = (
    ["3dfin"]
    if config.get("peers", {}).get("threedfin", {}).get("enabled", False)
    else []
)
INVENTORY_PAIRS = [(m, u) for m in MODELS + INVENTORY_PEERS for u in UNITS]


def scan_truth(scan):
    """The per-tree truth table of a scan (synthetic scans only), or None; a synthetic plot's
    is its first station's (every station of it writes the same trees in the plot frame).
    """
    if scan in PLOTS:
        if PLOTS[
            scan
        ].merged:  # a merged cloud: the truth of the plot it merges, if any
            return scan_truth(PLOTS[scan].merged_of) if PLOTS[scan].merged_of else None
        scan = PLOTS[scan].stations[0]
    if SCANS[scan].kind == "synthetic":
        return f"results/scans/{scan}.trees.csv"
    return None


def scoring_range(unit):
    """The horizontal range scored around a unit's origin: a plot's plot_range_m."""
    e = config["evaluation"]
    return e["plot_range_m"] if unit in PLOTS else e["detection_range_m"]


def inventory_settings():
    """Settings of the DBH measurement: config inventory without the scoring keys."""
    return {k: v for k, v in config["inventory"].items() if k != "match_distance_m"}


def inventory_scoring():
    """How inventories are scored against the truth (inventory_metrics, figures)."""
    return {
        "detection_range_m": config["evaluation"]["detection_range_m"],
        "match_distance_m": config["inventory"]["match_distance_m"],
    }


def benchmark_files():
    """The benchmark files of this config's jobs, for the runtimes table (rule runtimes).

    Only these: files of other configs' jobs left under results/benchmarks/ are not
    collected. A job this DAG did not need (a photo set no dataset uses) has no file."""
    b = "results/benchmarks"
    files = [
        f"{b}/synthetic_scan/{s}.tsv" for s in SCANS if SCANS[s].kind == "synthetic"
    ]
    files += [
        f"{b}/synthetic_photos/{p}.tsv" for p in PHOTOS if PHOTOS[p].kind == "synthetic"
    ]
    files += [f"{b}/{rule}/{s}.tsv" for rule in ("spherical", "cubemap") for s in SCANS]
    files += sorted({f"{b}/ground/{Path(ground_of(s)).stem}.tsv" for s in SCANS})
    files += [f"{b}/merge_plot/{p}.tsv" for p in MERGED_OF]
    files += [f"{b}/viewpoints/{p}.tsv" for p in MERGED]
    files += [f"{b}/{rule}/{d}.tsv" for rule in ("dataset", "train") for d in DATASETS]
    for name, model in SELF_MODELS.items():
        parts = UNITS if model.regime == "held_out" else ["all"]
        files += [f"{b}/selftrain/{name}/{h}.tsv" for h in parts]
    files += [f"{b}/infer/{d}/{s}.tsv" for d in NETWORKS for s in SCANS]
    if BASELINE in MODELS:
        files += [f"{b}/color_baseline_train.tsv"]
        files += [f"{b}/color_baseline_predict/{s}.tsv" for s in SCANS]
    files += [f"{b}/reproject/{m}/{s}.tsv" for m in MODELS for s in SCANS]
    files += [f"{b}/fuse/{m}/{p}.tsv" for m in MODELS for p in PLOTS]
    files += [f"{b}/threedfin/{u}.tsv" for m, u in EVAL_PAIRS if m == THREEDFIN]
    files += [f"{b}/evaluate.tsv"]
    files += [f"{b}/inventory/{m}/{s}.tsv" for m, s in INVENTORY_PAIRS]
    return files


def plot_grounds(wildcards):
    """The stations' ground files when the fusion needs them (as the reproject rule does); a
    merged cloud's one."""
    stations = PLOTS[wildcards.plot].stations
    if not ground_for_reproject(Wildcards(wildcards.model, stations[0])):
        return []
    return list(dict.fromkeys(ground_of(s) for s in stations))  # once each, in order


# Wildcards of another job, for the input functions that take them.
Wildcards = namedtuple("Wildcards", "model scan", defaults=(None, None))


def figure_units(wildcards):
    """The units of a model's inventory figures (a peer's: the single scans it ran on)."""
    return [u for m, u in INVENTORY_PAIRS if m == wildcards.model]


# --- Resources (docs/cluster.md) ---------------------------------------------------------
# Each rule declares threads, mem_mb and runtime in minutes, the standard names that a
# cluster executor maps (SLURM: --cpus-per-task, --mem, -t). A job's figures follow the
# size of its input in the rule's unit (million points, million face pixels, images): the
# peak memory and wall time measured for that size (COSTS), with a margin and a floor,
# times the attempt (a retry asks twice, then three times as much). Locally only threads
# limit the jobs running at once, unless --resources mem_mb=N gives a memory budget.

#: What a job costs: peak memory (MB) and wall time (s), each a fixed part plus a part per
#: unit of the job's size.
Cost = namedtuple("Cost", "mem_mb mem_mb_per_unit seconds seconds_per_unit")

#: Per rule, from the benchmarks of the default and tiny configs and of 22 M and 99 M-point
#: scans (docs/cluster.md, docs/performance.md); the unit is named in the comment.
COSTS = {
    "synthetic_scan": Cost(250, 35, 2, 6),  # million rays of the scanner
    "synthetic_photos": Cost(300, 0, 5, 2.5),  # million photo pixels
    "spherical": Cost(550, 15, 2, 1.5),  # million points
    "cubemap": Cost(270, 42, 2, 1.5),  # million points
    "ground": Cost(410, 50, 3, 6),  # million points
    "dataset": Cost(100, 0, 2, 0.4),  # photos
    "train": Cost(4000, 0, 60, 0.1),  # training images x epochs, at 128 px
    "selftrain": Cost(3000, 0, 30, 0.8),  # steps x batch, at 192 px
    "infer": Cost(1200, 100, 5, 10),  # million face pixels
    "color_baseline_train": Cost(150, 0, 5, 0.05),  # photos
    "color_baseline_predict": Cost(150, 50, 2, 2),  # million face pixels
    "reproject": Cost(740, 70, 3, 6),  # million points
    # million points of the plot (all stations); fuse and fuse_merged at 20-100 M points
    # (benchmarks/bench_fuse_memory.py, docs/plots.md)
    "fuse": Cost(430, 47, 15, 3),
    "viewpoints": Cost(
        500, 40, 5, 3
    ),  # million points of the merged cloud; not yet measured
    "threedfin": Cost(400, 260, 10, 20),  # million points
    # million points: of the largest labelled scan (memory), of all of them (time)
    "evaluate": Cost(250, 22, 2, 1),
    "overlays": Cost(200, 50, 2, 5),  # million face pixels
    "runtimes": Cost(200, 0, 30, 0),  # none
    "inventory": Cost(750, 43, 5, 6),  # million points
    "inventory_metrics": Cost(200, 0, 30, 0),  # none
    "inventory_figures": Cost(200, 0, 30, 0),  # none
}
#: Asked over the measured figures: memory (a cluster kills a job that exceeds its mem_mb)
#: and time (nodes slower or busier than the 2-core machine that measured them).
MEM_MARGIN = 1.5
TIME_MARGIN = 4.0
#: The least a job asks for.
MIN_MEM_MB = 1000
MIN_RUNTIME_MIN = 30


def mem_mb_for(rule, size=None):
    """The rule's mem_mb as a resource callable: COSTS[rule] for ``size(wildcards, input)``
    units (none: the fixed part) with MEM_MARGIN, at least MIN_MEM_MB, rounded up to 100
    MB, times the attempt."""
    cost = COSTS[rule]

    def mem_mb(wildcards, input, attempt):
        units = size(wildcards, input) if size else 0
        mb = max(MIN_MEM_MB, MEM_MARGIN * (cost.mem_mb + cost.mem_mb_per_unit * units))
        return math.ceil(mb / 100) * 100 * attempt

    return mem_mb


def runtime_for(rule, size=None):
    """The rule's runtime (minutes) as a resource callable: COSTS[rule] for
    ``size(wildcards, input)`` units with TIME_MARGIN, at least MIN_RUNTIME_MIN, times the
    attempt."""
    cost = COSTS[rule]

    def runtime(wildcards, input, attempt):
        units = size(wildcards, input) if size else 0
        minutes = TIME_MARGIN * (cost.seconds + cost.seconds_per_unit * units) / 60
        return max(MIN_RUNTIME_MIN, math.ceil(minutes)) * attempt

    return runtime


def _present(path):
    """``path``, or FileNotFoundError naming it while the file is not there yet: Snakemake
    then shows the resource as <TBD> (dry runs) and evaluates it again once the job's
    input exists, before the job starts."""
    if not os.path.exists(path):
        raise FileNotFoundError(errno.ENOENT, "input not there yet", str(path))
    return path


# Bytes per point of the scan formats, at least (LAZ compresses to about 10-15): a scan whose
# header cannot be read is sized from its file size, so that a damaged file fails only its
# own job, with the reader's message, instead of the scheduling of every job.
MIN_BYTES_PER_POINT = 8


def scan_points(wildcards, input):
    """Million points of the job's scan file (input.scan), from its header."""
    from cubeseg.io.source import count_points

    scan_index = scan_read_settings(wildcards)["scan_index"]
    path = _present(input.scan)
    try:
        return count_points(path, scan_index) / 1e6
    except Exception:  # the job itself reports why
        return os.path.getsize(path) / MIN_BYTES_PER_POINT / 1e6


def spherical_points(wildcards, input):
    """Million points of the scan, from the footer of its spherical Parquet (an input of
    every per-scan rule after spherical)."""
    from cubeseg.io.stores import open_spherical

    path = f"results/spherical/{wildcards.scan}.parquet"
    return open_spherical(_present(path), columns=()).n_points / 1e6


def plot_points(wildcards, input):
    """Million points of a plot: its stations' spherical Parquets (input.spherical)."""
    from cubeseg.io.stores import open_spherical

    return (
        sum(open_spherical(_present(p), columns=()).n_points for p in input.spherical)
        / 1e6
    )


def file_points(key):
    """A size function: million points of the job's input file ``input[key]`` (a merged
    cloud, or its labelled LAZ), from its header."""

    def points(wildcards, input):
        from cubeseg.io.source import count_points

        return count_points(_present(input[key])) / 1e6

    return points


def labeled_points(wildcards, input):
    """Million points of each labelled LAZ of the job (input.labeled), from its header."""
    from cubeseg.io.source import count_points

    return [count_points(_present(p)) / 1e6 for p in input.labeled]


def largest_labeled_points(wildcards, input):
    """Million points of the job's largest labelled scan (evaluate holds one at a time)."""
    return max(labeled_points(wildcards, input), default=0)


def all_labeled_points(wildcards, input):
    """Million points of all the job's labelled scans (evaluate reads each once)."""
    return sum(labeled_points(wildcards, input))


def synthetic_rays(wildcards, input):
    """Million rays of a synthetic scan, from its settings (every hit is a point; the
    default plots hit with 92 % of them)."""
    from cubeseg.synthetic.scanner import ScanSettings, scan_geometry

    settings = SCANS[wildcards.scan].settings
    step = settings.get("angular_step_deg", ScanSettings.angular_step_deg)
    fov = settings.get("vertical_fov_deg", ScanSettings.vertical_fov_deg)
    az, el = scan_geometry(step, fov)
    return len(az) * len(el) / 1e6


def synthetic_photo_pixels(wildcards, input):
    """Million pixels of a synthetic photo set, from its settings."""
    from cubeseg.synthetic.camera import PhotoSettings

    settings = PHOTOS[wildcards.photoset].settings
    n = settings.get("count", PhotoSettings.count)
    width = settings.get("width", PhotoSettings.width)
    height = settings.get("height", PhotoSettings.height)
    return n * width * height / 1e6


def face_pixels(wildcards, input):
    """Million pixels of a scan's faces (views x faces x face_size^2), from the config."""
    p = config["projection"]
    return len(p["yaw_offsets_deg"]) * len(p["faces"]) * p["face_size"] ** 2 / 1e6


def photo_count(wildcards, input):
    """Photos of the job's photo set (input.photos)."""
    from cubeseg.segmentation.photos import read_photo_set

    return len(read_photo_set(_present(input.photos)))


#: Training time per pixel of an encoder against resnet18's (measured: vgg16 6.7x, the
#: paper's; unmeasured encoders take 3x).
ENCODER_COST = {"resnet18": 1.0, "vgg16": 7.0}


def training_work(wildcards, input):
    """Training images x epochs of the job's training set (input.dataset), counted at
    128 px with resnet18's cost per pixel."""
    from cubeseg.segmentation.photos import read_photo_set

    m = config["model"]
    images = len(read_photo_set(_present(input.dataset)))
    per_image = (m["train_size"] / 128) ** 2 * ENCODER_COST.get(m["encoder"], 3.0)
    return images * m["epochs"] * per_image


def round_steps(selfmodel):
    """The Adam steps of a self-trained model's round (selftrain.steps: one number, or one
    per round with the last one for later rounds)."""
    steps = config["selftrain"]["steps"]
    if isinstance(steps, int):
        return steps
    return steps[min(SELF_MODELS[selfmodel].round, len(steps)) - 1]


def selftrain_settings(wildcards):
    """Config selftrain as train_selftrain takes it: the round's steps, no workflow keys."""
    skip = ("enabled", "teachers", "regime", "rounds", "agree_with")
    settings = {k: v for k, v in config["selftrain"].items() if k not in skip}
    return {**settings, "steps": round_steps(wildcards.selfmodel)}


def selftrain_agree(wildcards):
    """The datasets whose labels must agree with the teacher's (selftrain.agree_with)."""
    return list(SELF_MODELS[wildcards.selfmodel].agree_with)


def selftrain_work(wildcards, input):
    """Crops of the job (steps x batch size), counted at 192 px."""
    st = config["selftrain"]
    return (
        round_steps(wildcards.selfmodel)
        * st["batch_size"]
        * (st["crop"] / 192) ** 2
        / 8
    )
