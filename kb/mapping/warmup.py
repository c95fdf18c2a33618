"""The OctoMap kernels compiled once, at import, in the process that imports this module.

Imported by the forkserver of :mod:`kb.bounded` (its ``PRELOAD``): the children it forks
for OctoMap work (:func:`kb.service.environments.octomap_runner`) then start with the
kernels of decoding, fusion, scan insertion and encoding compiled, instead of each
compiling (or loading from numba's disk cache) what it calls, inside its time limit.
Running them on a tiny tree compiles them for the array types real work passes.
"""

from __future__ import annotations

import numpy as np

from kb.mapping.fusion import fuse_octomaps
from kb.mapping.octomap import octomap_from_voxels, read_octomap, write_bt, write_ot
from kb.mapping.scans import Scan, insert_scans


def compile_kernels() -> None:
    """Decode, fuse, insert a scan into and encode a tree of a few voxels."""
    occupied = np.zeros((4, 4, 4), bool)
    occupied[1:3, 1:3, 1:3] = True
    tree = read_octomap(write_bt(octomap_from_voxels(occupied, ~occupied, 0.1)))
    fused = fuse_octomaps(tree, read_octomap(write_ot(tree))).octomap
    scan = Scan(points=np.array([[0.3, 0.0, 0.0]], np.float32),
                translation=np.array([0.05, 0.05, 0.05], np.float32),
                rotation=np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    read_octomap(write_ot(insert_scans([scan], 0.1, octomap=fused).octomap))
    read_octomap(write_ot(insert_scans([scan], 0.1).octomap))


compile_kernels()
