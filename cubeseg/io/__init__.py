"""The files that pass between rules: scan readers, the labelled LAZ, atomic writes."""
