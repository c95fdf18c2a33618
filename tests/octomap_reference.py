"""octomap's own view of a file (through pyoctomap), and the map rules written out plainly.

This is the reference :mod:`kb.mapping.octomap` and :mod:`kb.mapping.grid` are compared with. It shares
no code with them: leaves come from octomap's leaf iterator, and maps are painted leaf
by leaf with numpy slices, following DESIGN.md's rules as text.
"""

from __future__ import annotations

import functools
import gc
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyoctomap


@dataclass(frozen=True)
class ReferenceLeaves:
    resolution: float
    corner: np.ndarray    # (n, 3) int64 voxel index of the lower corner
    size: np.ndarray      # (n,) int64 edge in voxels
    log_odds: np.ndarray  # (n,) float32
    color: np.ndarray | None

    def sorted(self) -> ReferenceLeaves:
        order = np.lexsort((self.corner[:, 2], self.corner[:, 1], self.corner[:, 0]))
        return ReferenceLeaves(self.resolution, self.corner[order], self.size[order],
                               self.log_odds[order],
                               None if self.color is None else self.color[order])


def _tree_id(path: Path) -> str:
    for line in path.read_bytes()[:512].split(b"\n"):
        if line.startswith(b"id "):
            return line.split()[1].decode()
    return "OcTree"


@functools.lru_cache(maxsize=None)
def octomap_leaves(path: Path) -> ReferenceLeaves:
    """The leaves octomap itself reads from ``path`` (``readBinary`` for .bt, ``read`` for .ot)."""
    path = Path(path)
    if path.suffix == ".ot":
        kind = pyoctomap.ColorOcTree if _tree_id(path) == "ColorOcTree" else pyoctomap.OcTree
        tree = kind(0.1).read(str(path))
        assert tree is not None, f"octomap cannot read {path}"
    else:
        tree = pyoctomap.OcTree(0.1)
        assert tree.readBinary(str(path)), f"octomap cannot read {path}"
    return tree_leaves(tree)


def tree_leaves(tree) -> ReferenceLeaves:
    """The leaves of a pyoctomap tree, from its leaf iterator."""
    resolution = tree.getResolution()
    centres, sizes, log_odds, colors = [], [], [], []
    with_color = isinstance(tree, pyoctomap.ColorOcTree)
    gc.disable()  # millions of small lists: generational GC would rescan them over and over
    try:
        for leaf in tree.begin_leafs():
            centres.append(leaf.getCoordinate())
            sizes.append(leaf.getSize())
            log_odds.append(leaf.current_node.getLogOdds())
            if with_color:
                colors.append(leaf.getColor())
    finally:
        gc.enable()
    voxels = np.rint(np.array(sizes, dtype=np.float64) / resolution).astype(np.int64)
    # octomap reports a leaf's centre: lower corner = centre / res - edge / 2.
    corner = np.rint(np.array(centres, dtype=np.float64).reshape(-1, 3) / resolution
                     - voxels[:, None] / 2).astype(np.int64)
    return ReferenceLeaves(resolution, corner, voxels, np.array(log_odds, np.float32),
                           np.array(colors, np.uint8).reshape(-1, 3) if with_color else None)


def inserted_by_octomap(scans, resolution: float, *, max_range: float = -1.0, model=None,
                        tree=None):
    """pyoctomap's ``insertPointCloud`` of each ``(sensor-frame points, (x, y, z, roll, pitch,
    yaw))``, one after the other: the points moved by pyoctomap's own ``Pointcloud.transform``,
    the sensor origin at the pose's translation. Returns the tree (pass it back to insert more)."""
    if tree is None:
        tree = pyoctomap.OcTree(resolution)
        if model is not None:
            tree.setProbHit(model.prob_hit)
            tree.setProbMiss(model.prob_miss)
            tree.setClampingThresMin(model.clamp_min)
            tree.setClampingThresMax(model.clamp_max)
    for points, pose in scans:
        cloud = pyoctomap.Pointcloud(np.asarray(points, np.float64))
        cloud.transform(*pose)
        origin = np.array(pose[:3], np.float32).astype(np.float64)
        tree.insertPointCloud(cloud.to_numpy(), origin, max_range=max_range)
    return tree


def reference_map(leaves: ReferenceLeaves, first_layer: int, last_layer: int,
                  threshold: float = 0.5) -> tuple[np.ndarray, tuple[float, float]]:
    """Cells (row 0 = lowest y) and origin (x, y) by DESIGN.md's rules, leaf by leaf."""
    x_min, y_min = leaves.corner[:, 0].min(), leaves.corner[:, 1].min()
    x_max = (leaves.corner[:, 0] + leaves.size).max()
    y_max = (leaves.corner[:, 1] + leaves.size).max()
    state = np.zeros((y_max - y_min, x_max - x_min), np.int8)  # 0 unknown, 1 free, 2 occupied
    occupied = leaves.log_odds >= np.float32(math.log(threshold / (1 - threshold)))
    z0 = leaves.corner[:, 2]
    reaches = (z0 <= last_layer) & (z0 + leaves.size - 1 >= first_layer)
    value = np.where(occupied, 2, 1).astype(np.int8)
    for edge in np.unique(leaves.size[reaches]):
        chosen = reaches & (leaves.size == edge)
        rows = leaves.corner[chosen, 1] - y_min
        cols = leaves.corner[chosen, 0] - x_min
        for dy in range(edge):  # every cell of every chosen leaf's square
            for dx in range(edge):
                np.maximum.at(state, (rows + dy, cols + dx), value[chosen])
    cells = np.select([state == 2, state == 1], [100, 0], -1).astype(np.int8)
    return cells, (x_min * leaves.resolution, y_min * leaves.resolution)


def leaf_voxels(corner: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Every finest voxel (its index) of every leaf, leaf by leaf, in numpy."""
    corner = np.asarray(corner, np.int64).reshape(-1, 3)
    size = np.asarray(size, np.int64).reshape(-1)
    parts = []
    for edge in np.unique(size):
        chosen = corner[size == edge]
        offsets = np.stack(np.meshgrid(*[np.arange(edge)] * 3, indexing="ij"), -1).reshape(-1, 3)
        parts.append((chosen[:, None, :] + offsets[None, :, :]).reshape(-1, 3))
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)


def reference_fusion(resolution: float, updates, start: Path | None = None) -> ReferenceLeaves:
    """octomap's own fusion: ``updateNode`` on every finest voxel of every update leaf, each
    ``updates`` entry ``(corner, size, log_odds)`` in turn, into the tree read from
    ``start`` (or an empty one), then ``updateInnerOccupancy``; the leaves it then holds.

    pyoctomap has no ``prune()``: :func:`_prune` does what octomap's does, with
    ``pruneNode`` on every inner node, deepest first.
    """
    tree = pyoctomap.OcTree(resolution)
    if start is not None and Path(start).suffix == ".ot":
        tree = tree.read(str(start))
        assert tree is not None, f"octomap cannot read {start}"
    elif start is not None:
        assert tree.readBinary(str(start)), f"octomap cannot read {start}"
    for corner, size, log_odds in updates:
        log_odds = np.asarray(log_odds, np.float32)
        for value in np.unique(log_odds):
            chosen = log_odds == value
            centres = (leaf_voxels(corner[chosen], size[chosen]) + 0.5) * resolution
            tree.updateNodes(centres, float(value))
    tree.updateInnerOccupancy()
    _prune(tree)
    return tree_leaves(tree)


def _prune(tree) -> None:
    """octomap's ``OcTreeBaseImpl::prune``: ``pruneNode`` at each depth from the deepest
    inner level up to the root (a node is found again by its centre and depth)."""
    inner: dict[int, list] = {}
    gc.disable()
    try:
        for node in tree.begin_tree(tree.getTreeDepth() - 1):  # voxels are never inner
            if node.getDepth() < tree.getTreeDepth():
                inner.setdefault(node.getDepth(), []).append(np.array(node.getCoordinate()))
    finally:
        gc.enable()
    for depth in sorted(inner, reverse=True):
        for centre in inner[depth]:
            found = tree.search(centre, depth)
            if found is not None:
                tree.pruneNode(found)


def sorted_leaves(octomap):
    """Our tree's leaves (corner, edge, log-odds) in the order of :meth:`ReferenceLeaves.sorted`."""
    order = np.lexsort((octomap.origin[:, 2], octomap.origin[:, 1], octomap.origin[:, 0]))
    return (octomap.origin[order].astype(np.int64), octomap.size[order].astype(np.int64),
            octomap.log_odds[order])


def assert_same_leaves(ours, reference: ReferenceLeaves) -> None:
    """Our tree has octomap's leaves: the same cubes, the log-odds bit for bit."""
    reference = reference.sorted()
    corner, size, log_odds = sorted_leaves(ours)
    assert corner.shape == reference.corner.shape
    np.testing.assert_array_equal(corner, reference.corner)
    np.testing.assert_array_equal(size, reference.size)
    np.testing.assert_array_equal(log_odds, reference.log_odds)  # float32, bit for bit

