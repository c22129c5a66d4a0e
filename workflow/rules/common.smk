# Helpers shared by every stage: the resolved config, wildcard constraints, input functions.
import re
from pathlib import Path

from cubeseg.config import resolve_config

# resolve_config checks the names before any job runs: no scan or dataset may take a
# reserved name (all, color_baseline, 3dfin: cubeseg.config.RESERVED_NAMES).
RESOLVED = resolve_config(config)
SCANS = RESOLVED.scans
PHOTOS = RESOLVED.photos
DATASETS = RESOLVED.datasets
BASELINE = "color_baseline"
# The models evaluated: every dataset, plus the colour-only baseline when enabled.
MODELS = list(DATASETS) + ([BASELINE] if config["evaluation"]["color_baseline"] else [])


# Peers: other methods that label the scans' points (no faces, no predictions store); they
# are evaluated with the models but get no overlays (docs/threedfin.md).
THREEDFIN = "3dfin"
PEERS = [THREEDFIN] if config["peers"]["threedfin"]["enabled"] else []


# Every (model, scan) pair the evaluation covers, in one fixed order; IMAGE_PAIRS are those
# with a predictions store (the image IoU), i.e. the models but not the peers.
EVAL_PAIRS = [(m, s) for m in MODELS + PEERS for s in SCANS]
IMAGE_PAIRS = [(m, s) for m, s in EVAL_PAIRS if m in MODELS]


def scan_origin(scan):
    """The scanner position of a scan in its file's coordinates (0, 0, 0 unless configured)."""
    entry = SCANS[scan]
    if entry.kind == "synthetic":
        return [0.0, 0.0, 0.0]
    return [float(v) for v in entry.settings["origin"]]


def _alternatives(names):
    """A regex matching exactly one of the given names (nothing when there is none)."""
    return "|".join(re.escape(n) for n in names) or "(?!)"


wildcard_constraints:
    scan=_alternatives(SCANS),
    photoset=_alternatives(PHOTOS),
    dataset=_alternatives(DATASETS),
    model=_alternatives(MODELS),


def scan_source(wildcards):
    """The scan file a scan's points come from: rendered (synthetic) or the user's file."""
    entry = SCANS[wildcards.scan]
    if entry.kind == "synthetic":
        return f"results/scans/{wildcards.scan}.laz"
    return entry.path


def scan_read_settings(wildcards):
    """Reader settings (origin, yaw, colour source, scan index) of a scan."""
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


def ground_for_reproject(wildcards):
    """The ground file when ground points must not be stem or the refinement needs heights.

    The colour baseline stays colour-only: no ground, no refinement."""
    g = config["ground"]
    if g["method"] == "none" or wildcards.model == BASELINE:
        return []
    if not (g["forbid_stem"] or config["refinement"]["enabled"]):
        return []
    return f"results/ground/{wildcards.scan}.parquet"


def refinement_settings(wildcards):
    """Settings of the 3D refinement, or None when it is off (and for the colour baseline)."""
    r = config["refinement"]
    if not r["enabled"] or wildcards.model == BASELINE:
        return None
    return {k: v for k, v in r.items() if k != "enabled"}


def forbid_ground(wildcards):
    """Whether ground points lose their stem label (never for the colour baseline)."""
    return bool(config["ground"]["forbid_stem"]) and wildcards.model != BASELINE


def ground_for_infer(wildcards):
    """The ground file when ground pixels are masked before inference."""
    g = config["ground"]
    if g["method"] == "none" or not g["mask_faces"]:
        return []
    return f"results/ground/{wildcards.scan}.parquet"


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
INVENTORY_PAIRS = [(m, s) for m in MODELS + INVENTORY_PEERS for s in SCANS]


def scan_truth(scan):
    """The per-tree truth table of a scan (synthetic scans only), or None."""
    if SCANS[scan].kind == "synthetic":
        return f"results/scans/{scan}.trees.csv"
    return None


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
    files += [
        f"{b}/{rule}/{s}.tsv"
        for rule in ("spherical", "cubemap", "ground")
        for s in SCANS
    ]
    files += [f"{b}/{rule}/{d}.tsv" for rule in ("dataset", "train") for d in DATASETS]
    files += [f"{b}/infer/{d}/{s}.tsv" for d in DATASETS for s in SCANS]
    if BASELINE in MODELS:
        files += [f"{b}/color_baseline_train.tsv"]
        files += [f"{b}/color_baseline_predict/{s}.tsv" for s in SCANS]
    files += [f"{b}/reproject/{m}/{s}.tsv" for m in MODELS for s in SCANS]
    files += [f"{b}/threedfin/{s}.tsv" for s in SCANS if THREEDFIN in PEERS]
    files += [f"{b}/evaluate.tsv"]
    files += [f"{b}/inventory/{m}/{s}.tsv" for m, s in INVENTORY_PAIRS]
    return files
