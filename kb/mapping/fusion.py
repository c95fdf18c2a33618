"""Log-odds updates applied to an OctoMap exactly as octomap applies them: the one place
both OctoMap updates (:func:`fuse_log_odds`, :func:`fuse_octomaps`) and scan insertion
(:func:`set_voxels`, behind :func:`kb.mapping.scans.apply_log_odds_updates`) change a tree.

octomap's ``OccupancyOcTreeBase::updateNode(key, log_odds_update)`` changes one finest
voxel: it leaves a voxel alone that already sits at the clamping bound the update pushes
towards (the early abort: ``update >= 0`` and ``l >= clamping_thres_max``, or
``update <= 0`` and ``l <= clamping_thres_min``), else adds the update in float32 and
clamps (``updateNodeLogOdds``); a voxel the tree does not know starts at log-odds 0 (a new
``OcTreeNode``). A pruned leaf is expanded into eight copies first, so a leaf stands for
each of its voxels. On the way back up (``lazy_eval=false``) every node on the voxel's
path is pruned when its eight children are leaves of one value (``pruneNode``;
``isNodeCollapsible`` compares with ``==``; the parent takes child 0's value).

Two prunings follow from that, and :func:`_apply` (the one core) does either:

- *paths* (scan insertion, ``insertPointCloud``): only the nodes on the paths to the
  updated voxels are pruned; nodes elsewhere keep their shape.
- *whole tree* (an OctoMap update: updateNode on every voxel, then
  ``updateInnerOccupancy()`` and ``prune()``): every node below the root whose eight
  children are equal leaves is merged too, and the root on an updated path.

The result depends on the voxels' values only, never on the order of the updates or on
when octomap pruned on the way: this module computes it without visiting voxels. Both
trees are aligned cubes along the Morton curve (octomap's child order, x lowest), one
compiled walk descends into a region only while one tree has leaves finer than the
region, and one compiled pass over the resulting leaves, in Morton order, prunes them
with a stack.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kb.compiled import inline, kernel
from kb.errors import BadInput
from kb.mapping.octomap import (FREE_LOG_ODDS, KEY_OFFSET, OCCUPIED_LOG_ODDS, TREE_DEPTH,
                                OctoMap)

#: octomap's default clamping bounds (``OccupancyOcTreeBase``'s constructor: probabilities
#: 0.1192 and 0.971), as float32 log-odds. A ``.bt``/``.ot`` file does not store them.
CLAMPING_MIN = FREE_LOG_ODDS
CLAMPING_MAX = OCCUPIED_LOG_ODDS


@dataclass(frozen=True)
class Fused:
    """The outcome of a fusion.

    Attributes
    ----------
    octomap : OctoMap
        The new pruned tree (an ``OcTree``), leaves in Morton (depth-first) order.
    changed_voxels : int
        Finest voxels whose log-odds changed (a voxel the tree did not know counts).
    """

    octomap: OctoMap
    changed_voxels: int


def fuse_octomaps(tree: OctoMap, update: OctoMap, *, clamping_min: float = CLAMPING_MIN,
                  clamping_max: float = CLAMPING_MAX) -> Fused:
    """Fuse every finest voxel of every leaf of ``update`` (its log-odds) into ``tree``.

    Raises
    ------
    BadInput
        The resolutions differ (``resolution_mismatch``), or see :func:`fuse_log_odds`.
    """
    if update.resolution != tree.resolution:
        raise BadInput(f"the update's resolution is {update.resolution!r} m, the map's is "
                       f"{tree.resolution!r} m; an update must have the map's resolution",
                       code="resolution_mismatch")
    return fuse_log_odds(tree, update.origin, update.size, update.log_odds,
                         clamping_min=clamping_min, clamping_max=clamping_max)


def fuse_log_odds(tree: OctoMap, origin: np.ndarray, size: np.ndarray | None,
                  log_odds: np.ndarray, *, clamping_min: float = CLAMPING_MIN,
                  clamping_max: float = CLAMPING_MAX) -> Fused:
    """Fuse log-odds updates at keys into ``tree`` and return the new pruned tree.

    The result equals, leaf for leaf, octomap's ``updateNode(key, log_odds)`` on each
    updated voxel, then ``updateInnerOccupancy()`` and ``prune()``.

    Parameters
    ----------
    tree : OctoMap
        The stored tree; its leaves must not overlap.
    origin : ndarray of int, shape (n, 3)
        Voxel index (octomap key minus 32768) of each update's lower corner.
    size : ndarray of int, shape (n,), or None
        Edge of each update's cube in voxels (a power of two, aligned); ``None`` for
        single voxels. Every voxel of a cube gets the cube's log-odds.
    log_odds : ndarray of float, shape (n,)
        The update of each cube, added in float32 as octomap does.
    clamping_min, clamping_max : float
        The tree's clamping bounds, log-odds (octomap's defaults unless given).

    Returns
    -------
    Fused
        The new tree (an ``OcTree`` at ``tree``'s resolution) and how many voxels changed.

    Raises
    ------
    BadInput
        Arrays of the wrong shape, a misaligned or out-of-range cube, cubes that overlap
        (a voxel may be updated once per call), a NaN update, or clamping bounds in the
        wrong order.
    """
    origin = np.asarray(origin).reshape(-1, 3) if np.size(origin) else np.zeros((0, 3), np.int64)
    if origin.dtype.kind not in "iu":
        raise BadInput(f"origin must hold integer voxel indices, got {origin.dtype}")
    n = origin.shape[0]
    size = np.ones(n, np.int64) if size is None else np.asarray(size).reshape(-1)
    if size.dtype.kind not in "iu":
        raise BadInput(f"size must hold integer voxel counts, got {size.dtype}")
    values = np.asarray(log_odds, dtype=np.float32).reshape(-1)
    if size.shape != (n,) or values.shape != (n,):
        raise BadInput(f"origin has {n} rows but size has {size.shape[0]} and log_odds "
                       f"{values.shape[0]}; they must agree")
    if np.isnan(values).any():
        raise BadInput("an update's log-odds is NaN")
    low, high = np.float32(clamping_min), np.float32(clamping_max)
    if not low < 0 < high:
        raise BadInput(f"clamping bounds must satisfy min < 0 < max, got {low} and {high}")
    updates = _intervals(origin, size, values, "the update")
    return _apply(tree, *updates, low, high, assign=False, whole_tree=True)


def set_voxels(tree: OctoMap, codes: np.ndarray, values: np.ndarray) -> Fused:
    """Give finest voxels new log-odds and prune along their paths, as a run of
    ``updateNode(key, delta, lazy_eval=false)`` calls leaves the tree whose outcome per
    voxel (``values``, through updateNode's rule already) is known.

    Parameters
    ----------
    tree : OctoMap
        The tree before; its leaves must not overlap.
    codes : ndarray of int64
        Morton codes (:func:`kb.mapping.scans.morton_codes` of octomap keys) of the
        updated voxels, sorted and distinct.
    values : ndarray of float32
        Each voxel's log-odds after.

    Returns
    -------
    Fused
        The new tree and how many voxels changed value (a voxel the tree did not know counts).
    """
    codes = np.ascontiguousarray(codes, dtype=np.int64)
    return _apply(tree, codes, codes + 1, np.zeros(codes.shape[0], np.int64),
                  np.ascontiguousarray(values, dtype=np.float32), np.float32(CLAMPING_MIN),
                  np.float32(CLAMPING_MAX), assign=True, whole_tree=False)


def prune_tree(octomap: OctoMap) -> OctoMap:
    """octomap's ``prune()``: below the root, bottom-up, every node whose eight children
    are leaves of one log-odds becomes one leaf (child 0's value)."""
    none = np.zeros(0, np.int64)
    return _apply(octomap, none, none, none, np.zeros(0, np.float32), np.float32(CLAMPING_MIN),
                  np.float32(CLAMPING_MAX), assign=False, whole_tree=True).octomap


def _apply(tree: OctoMap, u_lo: np.ndarray, u_hi: np.ndarray, u_level: np.ndarray,
           u_val: np.ndarray, low: np.float32, high: np.float32, *, assign: bool,
           whole_tree: bool) -> Fused:
    """The core: updates (Morton intervals sorted and disjoint, their levels and values)
    into ``tree``, each voxel's value added as updateNode adds it (``assign`` false) or
    set (``assign`` true), then pruned along the updates' paths or, with ``whole_tree``,
    everywhere below the root as well."""
    stored = _intervals(tree.origin, tree.size, tree.log_odds, "the map")
    out_lo, out_level, out_values, count, changed = _overlay(*stored, u_lo, u_hi, u_level, u_val,
                                                             low, high, assign)
    out_lo, out_level, out_values = out_lo[:count], out_level[:count], out_values[:count]
    kept = _prune(out_lo, out_level, out_values, u_lo, u_hi, whole_tree)
    leaf_origin, leaf_size = _leaf_cubes(out_lo[:kept], out_level[:kept])
    leaves = OctoMap(tree.resolution, "OcTree", leaf_origin, leaf_size, out_values[:kept])
    return Fused(leaves, int(changed))


def _intervals(origin: np.ndarray, size: np.ndarray, values: np.ndarray,
               what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each cube as a Morton interval ``[lo, hi)`` with its level (log2 of its edge) and
    value, sorted by ``lo``; misaligned, out-of-range and overlapping cubes are refused."""
    origin = np.ascontiguousarray(origin).reshape(-1, 3)
    size = np.ascontiguousarray(size).reshape(-1)
    values = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    lo, hi, level, status, row = _cubes(origin, size)
    if status == _UNSORTED:  # a decoded tree is in order already; an update may not be
        order = np.argsort(lo, kind="stable")
        lo, hi, level, values = lo[order], hi[order], level[order], values[order]
        status, row = _check_disjoint(lo, hi)
        row = int(order[row]) if status else row
    if status == _BAD_CUBE:
        raise BadInput(f"{what}: the cube at voxel {tuple(int(v) for v in origin[row])} with "
                       f"edge {int(size[row])} is not an aligned power-of-two cube inside the "
                       "tree's key range [-32768, 32768)", code="bad_octomap")
    if status == _OVERLAP:
        raise BadInput(f"{what} has cubes that overlap (at voxel "
                       f"{tuple(int(v) for v in origin[row])})", code="overlapping_leaves")
    return lo, hi, level, values


_CUBES_OK, _BAD_CUBE, _UNSORTED, _OVERLAP = 0, 1, 2, 3


@inline
def _grown(array, used, capacity):
    """``array`` moved into a new one of ``capacity`` elements (its first ``used`` kept)."""
    grown = np.empty(capacity, array.dtype)
    grown[:used] = array[:used]
    return grown


@kernel
def _cubes(origin, size):
    """Morton interval and level of each cube; ``(lo, hi, level, status, row)`` where
    status says whether all are good, sorted and disjoint, or which row is not."""
    n = size.shape[0]
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    level = np.empty(n, np.int64)
    status = _CUBES_OK
    for row in range(n):
        edge = np.int64(size[row])
        if edge < 1 or edge > (1 << TREE_DEPTH) or (edge & (edge - 1)) != 0:
            return lo, hi, level, _BAD_CUBE, row
        code = np.int64(0)
        for axis in range(3):
            key = np.int64(origin[row, axis]) + KEY_OFFSET
            if key < 0 or key + edge > (1 << TREE_DEPTH) or key % edge != 0:
                return lo, hi, level, _BAD_CUBE, row
            # Spread the 16 key bits to every third bit (x lowest): octomap's child order.
            key = (key | (key << 16)) & 0x0000FF0000FF
            key = (key | (key << 8)) & 0x00F00F00F00F
            key = (key | (key << 4)) & 0x0C30C30C30C3
            key = (key | (key << 2)) & 0x249249249249
            code |= key << axis
        cube_level = 0
        while (np.int64(1) << cube_level) < edge:
            cube_level += 1
        lo[row] = code
        hi[row] = code + (np.int64(1) << (3 * cube_level))
        level[row] = cube_level
        if status == _CUBES_OK and row > 0:
            if code < lo[row - 1]:
                status = _UNSORTED
            elif code < hi[row - 1]:
                return lo, hi, level, _OVERLAP, row
    return lo, hi, level, status, 0


@kernel
def _check_disjoint(lo, hi):
    for row in range(1, lo.shape[0]):
        if lo[row] < hi[row - 1]:
            return _OVERLAP, row
    return _CUBES_OK, 0


@kernel
def _overlay(s_lo, s_hi, s_level, s_val, u_lo, u_hi, u_level, u_val, low, high, assign):
    """The fused leaves, in Morton order: ``(lo, level, log_odds, count, changed voxels)``,
    the first ``count`` entries of the arrays being the leaves.

    One sweep along the Morton curve copies runs of the map's leaves that no update
    touches and fuses runs of updates the map does not know (into log-odds 0). Where a
    map leaf and an update overlap, the larger of the two is a region walked down from
    (a stack of sub-regions, each one's leaves found by binary search within its
    parent's) until one leaf of each tree covers a sub-region, which gets the fused
    log-odds, or only one tree reaches it. The cost follows the updates, not the map.
    With ``assign``, an update's value is the voxel's new log-odds as it is.
    """
    n_s, n_u = s_lo.shape[0], u_lo.shape[0]
    capacity = n_s + 8 * n_u + 8
    out_lo = np.empty(capacity, np.int64)
    out_level = np.empty(capacity, np.int64)
    out_val = np.empty(capacity, np.float32)
    stack = 8 * (TREE_DEPTH + 1)
    region = np.empty(stack, np.int64)
    level = np.empty(stack, np.int64)
    bounds = np.empty((stack, 4), np.int64)  # the parent's ranges of s and u leaves
    end_of_keys = np.int64(1) << 48
    emitted = 0
    changed = 0
    i = 0
    j = 0
    while i < n_s or j < n_u:
        next_update = u_lo[j] if j < n_u else end_of_keys
        next_stored = s_lo[i] if i < n_s else end_of_keys
        if i < n_s and s_hi[i] <= next_update:
            # The map's leaves before the next update: as they are.
            k = i + np.searchsorted(s_hi[i:], next_update, side="right")
            if emitted + (k - i) > capacity:
                capacity = 2 * capacity + (k - i)
                out_lo = _grown(out_lo, emitted, capacity)
                out_level = _grown(out_level, emitted, capacity)
                out_val = _grown(out_val, emitted, capacity)
            out_lo[emitted:emitted + k - i] = s_lo[i:k]
            out_level[emitted:emitted + k - i] = s_level[i:k]
            out_val[emitted:emitted + k - i] = s_val[i:k]
            emitted += k - i
            i = k
            continue
        if j < n_u and u_hi[j] <= next_stored:
            # Updates before the next map leaf: voxels the map does not know.
            k = j + np.searchsorted(u_hi[j:], next_stored, side="right")
            if emitted + (k - j) > capacity:
                capacity = 2 * capacity + (k - j)
                out_lo = _grown(out_lo, emitted, capacity)
                out_level = _grown(out_level, emitted, capacity)
                out_val = _grown(out_val, emitted, capacity)
            for m in range(j, k):
                value = np.float32(0.0) + u_val[m]  # a new node's log-odds is 0
                if not assign:
                    value = low if value < low else (high if value > high else value)
                out_lo[emitted] = u_lo[m]
                out_level[emitted] = u_level[m]
                out_val[emitted] = value
                emitted += 1
                changed += np.int64(1) << (3 * u_level[m])
            j = k
            continue
        # A map leaf and an update overlap: walk the larger one's cube.
        if s_level[i] >= u_level[j]:
            start, start_level = s_lo[i], s_level[i]
        else:
            start, start_level = u_lo[j], u_level[j]
        stop = start + (np.int64(1) << (3 * start_level))
        s_end = i + np.searchsorted(s_lo[i:], stop, side="left")
        u_end = j + np.searchsorted(u_lo[j:], stop, side="left")
        region[0] = start
        level[0] = start_level
        bounds[0, 0] = i
        bounds[0, 1] = s_end
        bounds[0, 2] = j
        bounds[0, 3] = u_end
        top = 1
        while top > 0:
            top -= 1
            a = region[top]
            lvl = level[top]
            b = a + (np.int64(1) << (3 * lvl))
            ps0, ps1, pu0, pu1 = bounds[top, 0], bounds[top, 1], bounds[top, 2], bounds[top, 3]
            s0 = ps0 + np.searchsorted(s_hi[ps0:ps1], a, side="right")
            s1 = ps0 + np.searchsorted(s_lo[ps0:ps1], b, side="left")
            u0 = pu0 + np.searchsorted(u_hi[pu0:pu1], a, side="right")
            u1 = pu0 + np.searchsorted(u_lo[pu0:pu1], b, side="left")
            if u1 <= u0 or s1 <= s0:
                # One tree only. Aligned cubes nest, so a leaf larger than the region holds
                # it all, and only the region is emitted.
                only_map = u1 <= u0
                first, last = (s0, s1) if only_map else (u0, u1)
                if emitted + (last - first) > capacity:
                    capacity = 2 * capacity + (last - first)
                    out_lo = _grown(out_lo, emitted, capacity)
                    out_level = _grown(out_level, emitted, capacity)
                    out_val = _grown(out_val, emitted, capacity)
                for i in range(first, last):
                    if only_map:
                        cube_lo, cube_level, value = s_lo[i], s_level[i], s_val[i]
                    else:
                        cube_lo, cube_level = u_lo[i], u_level[i]
                        value = np.float32(0.0) + u_val[i]  # a new node's log-odds is 0
                        if not assign:
                            # updateNodeLogOdds's clamping (written twice: numba cannot
                            # call a kernel's wrapper)
                            value = low if value < low else (high if value > high else value)
                    if cube_level > lvl:
                        cube_lo, cube_level = a, lvl
                    if not only_map:
                        changed += np.int64(1) << (3 * cube_level)
                    out_lo[emitted] = cube_lo
                    out_level[emitted] = cube_level
                    out_val[emitted] = value
                    emitted += 1
                continue
            s_whole = s1 - s0 == 1 and s_lo[s0] <= a and s_hi[s0] >= b
            u_whole = u1 - u0 == 1 and u_lo[u0] <= a and u_hi[u0] >= b
            if s_whole and u_whole:
                # octomap's updateNode on a known voxel: no change at the bound the update
                # pushes towards (its early abort), else a float32 add and clamping
                # (updateNodeLogOdds).
                update, stored = u_val[u0], s_val[s0]
                if assign:
                    value = update
                elif (update >= 0 and stored >= high) or (update <= 0 and stored <= low):
                    value = stored
                else:
                    value = stored + update
                    value = low if value < low else (high if value > high else value)
                if value != stored:
                    changed += np.int64(1) << (3 * lvl)
                if emitted == capacity:
                    capacity = 2 * capacity
                    out_lo = _grown(out_lo, emitted, capacity)
                    out_level = _grown(out_level, emitted, capacity)
                    out_val = _grown(out_val, emitted, capacity)
                out_lo[emitted] = a
                out_level[emitted] = lvl
                out_val[emitted] = value
                emitted += 1
                continue
            child = np.int64(1) << (3 * (lvl - 1))
            for i in range(7, -1, -1):  # child 0 popped first: Morton order out
                region[top] = a + i * child
                level[top] = lvl - 1
                bounds[top, 0] = s0
                bounds[top, 1] = s1
                bounds[top, 2] = u0
                bounds[top, 3] = u1
                top += 1
        i = s_end
        j = u_end
    return out_lo, out_level, out_val, emitted, changed


@kernel
def _leaf_cubes(lo, level):
    """Lower corner (voxel index, int32) and edge (voxels, int32) of Morton intervals:
    the inverse of :func:`_cubes`, in the dtypes :class:`OctoMap` keeps."""
    n = lo.shape[0]
    origin = np.empty((n, 3), np.int32)
    size = np.empty(n, np.int32)
    for row in range(n):
        for axis in range(3):
            key = (lo[row] >> axis) & 0x249249249249  # every third bit, gathered back
            key = (key | (key >> 2)) & 0x0C30C30C30C3
            key = (key | (key >> 4)) & 0x00F00F00F00F
            key = (key | (key >> 8)) & 0x0000FF0000FF
            key = (key | (key >> 16)) & 0xFFFF
            origin[row, axis] = key - KEY_OFFSET
        size[row] = np.int64(1) << level[row]
    return origin, size


@kernel
def _prune(lo, level, value, u_lo, u_hi, whole_tree):
    """octomap's pruning over leaves in Morton order, in place: whenever the last eight
    kept leaves are the eight children of one node with equal log-odds, they become that
    node (which takes child 0's value), if that node may be pruned: it lies on the path
    to an update (a Morton interval of ``u_lo``/``u_hi``, sorted), or ``whole_tree`` is
    set and it is not the root. Returns how many leaves are kept."""
    top = 0
    n_u = u_lo.shape[0]
    for i in range(lo.shape[0]):
        lo[top] = lo[i]
        level[top] = level[i]
        value[top] = value[i]
        top += 1
        while top >= 8:
            first = top - 8
            lvl = level[first]
            if lvl >= TREE_DEPTH or lo[first] % (np.int64(1) << (3 * (lvl + 1))) != 0:
                break
            step = np.int64(1) << (3 * lvl)
            siblings = True
            for j in range(1, 8):
                if (level[first + j] != lvl or lo[first + j] != lo[first] + j * step
                        or not value[first + j] == value[first]):
                    siblings = False
                    break
            if not siblings:
                break
            if not (whole_tree and lvl + 1 < TREE_DEPTH):
                # The parent [lo, lo + 8 step): on an update's path if an update overlaps it.
                k = np.searchsorted(u_hi, lo[first], side="right")
                if not (k < n_u and u_lo[k] < lo[first] + 8 * step):
                    break
            level[first] = lvl + 1
            top = first + 1
    return top
