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
from kb.mapping.scans import morton_codes, morton_keys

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
    codes, depth, color = _sorted_leaves(octomap, occupied)
    chosen = 1
    for cut in range(TREE_DEPTH, 0, -1):
        if _count(codes, depth, cut) <= max_boxes:
            chosen = cut
            break
    occupied_boxes, occupied_color = _boxes(codes, depth, chosen, color)
    parts = [occupied_boxes]
    if free:
        free_codes, free_depth, _ = _sorted_leaves(octomap, ~occupied)
        free_boxes, _ = _boxes(free_codes, free_depth, chosen, None)
        # A free box of the cut that also holds an occupied leaf is drawn occupied only.
        parts.append(free_boxes[~_inside_any(free_boxes, occupied_boxes)])
    boxes = np.concatenate(parts)
    boxes[:, :3] = (boxes[:, :3] - KEY_OFFSET) * resolution
    boxes[:, 3] *= resolution
    return VoxelCut(chosen, resolution, occupied_boxes.shape[0], boxes.astype(np.float32),
                    occupied_color, np.asarray(low, np.float32), np.asarray(high, np.float32))


def _sorted_leaves(octomap: OctoMap, chosen: np.ndarray):
    """Morton codes, depths (and colours) of the chosen leaves, in code order (the
    decoder's depth-first order already is; other tables are sorted)."""
    index = np.flatnonzero(chosen)
    codes = morton_codes(octomap.origin[index].astype(np.int64) + KEY_OFFSET)
    depth = TREE_DEPTH - np.log2(octomap.size[index]).astype(np.int64)
    color = octomap.color[index] if octomap.color is not None else None
    if codes.size > 1 and (codes[1:] < codes[:-1]).any():
        order = np.argsort(codes, kind="stable")
        codes, depth = codes[order], depth[order]
        color = color[order] if color is not None else None
    return codes, depth, color


def _count(codes: np.ndarray, depth: np.ndarray, cut: int) -> int:
    deep = depth > cut
    prefixes = codes[deep] >> (3 * (TREE_DEPTH - cut))
    distinct = int(np.count_nonzero(np.diff(prefixes))) + 1 if prefixes.size else 0
    return int((~deep).sum()) + distinct


def _boxes(codes: np.ndarray, depth: np.ndarray, cut: int,
           color: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Boxes (key-space centre and edge, in voxels) of sorted leaves at a cut."""
    level = np.minimum(depth, cut)
    start = (codes >> (3 * (TREE_DEPTH - level))) << (3 * (TREE_DEPTH - level))
    keep = np.ones(start.shape[0], bool)
    keep[1:] = (start[1:] != start[:-1]) | (level[1:] != level[:-1])
    group = np.flatnonzero(keep)
    start, level = start[group], level[group]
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
