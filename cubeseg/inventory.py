"""Tree inventory of a labelled scan: one row per predicted stem (``docs/inventory.md``).

Each stem instance of the labelled LAZ (``stem_instance`` > 0) gives a row with its
position at breast height (1.3 m above the ground) and at the ground, its diameter at
breast height (DBH) from a robust circle fit to a thin slice of its points, the fit's
quality figures, and why a DBH is missing where none can be trusted.
"""

from __future__ import annotations

__all__ = ["INVENTORY_COLUMNS"]

#: The columns of ``results/inventory/{model}/{scan}.csv``, in this order (also the
#: attributes of the GeoPackage layer). Peers that write an inventory (3DFin) use them too.
INVENTORY_COLUMNS: tuple[str, ...] = (
    "tree_id",
    "x",
    "y",
    "z",
    "base_x",
    "base_y",
    "base_z",
    "dbh_m",
    "dbh_method",
    "dbh_reason",
    "fit_residual_m",
    "fit_points",
    "arc_deg",
    "seen_height_m",
    "distance_m",
    "n_stem_points",
    "mean_stem_prob",
)
