"""The settings of the 3D refinement and of the stem completion (config ``refinement``).

:class:`RefineSettings` is what :func:`cubeseg.pointcloud.refine.refine_stems` takes;
``REFINE_DEFAULTS`` and ``COMPLETE_DEFAULTS`` are their defaults as config mappings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["COMPLETE_DEFAULTS", "REFINE_DEFAULTS", "RefineSettings"]


@dataclass(frozen=True)
class RefineSettings:
    """The settings of :func:`cubeseg.pointcloud.refine.refine_stems` (config ``refinement``).

    Attributes
    ----------
    cluster_distance_m, min_points, min_height_m, max_tilt_deg, min_elongation,
    max_base_height_m, join_distance_m, band_m
        See :mod:`cubeseg.pointcloud.refine`; ``max_base_height_m: None`` skips the base
        test, ``join_distance_m: None`` the joining, ``band_m: None`` the cutting into bands
        (whole clusters are tested).
    occluded_base, occluded_share
        With ``occluded_base``, a stem whose lowest piece is higher than
        ``max_base_height_m`` is kept when at least ``occluded_share`` of the line of
        sight to its axis below that piece is hidden by nearer points
        (:func:`cubeseg.pointcloud.sight.occluded_below`): its foot was behind something,
        not missing.
    open_top_share
        A stem is rejected when at least this share of its axis in the 2 m above its
        highest piece was seen through (:func:`cubeseg.pointcloud.sight.open_above`): it
        ends in free space, as a pole or a post does, while a tree's stem goes on into its
        upper stem and crown. ``None`` skips the test.
    follow_top
        The open-top test follows a stem it keeps on up through the cloud's unlabelled
        points (:func:`cubeseg.pointcloud.sight.column_end`) and, where the column stands
        free and ends, looks just above that end in fine steps (a pole beside the
        scanner, labelled up to the faces' 45 degrees, has its top higher up). ``False``:
        the labels' top alone.
    join_short
        Pieces shorter than ``min_height_m`` that pass the tilt and elongation tests are
        joined as the others are, and pass the height test when the pieces of their joined
        stem together span ``min_height_m`` (:mod:`cubeseg.pointcloud.refine`). ``False``:
        such pieces are rejected before the joining.

    The ranges are checked by ``refine_stems`` (:class:`cubeseg.errors.ConfigError`).
    """

    cluster_distance_m: float = 0.3
    min_points: int = 10
    min_height_m: float = 1.0
    max_tilt_deg: float = 30.0
    min_elongation: float = 2.0
    max_base_height_m: float | None = 4.0
    join_distance_m: float | None = 0.5
    band_m: float | None = 3.0
    occluded_base: bool = True
    occluded_share: float = 0.7
    open_top_share: float | None = 0.5
    join_short: bool = True
    follow_top: bool = True

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> RefineSettings:
        """The refinement settings of a mapping of them (an unknown key raises TypeError)."""
        return cls(**settings)

    @classmethod
    def unrefined(cls) -> RefineSettings:
        """No shape tests: every cluster of stem points is an instance (config
        ``refinement.enabled: false``)."""
        return cls(min_points=1, min_height_m=0.0, max_tilt_deg=90.0, min_elongation=1.0,
                   max_base_height_m=None, join_distance_m=None, band_m=None,
                   occluded_base=False, open_top_share=None, join_short=False,
                   follow_top=False)  # fmt: skip


#: Settings of the refinement (config ``refinement``) and their defaults.
REFINE_DEFAULTS: dict[str, Any] = asdict(RefineSettings())

#: Settings of the stem completion (config ``refinement``: ``complete``,
#: ``radius_tolerance_m``, ``extend_m``).
COMPLETE_DEFAULTS: dict[str, Any] = {
    "radius_tolerance_m": 0.15,
    "extend_m": 6.0,
    "foot_min_height_m": 0.0,
}
