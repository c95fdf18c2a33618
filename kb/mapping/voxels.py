"""An OctoMap as boxes for a 3D view: a level-of-detail cut and its compact binary form.

A *cut* at depth ``D`` draws every leaf at depth ``D`` or above as itself and every
deeper leaf as its ancestor at depth ``D``: a box of ``2**(16 - D)`` voxels that is
occupied when any leaf below it is (the rule of octomap's inner nodes, which hold their
children's largest log-odds), else free. :func:`voxel_cut` picks the deepest cut whose
occupied boxes fit a budget, so a large map is drawn coarsely first.

The binary form (:func:`encode_voxels`), all little-endian::

    0   4 bytes   b"RVX1"
    4   uint32    occupied boxes n_o
    8   uint32    free boxes n_f (0 unless asked for)
    12  uint32    depth of the cut (16 = every leaf as itself)
    16  uint32    flags: bit 0 = colours follow
    20  float32   resolution, metres
    24  float32×3 lower corner of all leaves, metres
    36  float32×3 upper corner of all leaves, metres
    48  float32×4 per box, occupied boxes first: centre x, y, z and edge, metres
    ..  uint8×3   per occupied box, r, g, b (ColorOcTree maps only), padded to 4 bytes
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from kb.errors import BadInput
from kb.mapping.octomap import KEY_OFFSET, TREE_DEPTH, OctoMap
from kb.compiled import kernel
from kb.mapping.scans import _spread, morton_keys

MAGIC = b"RVX1"
_HEADER = struct.Struct("<4sIIIIf3f3f")

#: Most boxes one cut may hold (16 bytes each before gzip).
MAX_BOXES = 4_000_000


@dataclass(frozen=True)
class VoxelCut:
    """Boxes of a cut: occupied ones first, then free ones."""

    depth: int
    resolution: float
    occupied: int
    boxes: np.ndarray            # (n, 4) float32: centre x, y, z, edge (metres)
    color: np.ndarray | None     # (occupied, 3) uint8 or None
    low: np.ndarray              # (3,) metres, lower corner of all leaves
    high: np.ndarray             # (3,) metres, upper corner of all leaves


def voxel_cut(octomap: OctoMap, max_boxes: int, *, free: bool = False,
              threshold: float = 0.5) -> VoxelCut:
    """The deepest cut of ``octomap`` with at most ``max_boxes`` occupied boxes.

    Parameters
    ----------
    octomap : OctoMap
    max_boxes : int
        Budget of occupied boxes, 1 to :data:`MAX_BOXES`; the root's children always fit.
    free : bool
        Also the free boxes of the cut (not counted in the budget).
    threshold : float
        Occupancy probability (octomap's ``isNodeOccupied``).

    Raises
    ------
    BadInput
        ``max_boxes`` is out of range.
    """
    if not 1 <= int(max_boxes) <= MAX_BOXES:
        raise BadInput(f"max_boxes must be 1 to {MAX_BOXES}, got {max_boxes!r}", code="bad_max_boxes")
    resolution = octomap.resolution
    if octomap.leaf_count == 0:
        empty = np.zeros(3, np.float32)
        return VoxelCut(TREE_DEPTH, resolution, 0, np.zeros((0, 4), np.float32), None, empty, empty)
    low, high = octomap.extent()
    occupied = octomap.occupied(threshold)
    codes, depth, shared, color = _sorted_leaves(octomap, occupied)
    fitting = np.flatnonzero(_counts(shared)[1:] <= max_boxes)
    chosen = int(fitting[-1]) + 1 if fitting.size else 1
    occupied_boxes, occupied_color = _boxes(codes, depth, shared, chosen, color)
    parts = [occupied_boxes]
    if free:
        free_codes, free_depth, free_shared, _ = _sorted_leaves(octomap, ~occupied)
        free_boxes, _ = _boxes(free_codes, free_depth, free_shared, chosen, None)
        # A free box of the cut that also holds an occupied leaf is drawn occupied only.
        parts.append(free_boxes[~_inside_any(free_boxes, occupied_boxes)])
    boxes = np.concatenate(parts)
    boxes[:, :3] = (boxes[:, :3] - KEY_OFFSET) * resolution
    boxes[:, 3] *= resolution
    return VoxelCut(chosen, resolution, occupied_boxes.shape[0], boxes.astype(np.float32),
                    occupied_color, np.asarray(low, np.float32), np.asarray(high, np.float32))


def _sorted_leaves(octomap: OctoMap, chosen: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Morton codes, depths, shared levels (and colours) of the chosen leaves, in code
    order (a ``.bt`` stream puts a node's leaf children before its inner children's
    subtrees, so its leaves are nearly in order and the stable sort is cheap).

    A leaf's *shared level* is how many levels its code shares with the previous
    leaf's (-1 for the first). Leaves never overlap, so a leaf starts a new box of the
    cut at depth ``D`` exactly when its shared level is below ``D``: when the previous
    leaf lies in another box of depth ``D``, whether it is shallower than ``D`` or not.
    """
    index = np.flatnonzero(chosen)
    codes, depth, in_order = _leaf_codes(octomap.origin, octomap.size, index)
    color = octomap.color[index] if octomap.color is not None else None
    if not in_order:
        order = np.argsort(codes, kind="stable")
        codes, depth = codes[order], depth[order]
        color = color[order] if color is not None else None
    return codes, depth, _shared_levels(codes), color


@kernel
def _leaf_codes(origin, size, index):
    """Morton code (of the key) and depth of each indexed leaf, and whether the codes
    come out in ascending order; one pass."""
    codes = np.empty(index.shape[0], np.int64)
    depth = np.empty(index.shape[0], np.int8)
    in_order = True
    for j in range(index.shape[0]):
        i = index[j]
        code = np.int64(0)
        for axis in range(3):
            code |= _spread(np.int64(origin[i, axis] + 32768) & 0xFFFF) << axis
        codes[j] = code
        if j > 0 and code < codes[j - 1]:
            in_order = False
        level = 16
        edge = size[i]
        while edge > 1:
            edge >>= 1
            level -= 1
        depth[j] = level
    return codes, depth, in_order


@kernel
def _shared_levels(codes):
    """How many top levels (3 code bits each) each code shares with the previous one."""
    shared = np.empty(codes.shape[0], np.int8)
    for j in range(codes.shape[0]):
        if j == 0:
            shared[j] = -1
            continue
        diff = codes[j] ^ codes[j - 1]
        levels = 0  # the levels, from the bottom, up to the highest that differs
        while diff != 0:
            diff >>= 3
            levels += 1
        shared[j] = 16 - levels
    return shared


def _counts(shared: np.ndarray) -> np.ndarray:
    """Boxes of the cut at each depth 0 to 16: leaves whose shared level is below it."""
    # shared + 1 runs from 0 (the first leaf) to 16; a leaf counts at depths above it.
    histogram = np.bincount(shared.astype(np.int64) + 1, minlength=TREE_DEPTH + 1)
    return np.cumsum(histogram)


def _boxes(codes: np.ndarray, depth: np.ndarray, shared: np.ndarray, cut: int,
           color: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Boxes (key-space centre and edge, in voxels) of sorted leaves at a cut."""
    group = np.flatnonzero(shared < cut)
    level = np.minimum(depth[group].astype(np.int64), cut)
    start = (codes[group] >> (3 * (TREE_DEPTH - level))) << (3 * (TREE_DEPTH - level))
    keys = morton_keys(start).astype(np.float64)
    edge = (np.int64(1) << (TREE_DEPTH - level)).astype(np.float64)
    boxes = np.empty((start.shape[0], 4), np.float64)
    boxes[:, :3] = keys + edge[:, None] / 2
    boxes[:, 3] = edge
    mean = None
    if color is not None and start.size:
        sums = np.add.reduceat(color.astype(np.float64), group, axis=0)
        counts = np.diff(np.concatenate([group, [codes.shape[0]]]))
        mean = np.rint(sums / counts[:, None]).astype(np.uint8)
    return boxes, mean


def _inside_any(boxes: np.ndarray, containers: np.ndarray) -> np.ndarray:
    """Which boxes share their centre with one of ``containers`` (same cut, same box)."""
    if not containers.size or not boxes.size:
        return np.zeros(boxes.shape[0], bool)
    ours = np.ascontiguousarray(boxes).view([("", boxes.dtype)] * 4).reshape(-1)
    theirs = np.ascontiguousarray(containers).view([("", containers.dtype)] * 4).reshape(-1)
    return np.isin(ours, theirs)


def encode_voxels(cut: VoxelCut) -> bytes:
    """The cut in the binary form described in this module's docstring."""
    n = cut.boxes.shape[0]
    flags = 1 if cut.color is not None else 0
    header = _HEADER.pack(MAGIC, cut.occupied, n - cut.occupied, cut.depth, flags,
                          cut.resolution, *cut.low.tolist(), *cut.high.tolist())
    body = header + cut.boxes.astype("<f4").tobytes()
    if cut.color is not None:
        colours = cut.color.astype(np.uint8).tobytes()
        body += colours + b"\0" * (-len(colours) % 4)
    return body


def decode_voxels(data: bytes) -> dict:
    """The binary form read back (for tests and clients written in Python)."""
    magic, occupied, free, depth, flags, resolution, *corners = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadInput("not a voxel file (no RVX1 header)")
    n = occupied + free
    boxes = np.frombuffer(data, "<f4", 4 * n, _HEADER.size).reshape(n, 4)
    color = None
    if flags & 1:
        color = np.frombuffer(data, np.uint8, 3 * occupied, _HEADER.size + 16 * n).reshape(-1, 3)
    return {"occupied": occupied, "free": free, "depth": depth, "resolution": resolution,
            "low": corners[:3], "high": corners[3:], "boxes": boxes, "color": color}
