"""Report figures: prediction overlays and the runtime table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import zarr
from PIL import Image

from cubeseg.errors import FormatError
from cubeseg.evaluation.report import collect_runtimes, write_overlays


def _stores(tmp_path: Path, with_gt: bool = True, pred_shape=None) -> tuple[Path, Path]:
    size, faces = 16, ["px", "py"]
    faces_path, pred_path = tmp_path / "f.zarr", tmp_path / "p.zarr"
    g = zarr.open_group(str(faces_path), mode="w")
    rgb = np.full((1, 2, size, size, 3), 100, dtype=np.uint8)
    g.create_array("rgb", data=rgb)
    g.create_array("point_index", data=np.zeros((1, 2, size, size), dtype=np.int64))
    if with_gt:
        gt = np.zeros((1, 2, size, size), dtype=np.uint8)
        gt[0, 0, :, 4:8] = 1
        g.create_array("gt_mask", data=gt)
    g.attrs.update({"faces": faces, "face_size": size, "yaw_offsets_deg": [0]})
    p = zarr.open_group(str(pred_path), mode="w")
    prob = np.zeros(pred_shape or (1, 2, size, size), dtype=np.float32)
    prob[..., :, 10:12] = 0.9
    prob[..., 0, 0] = np.nan
    p.create_array("prob", data=prob)
    return faces_path, pred_path


def test_overlays_tint_prediction_and_ground_truth(tmp_path: Path) -> None:
    faces, preds = _stores(tmp_path)
    out = tmp_path / "ov"
    names = write_overlays(faces, preds, out, threshold=0.5)
    assert names == ["v0_px.png", "v0_py.png"]
    img = np.asarray(Image.open(out / "v0_px.png"))
    assert img.shape == (16, 16 * 3 + 8, 3)
    pred_panel = img[:, 20:36]
    gt_panel = img[:, 40:56]
    assert pred_panel[5, 10, 0] > 150 and pred_panel[5, 10, 1] < 100  # red where predicted
    assert (pred_panel[5, 0] == 100).all()  # untouched elsewhere
    assert gt_panel[5, 5, 1] > 150 and gt_panel[5, 5, 0] < 100  # green where ground truth


def test_overlays_without_ground_truth_have_two_panels(tmp_path: Path) -> None:
    faces, preds = _stores(tmp_path, with_gt=False)
    write_overlays(faces, preds, tmp_path / "ov")
    assert np.asarray(Image.open(tmp_path / "ov" / "v0_py.png")).shape == (16, 36, 3)


def test_overlays_reject_mismatched_stores_and_leave_nothing(tmp_path: Path) -> None:
    faces, preds = _stores(tmp_path, pred_shape=(1, 3, 16, 16))
    with pytest.raises(FormatError, match=r"does not belong to the faces store .*'infer' rule"):
        write_overlays(faces, preds, tmp_path / "ov")
    assert not (tmp_path / "ov").exists()


def test_runtimes_gathers_benchmark_files(tmp_path: Path) -> None:
    root = tmp_path / "benchmarks"
    header = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
    for rel, secs in [("train/dataset1.tsv", 12.5), ("infer/dataset1/plot1.tsv", 3.0),
                      ("evaluate.tsv", 1.0)]:  # fmt: skip
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(header + f"{secs}\t0:00:12\t512.0\t0\t0\t0\t0\t0\t50\t{secs * 2}\n")
    frame = collect_runtimes(sorted(root.rglob("*.tsv")), tmp_path / "r.csv", tmp_path / "r.png",
                             root=root)  # fmt: skip
    assert list(frame["rule"]) == ["evaluate", "infer", "train"]
    assert list(frame["job"]) == ["", "dataset1/plot1", "dataset1"]
    assert frame.loc[frame.rule == "train", "seconds"].item() == pytest.approx(12.5)
    assert frame.loc[frame.rule == "infer", "cpu_time_s"].item() == pytest.approx(6.0)
    assert pd.read_csv(tmp_path / "r.csv").shape == (3, 5)
    assert Image.open(tmp_path / "r.png").size[0] > 100
