"""Peers: other stem-segmentation methods run on the same scans and scored in the same table.

Each peer writes a labelled LAZ (``results/labeled/{peer}/{scan}.laz``) with the dimensions
the evaluation reads, so ``cubeseg.evaluation.evaluate`` scores it like a network. The only peer is
3DFin (:mod:`cubeseg.peers.threedfin`), which runs in its own environment as a separate
process (``docs/threedfin.md``).
"""

from __future__ import annotations

from cubeseg.peers.threedfin import (
    PEER_NAME,
    PeerRunError,
    check_peer_python,
    label_scan_threedfin,
    resolve_peer_python,
    run_threedfin,
)

__all__ = [
    "PEER_NAME",
    "PeerRunError",
    "check_peer_python",
    "label_scan_threedfin",
    "resolve_peer_python",
    "run_threedfin",
]
