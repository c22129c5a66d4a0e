"""Test-only helpers of the evaluation and colour-baseline tests: real LAZ and Zarr v3 inputs."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np
import zarr

SCANNER_HEIGHT = 1.5


def write_labeled_laz(
    path: Path,
    xyz: np.ndarray,
    stem_label: np.ndarray,
    *,
    gt_label: np.ndarray | None = None,
    tree_id: np.ndarray | None = None,
    classification: np.ndarray | None = None,
    stem_instance: np.ndarray | None = None,
    stem_prob: np.ndarray | None = None,
    with_stem_prob: bool = True,
) -> Path:
    """Write a labelled scan as the reproject rule would: LAS 1.4 point format 7, LAZ.

    ``stem_prob`` defaults to 0.9 where ``stem_label`` is 1, else 0.1; ``with_stem_prob``
    False writes no ``stem_prob`` dimension (a labelled scan from elsewhere).
    """
    n = len(xyz)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([0.0, 0.0, 0.0])
    extra = []
    if gt_label is not None:
        extra.append(laspy.ExtraBytesParams("gt_label", np.uint8))
    if tree_id is not None:
        extra.append(laspy.ExtraBytesParams("tree_id", np.int32))
    if with_stem_prob:
        extra.append(laspy.ExtraBytesParams("stem_prob", np.float32))
    extra += [
        laspy.ExtraBytesParams("stem_label", np.uint8),
        laspy.ExtraBytesParams("n_views", np.uint8),
    ]
    if stem_instance is not None:
        extra.append(laspy.ExtraBytesParams("stem_instance", np.uint32))
    header.add_extra_dims(extra)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.red = las.green = las.blue = np.full(n, 30000, dtype=np.uint16)
    if classification is not None:
        las.classification = classification.astype(np.uint8)
    if gt_label is not None:
        las.gt_label = gt_label.astype(np.uint8)
    if tree_id is not None:
        las.tree_id = tree_id.astype(np.int32)
    las.stem_label = stem_label.astype(np.uint8)
    if with_stem_prob:
        if stem_prob is None:
            stem_prob = np.where(stem_label == 1, 0.9, 0.1)
        las.stem_prob = np.asarray(stem_prob, dtype=np.float32)
    las.n_views = np.ones(n, dtype=np.uint8)
    if stem_instance is not None:
        las.stem_instance = stem_instance.astype(np.uint32)
    las.write(str(path))
    return path


def write_faces(
    path: Path,
    point_index: np.ndarray,
    *,
    gt_mask: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    faces: list[str] | None = None,
    scan: str = "scan",
) -> Path:
    """Write a faces Zarr v3 store with the arrays the evaluation and baseline read."""
    v, f, s, _ = point_index.shape
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.create_array("point_index", data=point_index.astype(np.int64), chunks=(1, 1, s, s))
    if gt_mask is not None:
        root.create_array("gt_mask", data=gt_mask.astype(np.uint8), chunks=(1, 1, s, s))
    if rgb is None:
        rgb = np.zeros((v, f, s, s, 3), dtype=np.uint8)
    root.create_array("rgb", data=rgb.astype(np.uint8), chunks=(1, 1, s, s, 3))
    root.attrs.update(
        {
            "faces": faces or ["px", "py", "nx", "ny", "pz", "nz"][:f],
            "yaw_offsets_deg": [float(i * 45) for i in range(v)],
            "face_size": s,
            "scan": scan,
            "source_sha256": "0" * 64,
            "cubeseg_version": "test",
        }
    )
    return path


def write_predictions(path: Path, prob: np.ndarray, *, dataset: str = "ds") -> Path:
    """Write a predictions Zarr v3 store (``prob`` (V,F,S,S) float32)."""
    s = prob.shape[-1]
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    root.create_array("prob", data=prob.astype(np.float32), chunks=(1, 1, s, s))
    root.attrs.update({"dataset": dataset, "model": "m.pt", "encoder": "resnet18"})
    return path


def blank_images(path_faces: Path, path_pred: Path, s: int = 8) -> tuple[Path, Path]:
    """A faces/predictions pair of one view, one face, with a known stem patch."""
    point_index = np.arange(s * s, dtype=np.int64).reshape(1, 1, s, s)
    gt = np.zeros((1, 1, s, s), dtype=np.uint8)
    gt[..., :, 2:4] = 1
    prob = np.where(gt == 1, 0.9, 0.1).astype(np.float32)
    write_faces(path_faces, point_index, gt_mask=gt)
    write_predictions(path_pred, prob)
    return path_faces, path_pred


@dataclass
class Scene:
    """Points of a constructed scan and their labels, built object by object."""

    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(7))
    xyz: list[np.ndarray] = field(default_factory=list)
    gt: list[np.ndarray] = field(default_factory=list)
    tree: list[np.ndarray] = field(default_factory=list)
    pred: list[np.ndarray] = field(default_factory=list)
    cls: list[np.ndarray] = field(default_factory=list)

    def _add(self, xyz, gt, tree, pred, cls):
        n = len(xyz)
        self.xyz.append(xyz)
        self.gt.append(np.full(n, gt, dtype=np.uint8))
        self.tree.append(np.full(n, tree, dtype=np.int32))
        self.pred.append(np.asarray(pred, dtype=np.uint8) * np.ones(n, dtype=np.uint8))
        self.cls.append(np.full(n, cls, dtype=np.uint8))

    def cylinder(
        self, base, top=None, *, radius=0.15, height=6.0, n=600, tree=0, gt=1, cls=5, labelled=1.0
    ):
        """Stem (or pole) surface points from ``base`` (x, y) to ``top`` (x, y).

        The lowest ``labelled`` share of the height is predicted stem.
        """
        top = base if top is None else top
        t = self.rng.uniform(0, 1, n)
        a = self.rng.uniform(0, 2 * np.pi, n)
        cx = base[0] + t * (top[0] - base[0])
        cy = base[1] + t * (top[1] - base[1])
        z = -SCANNER_HEIGHT + t * height
        xyz = np.column_stack([cx + radius * np.cos(a), cy + radius * np.sin(a), z])
        self._add(xyz, gt, tree, t < labelled, cls)

    def crown(self, centre, *, tree, n=300, z=5.0):
        xyz = np.column_stack(
            [
                centre[0] + self.rng.normal(0, 1.0, n),
                centre[1] + self.rng.normal(0, 1.0, n),
                z + self.rng.normal(0, 0.5, n),
            ]
        )
        self._add(xyz, 0, tree, 0, 5)

    def ground(self, *, n=3000, radius=25.0):
        r = radius * np.sqrt(self.rng.uniform(0, 1, n))
        a = self.rng.uniform(0, 2 * np.pi, n)
        xyz = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n, -SCANNER_HEIGHT)])
        self._add(xyz, 0, 0, 0, 2)

    def points(self, xyz, *, pred=1, gt=0, tree=0, cls=2):
        self._add(np.asarray(xyz, dtype=np.float64).reshape(-1, 3), gt, tree, pred, cls)

    def arrays(self):
        return (
            np.concatenate(self.xyz),
            np.concatenate(self.gt),
            np.concatenate(self.tree),
            np.concatenate(self.pred),
            np.concatenate(self.cls),
        )

    def write(self, path: Path, *, with_tree_id: bool = True, with_gt: bool = True) -> Path:
        xyz, gt, tree, pred, cls = self.arrays()
        return write_labeled_laz(
            path,
            xyz,
            pred,
            gt_label=gt if with_gt else None,
            tree_id=tree if (with_tree_id and with_gt) else None,
            classification=cls,
        )


def standard_scene() -> Scene:
    """Three trees in range (one fully, one partly, one not labelled), one out of range, a pole.

    Known answer at the default settings: trees 3, TP 2, FP 2 (out-of-range tree, pole),
    FN 1, partial 1, strict TP 2, strict FP 2, strict FN 1.
    """
    sc = Scene()
    sc.ground()
    sc.cylinder((5.0, 0.0), tree=1, labelled=1.0)  # fully detected
    sc.crown((5.0, 0.0), tree=1)
    sc.cylinder((0.0, -8.0), tree=2, labelled=0.3)  # partial
    sc.cylinder((-4.0, 6.0), tree=4, labelled=0.0)  # missed
    sc.cylinder((20.0, 0.0), tree=3, labelled=1.0)  # out of range -> FP
    sc.cylinder((-8.0, -3.0), radius=0.05, gt=0, tree=0, cls=64, labelled=1.0)  # pole -> FP
    # isolated labelled ground points: clusters below min_cluster_points, ignored
    sc.points([[10.0, 10.0, -1.5], [-10.0, 10.0, -1.5], [10.0, -10.0, -1.5]])
    return sc
