"""Tests of cubeseg.evaluation (evaluate, metrics, clustering, tables) on constructed scans with known answers."""

from __future__ import annotations

import logging
import math

import numpy as np
import pandas as pd
import pytest
from evaluate_helpers import (
    Scene,
    blank_images,
    standard_scene,
    write_faces,
    write_labeled_laz,
    write_predictions,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.evaluation import tables
from cubeseg.evaluation.clustering import cluster_points
from cubeseg.evaluation.evaluate import EvalSettings, evaluate_all, evaluate_scan, make_entries
from cubeseg.evaluation.metrics import image_iou
from cubeseg.evaluation.points import has_ground_truth, read_stem_points
from cubeseg.evaluation.tables import IMAGE_IOU_COLUMNS, METRICS_COLUMNS, write_tables

SPEC_METRICS = (
    "dataset, scan, trees, tp, fp, fn, partial, precision, recall, f1, strict_tp, strict_fp, "
    "strict_fn, strict_f1, image_iou_min, image_iou_mean, image_iou_max, point_iou, "
    "paper_fp, paper_precision, paper_f1, net_tp, net_fp, net_fn, net_partial, net_precision, "
    "net_recall, net_f1, net_strict_tp, net_strict_fp, net_strict_fn, net_strict_f1, "
    "net_point_iou, net_paper_fp, net_paper_precision, net_paper_f1"
).split(", ")
NET_METRICS = [c for c in SPEC_METRICS if c.startswith("net_")]
SPEC_IMAGE = ["dataset", "scan", "view", "face", "iou"]


@pytest.fixture
def images(tmp_path):
    return blank_images(tmp_path / "faces.zarr", tmp_path / "pred.zarr")


def _eval(tmp_path, scene, images, name="scan", **kw):
    laz = scene.write(tmp_path / f"{name}.laz")
    return evaluate_scan(laz, *images, EvalSettings(**kw), dataset="ds", scan=name)


def _brute_point_iou(scene, r=15.0):
    xyz, gt, _, pred, _ = scene.arrays()
    inr = np.hypot(xyz[:, 0], xyz[:, 1]) <= r
    g, p = (gt == 1) & inr, (pred == 1) & inr
    return (g & p).sum() / (g | p).sum()


# ----------------------------------------------------------------- counting


def test_standard_scene_counts(tmp_path, images):
    sc = standard_scene()
    row, table = _eval(tmp_path, sc, images)
    got = {k: row[k] for k in ("trees", "tp", "fp", "fn", "partial")}
    # FPs within the detection range: the pole; the paper's rule adds the 20 m tree.
    assert got == {"trees": 3, "tp": 2, "fp": 1, "fn": 1, "partial": 1}
    assert (row["strict_tp"], row["strict_fp"], row["strict_fn"]) == (2, 1, 1)
    assert row["precision"] == pytest.approx(2 / 3)
    assert row["recall"] == pytest.approx(2 / 3)
    p, r = 2 / 3, 2 / 3
    assert row["f1"] == pytest.approx(2 * p * r / (p + r))
    assert row["strict_f1"] == pytest.approx(row["f1"])
    assert row["paper_fp"] == 2
    assert row["paper_precision"] == pytest.approx(2 / 4)
    p = 2 / 4
    assert row["paper_f1"] == pytest.approx(2 * p * r / (p + r))
    # instances: tree 1, tree 2 (lower part), tree 3, pole; isolated points dropped
    assert row["instances"] == 4
    assert row["point_iou"] == pytest.approx(_brute_point_iou(sc))
    assert list(table.columns[:5]) == SPEC_IMAGE


def test_partial_threshold_follows_setting(tmp_path, images):
    sc = standard_scene()
    row, _ = _eval(tmp_path, sc, images, partial_fraction=0.2)
    assert row["partial"] == 0  # about 30 % of tree 2 is labelled
    row, _ = _eval(tmp_path, sc, images, partial_fraction=1.0)
    assert row["partial"] == 1  # tree 1 is fully labelled, so not partial even at 100 %
    sc.pred[1][0] = 0  # one unlabelled stem point on tree 1
    row, _ = _eval(tmp_path, sc, images, partial_fraction=1.0)
    assert row["partial"] == 2


def test_detection_range_moves_trees_in_and_out(tmp_path, images):
    sc = standard_scene()
    row, _ = _eval(tmp_path, sc, images, detection_range_m=25.0)
    # the 20 m tree becomes a TP, its instance no longer a FP
    assert (row["trees"], row["tp"], row["fp"], row["fn"]) == (4, 3, 1, 1)


def test_merged_trees_differ_in_strict_counting(tmp_path, images):
    sc = Scene()
    sc.ground()
    sc.cylinder((3.0, 3.0), radius=0.1, tree=1)
    sc.cylinder((3.25, 3.0), radius=0.1, tree=2)  # 5 cm gap: one predicted instance
    row, _ = _eval(tmp_path, sc, images)
    assert row["instances"] == 1
    assert (row["trees"], row["tp"], row["fp"], row["fn"]) == (2, 2, 0, 0)
    assert row["f1"] == 1.0
    assert (row["strict_tp"], row["strict_fp"], row["strict_fn"]) == (1, 0, 1)
    assert row["strict_f1"] == pytest.approx(2 / 3)


def test_stem_base_decides_range_for_leaning_trees(tmp_path, images):
    sc = Scene()
    sc.cylinder((14.5, 0.0), (18.5, 0.0), tree=1, height=10.0)  # base in, mean xy out
    sc.cylinder((0.0, 15.6), (0.0, 12.0), tree=2, height=10.0, labelled=0.0)  # base out, mean in
    row, _ = _eval(tmp_path, sc, images)
    # by the mean of the whole stem this would be trees 1, tp 0, fn 1, fp 1
    assert (row["trees"], row["tp"], row["fn"], row["fp"]) == (1, 1, 0, 0)


def test_origin_shifts_the_range_centre(tmp_path, images):
    sc = standard_scene()
    xyz, gt, tree, pred, cls = sc.arrays()
    shift = np.array([1000.0, -500.0, 30.0])
    laz = write_labeled_laz(
        tmp_path / "shifted.laz", xyz + shift, pred, gt_label=gt, tree_id=tree, classification=cls
    )
    row, _ = evaluate_scan(laz, *images, dataset="ds", scan="s", origin=tuple(shift))
    base, _ = _eval(tmp_path, sc, images)
    for col in ("trees", "tp", "fp", "fn", "partial", "strict_tp", "point_union"):
        assert row[col] == base[col]


def test_without_tree_id_trees_are_clustered_gt_stems(tmp_path, images):
    sc = standard_scene()
    laz = sc.write(tmp_path / "notree.laz", with_tree_id=False)
    row, _ = evaluate_scan(laz, *images, dataset="ds", scan="s")
    assert (row["trees"], row["tp"], row["fp"], row["fn"], row["partial"]) == (3, 2, 1, 1, 1)
    assert row["paper_fp"] == 2


def test_chunked_reading_matches_single_chunk(tmp_path, images):
    sc = standard_scene()
    laz = sc.write(tmp_path / "s.laz")
    a, _ = evaluate_scan(laz, *images, dataset="ds", scan="s")
    b, _ = evaluate_scan(laz, *images, EvalSettings(chunk_points=777), dataset="ds", scan="s")
    assert a == b


def test_nothing_labelled_equals_all_background(tmp_path, images):
    sc = standard_scene()
    for p in sc.pred:
        p[:] = 0
    faces, pred = images
    prob = np.full((1, 1, 8, 8), 0.1, dtype=np.float32)
    write_predictions(pred, prob)
    row, _ = _eval(tmp_path, sc, (faces, pred))
    trees = row["trees"]
    assert trees > 0 and row["gt_points_in_range"] > 0
    assert (row["tp"], row["fp"], row["fn"], row["partial"]) == (0, 0, trees, 0)
    assert (row["strict_tp"], row["strict_fp"], row["strict_fn"], row["paper_fp"]) == (
        0,
        0,
        trees,
        0,
    )
    for col in ("precision", "recall", "f1", "strict_f1", "point_iou", "image_iou_max"):
        assert row[col] == 0, col


# ----------------------------------------------------------------- images


def test_image_iou_constructed_masks_with_nan():
    s = 8
    gt = np.zeros((s, s), dtype=np.uint8)
    gt[1:, 2:4] = 1  # 14 pixels
    prob = np.zeros((s, s), dtype=np.float32)
    prob[1:, 3:5] = 0.5  # 14 pixels at exactly the threshold: stem
    prob[0, :] = np.nan  # empty row: background
    point_index = np.where(np.isnan(prob), -1, 1)
    iou, inter, union, gt_pixels = image_iou(prob, gt, point_index, threshold=0.5)
    assert (inter, union, gt_pixels) == (7, 21, 14)
    assert iou == pytest.approx(7 / 21)
    # a prob on an empty pixel is ignored when point_index says it is empty
    prob2 = prob.copy()
    prob2[0, :] = 0.9
    assert image_iou(prob2, gt, point_index)[1:3] == (7, 21)
    assert image_iou(prob2, gt)[2] == 21 + s
    # no stem anywhere -> NaN
    assert math.isnan(image_iou(np.full((s, s), np.nan), np.zeros((s, s)))[0])


@settings(max_examples=50, deadline=None)
@given(
    arrays(np.float32, (6, 6), elements=st.floats(0, 1, width=32) | st.just(np.nan)),
    arrays(np.uint8, (6, 6), elements=st.integers(0, 1)),
)
def test_image_iou_bounds_and_symmetry(prob, gt):
    iou, inter, union, _ = image_iou(prob, gt)
    pred = (np.nan_to_num(prob, nan=0.0) >= 0.5).astype(np.float32)
    assert inter <= union
    swapped = image_iou(gt.astype(np.float32), pred)
    assert swapped[1:3] == (inter, union)
    if union:
        assert 0.0 <= iou <= 1.0
    else:
        assert math.isnan(iou)


def test_image_table_rows_and_names(tmp_path):
    s = 6
    point_index = np.zeros((2, 3, s, s), dtype=np.int64)
    point_index[:, :, 0, :] = -1
    gt = np.zeros((2, 3, s, s), dtype=np.uint8)
    gt[0, 1, 2:, :2] = 1
    prob = np.full((2, 3, s, s), 0.2, dtype=np.float32)
    prob[:, :, 0, :] = np.nan
    prob[0, 1, 2:, :1] = 0.8
    faces = write_faces(tmp_path / "f.zarr", point_index, gt_mask=gt, faces=["px", "py", "nx"])
    pred = write_predictions(tmp_path / "p.zarr", prob)
    sc = standard_scene()
    row, table = _eval(tmp_path, sc, (faces, pred))
    assert list(table["view"]) == [0, 0, 0, 1, 1, 1]
    assert list(table["face"]) == ["px", "py", "nx"] * 2
    assert table["iou"].iloc[1] == pytest.approx(0.5)
    assert table["iou"].drop(index=1).isna().all()
    assert row["image_iou_min"] == row["image_iou_max"] == row["image_iou_mean"] == 0.5
    assert row["gt_stem_images"] == 1


@pytest.mark.parametrize(
    ("stores", "match"),
    [
        (
            "other predictions",
            r"p2\.zarr: it does not belong to the faces store .*f\.zarr: .prob. has shape "
            r"\(1, 1, 4, 4\).*the .infer. rule",
        ),
        (
            "faces without gt_mask",
            r"f\.zarr: array 'gt_mask' missing: the scan was projected without gt_label",
        ),
    ],
)
def test_stores_that_do_not_fit_are_format_errors(tmp_path, stores, match):
    if stores == "other predictions":  # a shape mismatch
        faces, _ = blank_images(tmp_path / "f.zarr", tmp_path / "p.zarr")
        pred = write_predictions(tmp_path / "p2.zarr", np.zeros((1, 1, 4, 4)))
    else:
        faces = write_faces(tmp_path / "f.zarr", np.zeros((1, 1, 4, 4), dtype=np.int64))
        pred = write_predictions(tmp_path / "p.zarr", np.zeros((1, 1, 4, 4)))
    laz = standard_scene().write(tmp_path / "s.laz")
    with pytest.raises(FormatError, match=match):
        evaluate_scan(laz, faces, pred, dataset="d", scan="s")


# ----------------------------------------------------------------- clustering


def test_cluster_points_drops_small_and_splits_far():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (50, 3))
    b = rng.uniform(0, 1, (50, 3)) + [5, 0, 0]
    c = rng.uniform(0, 0.01, (3, 3)) + [0, 9, 0]
    lab = cluster_points(np.vstack([a, b, c]), 0.3, min_cluster_points=10)
    assert len(set(lab[:50])) == 1 and len(set(lab[50:100])) == 1
    assert lab[0] != lab[50]
    assert (lab[100:] == -1).all()
    assert set(lab[:100]) == {0, 1}
    assert cluster_points(np.empty((0, 3)), 0.3).shape == (0,)


def _brute_partition(xyz, d):
    vox = np.floor(xyz / d).astype(np.int64)
    n = len(xyz)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if np.abs(vox[i] - vox[j]).max() <= 1:
                parent[find(i)] = find(j)
    return [find(i) for i in range(n)]


def _same_partition(a, b):
    pairs = {(x, y) for x, y in zip(a, b, strict=True)}
    return len(pairs) == len(set(a)) == len(set(b))


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 40), st.just(3)), elements=st.floats(-3, 3)),
    st.floats(0.2, 1.5),
)
def test_cluster_points_is_voxel_connectivity(xyz, d):
    lab = cluster_points(xyz, d, min_cluster_points=1)
    assert (lab >= 0).all()
    assert _same_partition(list(lab), _brute_partition(xyz, d))
    # points closer than d in every axis always share a cluster
    cheb = np.abs(xyz[:, None, :] - xyz[None, :, :]).max(axis=2)
    i, j = np.nonzero(cheb < d)
    assert (lab[i] == lab[j]).all()
    # order of the points does not change the grouping
    perm = np.random.default_rng(0).permutation(len(xyz))
    assert _same_partition(list(cluster_points(xyz[perm], d)), list(lab[perm]))


def test_cluster_points_rejects_bad_distance():
    with pytest.raises(ConfigError, match="cluster_distance_m must be > 0"):
        cluster_points(np.zeros((3, 3)), 0.0)


# ----------------------------------------------------------------- tables


def _row(dataset, scan, **counts):
    # the counts and raw sums a scan's row carries (paper_fp left out: it is optional)
    names = [c for c in tables._COUNT_COLUMNS if c != "paper_fp"] + tables._RAW_COLUMNS
    base = dict.fromkeys(names, 0)
    base.update(counts, dataset=dataset, scan=scan)
    return base


def _imgs(dataset, scan, ious):
    return pd.DataFrame(
        {
            "dataset": dataset,
            "scan": scan,
            "view": 0,
            "face": [f"f{i}" for i in range(len(ious))],
            "iou": ious,
        }
    )


def test_all_row_sums_and_recomputes(tmp_path):
    a = _row("d1", "s2", trees=4, tp=3, fp=0, fn=1, partial=1, strict_tp=3, strict_fn=1)
    a.update(point_intersection=10, point_union=40)
    b = _row("d1", "s1", trees=2, tp=1, fp=3, fn=1, strict_tp=1, strict_fp=3, strict_fn=1)
    b.update(point_intersection=30, point_union=40)
    c = _row("d2", "s1", trees=1, tp=1, strict_tp=1, point_intersection=1, point_union=1)
    results = [
        (a, _imgs("d1", "s2", [0.2, np.nan])),
        (b, _imgs("d1", "s1", [0.6, 0.4])),
        (c, _imgs("d2", "s1", [1.0])),
    ]
    mcsv, icsv = tmp_path / "out" / "metrics.csv", tmp_path / "out" / "image_iou.csv"
    write_tables(results, mcsv, icsv)
    m = pd.read_csv(mcsv)
    assert list(m.columns) == SPEC_METRICS
    assert list(zip(m["dataset"], m["scan"], strict=True)) == [
        ("d1", "s1"),
        ("d1", "s2"),
        ("d1", "all"),
        ("d2", "s1"),
        ("d2", "all"),
    ]
    tot = m.iloc[2]
    assert (tot.trees, tot.tp, tot.fp, tot.fn, tot.partial) == (6, 4, 3, 2, 1)
    assert (tot.strict_tp, tot.strict_fp, tot.strict_fn) == (4, 3, 2)
    assert tot.precision == pytest.approx(4 / 7)  # not the mean of 1.0 and 0.25
    assert tot.recall == pytest.approx(4 / 6)
    assert tot.f1 == pytest.approx(2 * 4 / (2 * 4 + 3 + 2))
    assert tot.point_iou == pytest.approx(40 / 80)
    assert (tot.image_iou_min, tot.image_iou_max) == (0.2, 0.6)
    assert tot.image_iou_mean == pytest.approx(0.4)
    i = pd.read_csv(icsv)
    assert list(i.columns) == SPEC_IMAGE
    assert len(i) == 5
    assert not list(tmp_path.joinpath("out").glob(".*"))  # no temporary left behind


def test_scan_named_all_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match="'all'.*reserved"):
        write_tables([(_row("d", "all"), _imgs("d", "all", []))], tmp_path / "m", tmp_path / "i")


def test_evaluate_all_end_to_end_skips_scans_without_truth(tmp_path, images, caplog):
    faces, pred = images
    truth = standard_scene().write(tmp_path / "truth.laz")
    nogt = standard_scene().write(tmp_path / "nogt.laz", with_gt=False)
    assert has_ground_truth(truth) and not has_ground_truth(nogt)
    entries = make_entries(
        ["ds", "ds", "other"],
        ["plot1", "user", "plot1"],
        [truth, nogt, truth],
        [faces] * 3,
        [pred] * 3,
    )
    mcsv, icsv = tmp_path / "metrics.csv", tmp_path / "image_iou.csv"
    with caplog.at_level(logging.INFO, logger="cubeseg.evaluation.evaluate"):
        frame = evaluate_all(
            entries, mcsv, icsv, EvalSettings(threshold=0.5, detection_range_m=15.0)
        )
    assert any("ds/user: skipped" in r.getMessage() for r in caplog.records)
    m = pd.read_csv(mcsv)
    assert list(m.columns) == SPEC_METRICS
    assert list(m["scan"]) == ["plot1", "all", "plot1", "all"]
    assert m.loc[0, "tp"] == m.loc[1, "tp"] == 2
    assert len(frame) == 4
    assert list(pd.read_csv(icsv).columns) == SPEC_IMAGE


def test_evaluate_all_with_no_truth_writes_headers(tmp_path, images):
    nogt = standard_scene().write(tmp_path / "nogt.laz", with_gt=False)
    entries = make_entries(["ds"], ["u"], [nogt], [images[0]], [images[1]])
    evaluate_all(entries, tmp_path / "m.csv", tmp_path / "i.csv")
    assert (tmp_path / "m.csv").read_text().strip() == ",".join(SPEC_METRICS)
    assert (tmp_path / "i.csv").read_text().strip() == ",".join(SPEC_IMAGE)


def test_bad_settings_and_entries(tmp_path, images):
    with pytest.raises(ConfigError, match="valid settings are"):
        EvalSettings.from_config({"detection_range": 3})
    with pytest.raises(ConfigError, match="equal length"):
        make_entries(["a"], ["b", "c"], [], [], [])
    with pytest.raises(ConfigError, match="equal length"):
        make_entries(["a"], ["b"], ["l"], ["f"], ["p"], origins=[])
    assert make_entries(["a"], ["b"], ["l"], ["f"], ["p"], origins=[[1, 2, 3]])[0]["origin"] == (
        1.0,
        2.0,
        3.0,
    )
    truth = standard_scene().write(tmp_path / "t.laz")
    with pytest.raises(ConfigError, match="detection_range_m must be > 0"):
        evaluate_scan(truth, *images, EvalSettings(detection_range_m=0), dataset="d", scan="s")


def test_unreadable_and_unlabelled_scans(tmp_path, images):
    bad = tmp_path / "bad.laz"
    bad.write_bytes(b"not a las file")
    with pytest.raises(ScanReadError, match="bad.laz"):
        has_ground_truth(bad)
    with pytest.raises(ScanReadError, match="not found"):
        has_ground_truth(tmp_path / "missing.laz")
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams("gt_label", np.uint8)])
    las = laspy.LasData(header)
    las.x = las.y = las.z = np.zeros(3)
    las.write(str(tmp_path / "raw.laz"))
    with pytest.raises(
        FormatError,
        match=r"dimension\(s\) stem_label missing .*expected a labelled LAS/LAZ written by the 'reproject' rule",
    ):
        evaluate_scan(tmp_path / "raw.laz", *images, dataset="d", scan="s")


def test_column_constants_match_the_spec():
    assert METRICS_COLUMNS == SPEC_METRICS
    assert IMAGE_IOU_COLUMNS == SPEC_IMAGE


def test_fp_range_limits_false_positives(tmp_path, images):
    sc = standard_scene()  # FPs: the tree at 20 m and the pole at 8.5 m
    default, _ = _eval(tmp_path, sc, images)  # FPs within the 15 m detection range
    wide, _ = _eval(tmp_path, sc, images, fp_range_m=25.0)
    assert default["fp"] == 1 and wide["fp"] == 2
    assert (default["strict_fp"], wide["strict_fp"]) == (1, 2)
    assert wide["tp"] == default["tp"] and wide["strict_tp"] == default["strict_tp"]
    # The paper's rule: every instance overlapping no in-range tree, wherever it is.
    assert default["paper_fp"] == wide["paper_fp"] == 2
    tp, fn = default["tp"], default["fn"]
    assert default["paper_precision"] == pytest.approx(tp / (tp + 2))
    assert default["paper_f1"] == pytest.approx(2 * tp / (2 * tp + 2 + fn))
    assert default["f1"] == pytest.approx(2 * tp / (2 * tp + 1 + fn))
    nothing = _eval(tmp_path, sc, images, fp_range_m=5.0)[0]
    assert nothing["fp"] == nothing["strict_fp"] == 0 and nothing["paper_fp"] == 2
    with pytest.raises(ConfigError, match="fp_range_m must be > 0, or null"):
        _eval(tmp_path, sc, images, fp_range_m=-1)


def test_fp_range_is_judged_at_the_instance_base() -> None:
    """A tree just beyond the range leaning into it is no FP; a pole inside the range is."""
    from cubeseg.evaluation.metrics import count_trees
    from cubeseg.evaluation.points import ScanPoints

    z = np.linspace(0.0, 6.0, 300)
    lean = np.c_[15.4 - 0.15 * z, np.zeros(300), z]  # base at 15.4 m, top at 14.5 m
    pole = np.c_[np.full(300, 14.5), np.full(300, 3.0), z / 2]  # at hypot(14.5, 3) = 14.8 m
    xyz = np.r_[lean, pole]
    gt = np.r_[np.ones(300, bool), np.zeros(300, bool)]
    tree_id = np.r_[np.full(300, 7, np.int64), np.zeros(300, np.int64)]
    pts = ScanPoints(xyz=xyz, gt=gt, pred=np.ones(600, bool), tree_id=tree_id, n_points=600,
                      point_intersection=0, point_union=0, gt_points_in_range=0,
                      pred_points_in_range=0)  # fmt: skip
    counts = count_trees(pts, detection_range_m=15.0, cluster_distance_m=0.3,
                          min_cluster_points=10, partial_fraction=0.6, fp_range_m=None)  # fmt: skip
    assert counts["trees"] == 0  # the tree's base is beyond 15 m: not scored
    assert counts["fp"] == counts["strict_fp"] == 1  # the pole only
    assert counts["paper_fp"] == 2


def test_split_tree_gives_one_strict_fp(tmp_path, images):
    sc = Scene()
    sc.cylinder((5.0, 0.0), tree=1)
    z = sc.xyz[-1][:, 2]
    sc.pred[-1][(z > 0.5) & (z < 1.5)] = 0  # a 1 m unlabelled band: two instances
    row, _ = _eval(tmp_path, sc, images)
    assert row["instances"] == 2
    assert (row["tp"], row["fp"], row["fn"]) == (1, 0, 0)
    assert (row["strict_tp"], row["strict_fp"], row["strict_fn"]) == (1, 1, 0)


def test_drop_short_instances_keeps_vertical_stems_only() -> None:
    from cubeseg.evaluation.clustering import drop_short_instances

    inst = np.array([0, 0, 0, 1, 1, 2, 2, -1])
    z = np.array([0.0, 1.0, 2.5, 0.0, 0.4, 3.0, 4.1, 9.0])
    out = drop_short_instances(inst, z, 1.0)
    # instance 1 spans 0.4 m: dropped; 0 and 2 kept and renumbered 0, 1
    assert out.tolist() == [0, 0, 0, -1, -1, 1, 1, -1]
    assert drop_short_instances(inst, z, 0.0).tolist() == inst.tolist()


def test_flat_false_detections_are_not_counted_as_trees(tmp_path) -> None:
    """A flat patch of stem labels on the ground is a FP at height 0 and nothing at 1 m."""
    from cubeseg.evaluation.metrics import count_trees
    from cubeseg.evaluation.points import ScanPoints

    rng = np.random.default_rng(0)
    stem = np.c_[np.full(200, 5.0), np.zeros(200), np.linspace(0, 4, 200)]
    patch = np.c_[rng.uniform(8, 9, 200), rng.uniform(0, 1, 200), rng.uniform(0, 0.1, 200)]
    xyz = np.r_[stem, patch]
    gt = np.r_[np.ones(200, bool), np.zeros(200, bool)]
    tree_id = np.r_[np.ones(200, np.int64), np.zeros(200, np.int64)]
    pts = ScanPoints(xyz=xyz, gt=gt, pred=np.ones(400, bool), tree_id=tree_id, n_points=400,
                      point_intersection=0, point_union=0, gt_points_in_range=0,
                      pred_points_in_range=0)  # fmt: skip
    kw = dict(detection_range_m=15.0, cluster_distance_m=0.3, min_cluster_points=10,
              partial_fraction=0.6, fp_range_m=None)  # fmt: skip
    assert count_trees(pts, **kw, min_instance_height_m=0.0)["fp"] == 1
    counts = count_trees(pts, **kw, min_instance_height_m=1.0)
    assert counts["fp"] == 0 and counts["tp"] == 1


def test_stem_instance_gives_the_predicted_instances(tmp_path, images):
    """A labelled scan's own stem_instance ids are the instances (not re-clustered)."""
    from evaluate_helpers import write_labeled_laz

    z = np.linspace(0.0, 4.0, 200)
    stem = np.c_[np.full(200, 5.0), np.zeros(200), z]
    xyz = np.r_[stem, stem + [0.0, 0.0, 6.0]]  # one tree seen in two pieces 2 m apart
    gt = np.ones(400, np.uint8)
    tid = np.ones(400, np.int32)
    label = np.ones(400, np.uint8)
    one = write_labeled_laz(tmp_path / "one.laz", xyz, label, gt_label=gt, tree_id=tid,
                            stem_instance=np.ones(400, np.uint32))  # fmt: skip
    two = write_labeled_laz(tmp_path / "two.laz", xyz, label, gt_label=gt, tree_id=tid)
    row1, _ = evaluate_scan(one, *images, dataset="d", scan="s")
    row2, _ = evaluate_scan(two, *images, dataset="d", scan="s")
    assert row1["instances"] == 1 and (row1["strict_tp"], row1["strict_fp"]) == (1, 0)
    assert row2["instances"] == 2 and (row2["strict_tp"], row2["strict_fp"]) == (1, 1)


# ----------------------------------------------------------------- the network alone (net_)


def _line(x, y, n=200, z0=-1.5, height=6.0):
    return np.c_[np.full(n, x), np.full(n, y), np.linspace(z0, z0 + height, n)]


def _net_scan(path, *, with_stem_prob=True):
    """A scan whose network labels (stem_prob) differ from its final labels (stem_label).

    - tree 1 at (5, 0): stem in both (prob 0.9), stem_instance 1;
    - tree 2 at (0, -8): the final labels dropped it; the network labels its lowest 60 of
      200 points (prob exactly the threshold, 0.5; the rest 0.3): a partial net TP;
    - tree 3 at (-4, 6): stem in the final labels (stem_instance 2) but stem_prob NaN (no
      view labelled it: the completion did): a net FN;
    - tree 4 at (20, 0): out of range, stem in both (stem_instance 3): paper_fp in both;
    - a 4 m pole at (-6, 2), prob 0.7, dropped by the refinement: a net FP;
    - a flat 20 x 20 ground patch at (8, 3), prob 0.95, dropped by the ground rule: net
      stem points in range, but no instance (flat);
    - a pole at (3, 6) at prob 0.49 and background points (prob 0.1 or NaN): no one's stem.
    """
    rng = np.random.default_rng(3)
    g = np.arange(20) * 0.05
    patch = np.c_[8.0 + np.repeat(g, 20), 3.0 + np.tile(g, 20), np.full(400, -1.5)]
    r, a = rng.uniform(10, 14, 300), rng.uniform(0, 2 * np.pi, 300)
    background = np.c_[r * np.cos(a), r * np.sin(a), np.full(300, -1.5)]
    lower = np.arange(200) < 60
    # (xyz, gt_label, tree_id, stem_label, stem_prob, stem_instance)
    parts = [
        (_line(5.0, 0.0), 1, 1, 1, 0.9, 1),
        (_line(0.0, -8.0), 1, 2, 0, np.where(lower, 0.5, 0.3), 0),
        (_line(-4.0, 6.0), 1, 3, 1, np.nan, 2),
        (_line(20.0, 0.0), 1, 4, 1, 0.9, 3),
        (_line(-6.0, 2.0, n=100, height=4.0), 0, 0, 0, 0.7, 0),
        (patch, 0, 0, 0, 0.95, 0),
        (_line(3.0, 6.0, n=100, height=4.0), 0, 0, 0, 0.49, 0),
        (background, 0, 0, 0, np.where(np.arange(300) < 150, 0.1, np.nan), 0),
    ]

    def column(k: int) -> np.ndarray:
        return np.concatenate([np.broadcast_to(np.asarray(p[k], float), len(p[0])) for p in parts])

    xyz = np.concatenate([p[0] for p in parts])
    gt, tid, label, prob, inst = (column(k) for k in range(1, 6))
    return write_labeled_laz(
        path, xyz, label.astype(np.uint8), gt_label=gt, tree_id=tid,
        stem_instance=inst.astype(np.uint32), stem_prob=prob.astype(np.float32),
        with_stem_prob=with_stem_prob,
    )  # fmt: skip


#: Hand-counted answer of _net_scan at the default settings (15 m, 0.3 m, 10 points, 1 m).
FINAL_ANSWER = {
    "trees": 3, "tp": 2, "fp": 0, "fn": 1, "partial": 0, "strict_tp": 2, "strict_fp": 0,
    "strict_fn": 1, "paper_fp": 1, "instances": 3, "point_intersection": 400,
    "point_union": 600, "pred_points_in_range": 400, "gt_points_in_range": 600,
    "precision": 1.0, "recall": 2 / 3, "f1": 4 / 5, "strict_f1": 4 / 5,
    "point_iou": 400 / 600, "paper_precision": 2 / 3, "paper_f1": 4 / 6,
}  # fmt: skip
NET_ANSWER = {
    "net_tp": 2, "net_fp": 1, "net_fn": 1, "net_partial": 1, "net_strict_tp": 2,
    "net_strict_fp": 1, "net_strict_fn": 1, "net_paper_fp": 2, "net_instances": 4,
    # in range: gt 600 (trees 1-3); net 200 + 60 + 100 (pole) + 400 (patch) = 760
    "net_point_intersection": 260, "net_point_union": 1100, "net_pred_points_in_range": 760,
    "net_precision": 2 / 3, "net_recall": 2 / 3, "net_f1": 4 / 6, "net_strict_f1": 4 / 6,
    "net_point_iou": 260 / 1100, "net_paper_precision": 2 / 4, "net_paper_f1": 4 / 7,
}  # fmt: skip


def test_net_columns_score_the_network_alone(tmp_path, images, caplog):
    laz = _net_scan(tmp_path / "net.laz")
    with caplog.at_level(logging.INFO, logger="cubeseg.evaluation.evaluate"):
        row, _ = evaluate_scan(laz, *images, EvalSettings(threshold=0.5), dataset="ds", scan="s")
    for key, want in {**FINAL_ANSWER, **NET_ANSWER}.items():
        assert row[key] == pytest.approx(want), key
    assert set(NET_METRICS) <= set(row)
    msg = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("ds/s:"))
    assert "network alone: recall 0.667, strict F1 0.667, point IoU 0.236" in msg
    # the threshold is the setting's: at 0.45 the 0.49 pole is a second net FP, the lower
    # threshold does not touch the final columns
    low, _ = evaluate_scan(laz, *images, EvalSettings(threshold=0.45), dataset="ds", scan="s")
    assert (low["net_fp"], low["net_strict_fp"], low["net_instances"]) == (2, 2, 5)
    assert {k: low[k] for k in FINAL_ANSWER} == {k: row[k] for k in FINAL_ANSWER}


def test_net_points_are_read_in_the_same_pass_and_kept_bounded(tmp_path):
    laz = _net_scan(tmp_path / "net.laz")
    one = read_stem_points(laz, detection_range_m=15.0, origin=(0, 0, 0), chunk_points=10**6)
    many = read_stem_points(laz, detection_range_m=15.0, origin=(0, 0, 0), chunk_points=97)
    # kept: stem in the truth (trees 1-4), the final labels or the network's labels; the
    # 0.49 pole and the background are only counted
    assert len(one.gt) == 4 * 200 + 100 + 400 and one.n_points == 1700
    assert int(one.net.sum()) == 200 + 60 + 200 + 100 + 400
    assert int(one.pred.sum()) == 600 and int((one.gt & ~one.pred & ~one.net).sum()) == 140
    for name in ("xyz", "gt", "pred", "net", "instance", "tree_id"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name), err_msg=name)
    assert (many.net_point_intersection, many.net_point_union) == (260, 1100)
    assert many.net_pred_points_in_range == 760


def test_scan_without_stem_prob_has_nan_net_columns(tmp_path, images):
    with_prob, _ = evaluate_scan(_net_scan(tmp_path / "a.laz"), *images, dataset="d", scan="s")
    laz = _net_scan(tmp_path / "b.laz", with_stem_prob=False)
    assert (
        read_stem_points(laz, detection_range_m=15.0, origin=(0, 0, 0), chunk_points=99).net is None
    )
    row, _ = evaluate_scan(laz, *images, dataset="d", scan="s")
    for key in [*NET_METRICS, *NET_ANSWER]:
        assert math.isnan(row[key]), key
    # the final columns do not depend on stem_prob
    final = [c for c in SPEC_METRICS if not c.startswith("net_")] + list(FINAL_ANSWER)
    assert {k: row[k] for k in final} == {k: with_prob[k] for k in final}


def test_net_columns_equal_the_final_ones_when_both_are_clustered(tmp_path, images):
    """Without stem_instance and with stem_prob = the label (as 3DFin's), net = final."""
    row, _ = _eval(tmp_path, standard_scene(), images)
    for col in NET_METRICS:
        assert row[col] == row[col.removeprefix("net_")], col


def test_net_all_row_sums_and_recomputes(tmp_path):
    net_a = dict(net_tp=3, net_fp=0, net_fn=1, net_partial=1, net_strict_tp=2, net_strict_fp=1,
                 net_strict_fn=2, net_paper_fp=1, net_point_intersection=10,
                 net_point_union=40, net_pred_points_in_range=20, net_instances=4)  # fmt: skip
    net_b = dict(net_tp=0, net_fp=3, net_fn=2, net_partial=0, net_strict_tp=0, net_strict_fp=3,
                 net_strict_fn=2, net_paper_fp=4, net_point_intersection=30,
                 net_point_union=40, net_pred_points_in_range=35, net_instances=3)  # fmt: skip
    a = _row("d1", "s1", trees=4, tp=3, fn=1, strict_tp=3, strict_fn=1, **net_a)
    b = _row("d1", "s2", trees=2, tp=1, fn=1, strict_tp=1, strict_fn=1, **net_b)
    c = _row("d2", "s1", trees=1, tp=1, strict_tp=1, **net_a)
    d = _row("d2", "s2", trees=1, tp=1, strict_tp=1)  # no stem_prob: no net counts
    d.update(dict.fromkeys(net_a, math.nan))
    results = [(r, _imgs(r["dataset"], r["scan"], [])) for r in (a, b, c, d)]
    mcsv, icsv = tmp_path / "metrics.csv", tmp_path / "image_iou.csv"
    frame = write_tables(results, mcsv, icsv)
    assert frame["net_instances"].tolist()[:3] == [4, 3, 7]
    m = pd.read_csv(mcsv)
    assert list(m.columns) == SPEC_METRICS
    tot = m.iloc[2]
    assert (tot.scan, tot.net_tp, tot.net_fp, tot.net_fn, tot.net_partial) == ("all", 3, 3, 3, 1)
    assert (tot.net_strict_tp, tot.net_strict_fp, tot.net_strict_fn) == (2, 4, 4)
    assert tot.net_paper_fp == 5
    assert tot.net_precision == pytest.approx(3 / 6)  # not the mean of 1.0 and 0.0
    assert tot.net_recall == pytest.approx(3 / 6)
    assert tot.net_f1 == pytest.approx(6 / (6 + 3 + 3))
    assert tot.net_strict_f1 == pytest.approx(4 / (4 + 4 + 4))
    assert tot.net_point_iou == pytest.approx(40 / 80)  # not the mean of 0.25 and 0.75
    assert tot.net_paper_precision == pytest.approx(3 / 8)
    assert tot.net_paper_f1 == pytest.approx(6 / (6 + 5 + 3))
    # d2: one scan without stem_prob: its row and the dataset's all row are empty (NaN)
    assert m.iloc[3].net_tp == 3  # (the hand-made per-scan rows carry no ratios)
    assert m.iloc[4][NET_METRICS].isna().all() and m.iloc[5][NET_METRICS].isna().all()
    assert m.iloc[5].tp == 2 and m.iloc[5].recall == 1.0  # the final columns are summed
    # counts are written as integers, an absent one as an empty field
    lines = mcsv.read_text().splitlines()
    first, total = (
        dict(zip(lines[0].split(","), lines[i].split(","), strict=True)) for i in (1, 3)
    )
    assert (first["net_tp"], first["net_fp"]) == ("3", "0")
    assert (total["net_tp"], total["net_precision"]) == ("3", "0.5")
    d2 = dict(zip(lines[0].split(","), lines[5].split(","), strict=True))
    assert d2["net_tp"] == d2["net_point_iou"] == ""


def test_evaluate_all_writes_net_columns_per_scan_and_dataset(tmp_path, images):
    faces, pred = images
    net = _net_scan(tmp_path / "net.laz")
    std = standard_scene().write(tmp_path / "std.laz")
    noprob = _net_scan(tmp_path / "noprob.laz", with_stem_prob=False)
    entries = make_entries(
        ["ds", "ds", "other", "other"], ["a", "b", "a", "c"], [net, std, net, noprob],
        [faces] * 4, [pred] * 4,
    )  # fmt: skip
    mcsv, icsv = tmp_path / "metrics.csv", tmp_path / "image_iou.csv"
    frame = evaluate_all(entries, mcsv, icsv, EvalSettings(threshold=0.5)).set_index(
        ["dataset", "scan"]
    )
    m = pd.read_csv(mcsv).set_index(["dataset", "scan"])
    assert list(m.reset_index().columns) == SPEC_METRICS
    a, b, tot = m.loc[("ds", "a")], m.loc[("ds", "b")], m.loc[("ds", "all")]
    for key in NET_METRICS:
        if key in NET_ANSWER:
            assert a[key] == pytest.approx(NET_ANSWER[key]), key
    assert tot.net_tp == a.net_tp + b.net_tp == 2 + 2
    assert tot.net_fp == 1 + b.net_fp and tot.net_paper_fp == 2 + b.net_paper_fp
    raw = frame.loc[("ds", "b")]
    assert tot.net_point_iou == pytest.approx(
        (260 + raw.net_point_intersection) / (1100 + raw.net_point_union)
    )
    assert tot.point_iou == pytest.approx((400 + raw.point_intersection) / (600 + raw.point_union))
    assert m.loc[("other", "a"), "net_f1"] == pytest.approx(4 / 6)
    assert m.loc[("other", "c"), NET_METRICS].isna().all()
    assert m.loc[("other", "all"), NET_METRICS].isna().all()
    assert m.loc[("other", "all"), "tp"] == 4
