"""The inventory table: ``results/inventory/{model}/{scan}.csv`` (``docs/inventory.md``).

One row per stem, the columns :data:`INVENTORY_COLUMNS` in this order (also the attributes
of the GeoPackage layer); the 3DFin peer writes the same. :func:`inventory_frame` makes the
table with its dtypes, :func:`read_inventory` reads and checks one.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pandas as pd

from cubeseg.errors import FormatError

__all__ = ["INVENTORY_COLUMNS", "inventory_frame", "read_inventory"]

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


def inventory_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The table of these rows: :data:`INVENTORY_COLUMNS`, integer and string columns typed."""
    df = pd.DataFrame(rows, columns=list(INVENTORY_COLUMNS))
    for c in ("tree_id", "fit_points", "n_stem_points"):
        df[c] = df[c].astype(np.int64)
    for c in ("dbh_method", "dbh_reason"):
        df[c] = df[c].fillna("").astype(str)
    for c in INVENTORY_COLUMNS:
        if c not in ("tree_id", "fit_points", "n_stem_points", "dbh_method", "dbh_reason"):
            df[c] = df[c].astype(np.float64)
    return df


def read_inventory(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read an inventory CSV (ours or a peer's), checking its columns."""
    try:
        df = pd.read_csv(path, keep_default_na=False, na_values=[""])
    except Exception as exc:
        raise FormatError(f"{path}: cannot read the inventory CSV ({exc}).") from exc
    missing = [c for c in INVENTORY_COLUMNS if c not in df.columns]
    if missing:
        raise FormatError(
            f"{path}: the inventory lacks column(s) {', '.join(missing)} (found "
            f"{', '.join(df.columns)}); expected {', '.join(INVENTORY_COLUMNS)} "
            "(cubeseg.inventory.table.INVENTORY_COLUMNS). Re-run the rule that wrote it."
        )
    for c in ("dbh_method", "dbh_reason"):
        df[c] = df[c].astype(object).where(df[c].notna(), "").astype(str)
    return df
