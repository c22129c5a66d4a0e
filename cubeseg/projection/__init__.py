"""Projection stages: spherical coordinates, cube faces, labels back to the points."""
