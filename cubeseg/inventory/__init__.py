"""The tree inventory: one row per stem, its GeoPackage, its score against the truth."""
