"""OctoMaps from scans: octomap's ``insertPointCloud``, leaf for leaf.

A *scan* is a point cloud in its sensor's frame with the sensor's pose (a translation
and a unit quaternion ``(w, x, y, z)``) in the map frame. Inserting scans into a tree is
two steps, kept apart so that other sources of evidence (a fused revision, say) can use
the second one:

1. :func:`scan_update` casts one scan's rays (``OccupancyOcTreeBase::computeUpdate``):
   every voxel a ray from the sensor to an end point passes is *free*, the end point's
   voxel is *occupied*, an end point beyond ``max_range`` only frees the ray up to that
   range, and a voxel that is an end point of any ray of the scan is never also free.
   The rays are octomap's 3D DDA (``OcTreeBaseImpl::computeRayKeys``, Amanatides & Woo)
   with its float arithmetic: points, the ray's direction and its length are float32,
   key borders and ray parameters ``tMax``/``tDelta`` float64.
2. :func:`apply_log_odds_updates` adds a log-odds change to each voxel of a batch,
   batch after batch, as ``updateNode(key, log_odds, lazy_eval=false)`` does: a voxel
   already at the clamping bound the change pushes towards is left alone, otherwise the
   change is added in float32 and the result clamped to ``[clamp_min, clamp_max]``; a
   voxel not in the tree starts at 0. The voxels' outcomes then go into the tree
   through :func:`kb.mapping.fusion.set_voxels` (the core OctoMap updates share), pruned
   as octomap prunes while it updates: a node on the path to an updated voxel becomes
   one leaf when its eight children are leaves of one value; nodes off those paths keep
   their shape.

Keys are octomap's: ``floor(coordinate / resolution) + 32768`` per axis, packed into an
int64 *Morton code* (bit ``3 i + axis`` is bit ``i`` of that axis's key, x lowest, so a
node's children are consecutive and a sorted array of codes is the tree's depth-first
leaf order).

Pose conventions are octomap's (``octomath::Pose6D``): a point ``p`` of the sensor
frame is ``q * p * q^-1 + t`` in the map frame, in float32 quaternion arithmetic;
Euler angles are roll about x, pitch about y, yaw about z, composed ``Rz(yaw) Ry(pitch)
Rx(roll)`` (``Quaternion(roll, pitch, yaw)``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from kb.compiled import inline, kernel
from kb.errors import BadInput, PayloadTooLarge
from kb.mapping.fusion import Fused, prune_tree, set_voxels
from kb.mapping.octomap import (
    KEY_OFFSET,
    TREE_DEPTH,
    OctoMap,
    _logodds,
    check_resolution,
    max_likelihood,
    write_bt,
    write_ot,
)

#: Key space of one axis (octomap's ``2 * tree_max_val``).
KEY_RANGE = 2 * KEY_OFFSET

_EMPTY = np.int64(-1)  # a free slot of a hash table (no Morton code is negative)
_DOUBLE_MAX = 1.7976931348623157e308  # std::numeric_limits<double>::max()


@dataclass(frozen=True)
class SensorModel:
    """octomap's sensor model: what a hit and a miss add, and where log-odds stop.

    Probabilities, each strictly between 0 and 1; the defaults are octomap's
    (``OccupancyOcTreeBase``'s constructor).
    """

    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.1192
    clamp_max: float = 0.971

    def __post_init__(self) -> None:
        for name in ("prob_hit", "prob_miss", "clamp_min", "clamp_max"):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise BadInput(f"{name} must be a probability, got {value!r}",
                               code="bad_sensor_model") from None
            if not 0.0 < number < 1.0:
                raise BadInput(f"{name} must be strictly between 0 and 1, got {value!r}",
                               code="bad_sensor_model")
            object.__setattr__(self, name, number)
        if not self.clamp_min < self.clamp_max:
            raise BadInput(f"clamp_min ({self.clamp_min}) must be below clamp_max "
                           f"({self.clamp_max})", code="bad_sensor_model")

    @property
    def hit_log_odds(self) -> np.float32:
        return _logodds(self.prob_hit)

    @property
    def miss_log_odds(self) -> np.float32:
        return _logodds(self.prob_miss)

    @property
    def clamp_log_odds(self) -> tuple[np.float32, np.float32]:
        return _logodds(self.clamp_min), _logodds(self.clamp_max)

    def to_json(self) -> dict:
        return {"prob_hit": self.prob_hit, "prob_miss": self.prob_miss,
                "clamp_min": self.clamp_min, "clamp_max": self.clamp_max}


@dataclass(frozen=True)
class Scan:
    """One scan: end points in the sensor frame and the sensor's pose in the map frame.

    Attributes
    ----------
    points : ndarray of float32, shape (n, 3)
        End points, metres, sensor frame; finite.
    translation : ndarray of float32, shape (3,)
        Sensor position in the map frame, metres.
    rotation : ndarray of float32, shape (4,)
        Sensor orientation as a quaternion ``(w, x, y, z)``.
    graph_node : bool
        True for a node of an octomap ScanGraph: its sensor origin is then computed as
        octomap's ``insertPointCloud(const ScanNode&)`` and ``graph2tree`` do, through
        the pose and its inverse (which differs from the translation in the last bits).
    """

    points: np.ndarray
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    rotation: np.ndarray = field(default_factory=lambda: np.array([1, 0, 0, 0], np.float32))
    graph_node: bool = False

    def __post_init__(self) -> None:
        points = np.ascontiguousarray(self.points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise BadInput(f"scan points must have shape (n, 3), got {points.shape}",
                           code="bad_scan")
        if not np.isfinite(points).all():
            raise BadInput("scan points must be finite numbers", code="bad_scan")
        translation = np.ascontiguousarray(self.translation, dtype=np.float32).reshape(-1)
        rotation = np.ascontiguousarray(self.rotation, dtype=np.float32).reshape(-1)
        if translation.shape != (3,) or not np.isfinite(translation).all():
            raise BadInput(f"a sensor origin is 3 finite numbers, got {self.translation!r}",
                           code="bad_pose")
        if rotation.shape != (4,) or not np.isfinite(rotation).all() or not rotation.any():
            raise BadInput(f"a sensor orientation is a quaternion (w, x, y, z) of 4 finite "
                           f"numbers, not all 0, got {self.rotation!r}", code="bad_pose")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "translation", translation)
        object.__setattr__(self, "rotation", rotation)

    @property
    def point_count(self) -> int:
        return int(self.points.shape[0])

    def in_map_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """End points and sensor origin in the map frame (float32), as octomap computes them.

        Points: ``Pointcloud::transform(pose)``. Origin: the translation for a point
        cloud with a pose (octomap's ``insertPointCloud(cloud, 0, pose)``); for a
        ScanGraph node ``pose.transform(pose.inv().transform(translation))``.
        """
        rotation, translation = self.rotation, self.translation
        points = np.empty_like(self.points)
        _transform(self.points, rotation, translation, points)
        if not self.graph_node:
            return points, translation.copy()
        inverse_rotation = _normalized(np.array([rotation[0], -rotation[1], -rotation[2],
                                                 -rotation[3]], np.float32))
        inverse_translation = np.empty((1, 3), np.float32)
        _transform(-translation.reshape(1, 3), inverse_rotation, np.zeros(3, np.float32),
                   inverse_translation)
        local = np.empty((1, 3), np.float32)
        _transform(translation.reshape(1, 3), inverse_rotation, inverse_translation[0], local)
        origin = np.empty((1, 3), np.float32)
        _transform(local, rotation, translation, origin)
        return points, origin[0]


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """octomap's ``Quaternion(roll, pitch, yaw)``: ``(w, x, y, z)`` as float32, radians in."""
    sr, sp, sy = math.sin(roll), math.sin(pitch), math.sin(yaw)
    cr, cp, cy = math.cos(roll), math.cos(pitch), math.cos(yaw)
    m = ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
         (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
         (-sp, cp * sr, cp * cr))
    u = np.float32(math.sqrt(max(0.0, 1 + m[0][0] + m[1][1] + m[2][2])) / 2.0)
    x = np.float32(math.sqrt(max(0.0, 1 + m[0][0] - m[1][1] - m[2][2])) / 2.0)
    y = np.float32(math.sqrt(max(0.0, 1 - m[0][0] + m[1][1] - m[2][2])) / 2.0)
    z = np.float32(math.sqrt(max(0.0, 1 - m[0][0] - m[1][1] + m[2][2])) / 2.0)
    return np.array([u, x if m[2][1] - m[1][2] >= 0 else -x,
                     y if m[0][2] - m[2][0] >= 0 else -y,
                     z if m[1][0] - m[0][1] >= 0 else -z], np.float32)


def _normalized(quaternion: np.ndarray) -> np.ndarray:
    """``Quaternion::normalized``: squares summed in double, divided in float32."""
    total = 0.0
    for value in quaternion:
        total += float(np.float32(value * value))
    length = np.float32(math.sqrt(total))
    return quaternion / length if length > 0 else quaternion.copy()


# --------------------------------------------------------------------------- kernels

@inline
def _spread(v):
    """The 16 bits of ``v`` moved to every third bit (one axis of a Morton code)."""
    v = (v | (v << 16)) & 0x0000FF0000FF
    v = (v | (v << 8)) & 0x00F00F00F00F
    v = (v | (v << 4)) & 0x0C30C30C30C3
    return (v | (v << 2)) & 0x249249249249


@inline
def _table_bits(table):
    """log2 of a hash table's capacity (a power of two) and the mask of its slots."""
    bits = 0
    while (np.int64(1) << bits) < table.shape[0]:
        bits += 1
    return bits, table.shape[0] - 1


@inline
def _slot(code, bits, mask):
    """First slot to probe for ``code``: a multiplicative hash of its parent node, so
    that the eight children of a node share one cache line of the table."""
    return (((code >> 3) * np.int64(-7046029254386353131)) >> (64 - bits)) & (mask ^ 7) | (code & 7)


@kernel
def _transform(points, q, t, out):
    """``Pose6D::transform`` of each point: ``q * (0, p) * q.inv() + t``, float32."""
    u, x, y, z = q[0], q[1], q[2], q[3]
    zero = np.float32(0.0)
    for i in range(points.shape[0]):
        vx, vy, vz = points[i, 0], points[i, 1], points[i, 2]
        # q * Quaternion(0, v): octomath's operator*, evaluated left to right.
        aw = u * zero - x * vx - y * vy - z * vz
        ax = y * vz - vy * z + u * vx + zero * x
        ay = z * vx - vz * x + u * vy + zero * y
        az = x * vy - vx * y + u * vz + zero * z
        # ... * q.inv(), q.inv() = (u, -x, -y, -z)
        bx = ay * (-z) - (-y) * az + aw * (-x) + u * ax
        by = az * (-x) - (-z) * ax + aw * (-y) + u * ay
        bz = ax * (-y) - (-x) * ay + aw * (-z) + u * az
        out[i, 0] = bx + t[0]
        out[i, 1] = by + t[1]
        out[i, 2] = bz + t[2]


@kernel
def morton_codes(keys):
    """Morton code of each row of int keys (n, 3), x in the lowest bit."""
    out = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        code = np.int64(0)
        for axis in range(3):
            code |= _spread(np.int64(keys[i, axis]) & 0xFFFF) << axis
        out[i] = code
    return out


@kernel
def morton_keys(codes):
    """Inverse of :func:`morton_codes`: (n, 3) int32 keys."""
    out = np.empty((codes.shape[0], 3), np.int32)
    for i in range(codes.shape[0]):
        for axis in range(3):
            v = (codes[i] >> axis) & 0x249249249249
            v = (v | (v >> 2)) & 0x0C30C30C30C3
            v = (v | (v >> 4)) & 0x00F00F00F00F
            v = (v | (v >> 8)) & 0x0000FF0000FF
            v = (v | (v >> 16)) & 0xFFFF
            out[i, axis] = v
    return out


@kernel
def _endpoint_keys(points, origin, factor, max_range, table):
    """Insert the key of every end point within ``max_range`` into hash set ``table``.

    ``coordToKeyChecked``: an end point outside the key range is dropped. The table
    must have room for every point (its capacity at least twice their number). Returns
    the number of keys inserted.
    """
    bits, mask = _table_bits(table)
    count = 0
    ox, oy, oz = origin[0], origin[1], origin[2]
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        dx, dy, dz = px - ox, py - oy, pz - oz
        if max_range >= 0.0 and math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)) > max_range:
            continue
        code = np.int64(0)
        inside = True
        for axis in range(3):
            c = np.float64(points[i, axis])
            k = np.floor(factor * c)
            if not (k >= -32768.0 and k < 32768.0):
                inside = False
                break
            code |= _spread(np.int64(k) + 32768) << axis
        if not inside:
            continue
        slot = _slot(code, bits, mask)
        while table[slot] != -1 and table[slot] != code:
            slot = (slot + 1) & mask
        if table[slot] == -1:
            table[slot] = code
            count += 1
    return count


@kernel
def _ray_keys(points, origin, resolution, factor, max_range, table, count, start):
    """Insert the keys of the rays of ``points[start:]`` into hash set ``table``.

    ``computeRayKeys`` from ``origin`` to each end point (or to ``max_range`` along
    it). Stops before a ray that could push the table past half full. Returns
    ``(index of the next point, keys in the table)``.
    """
    bits, mask = _table_bits(table)
    ox, oy, oz = origin[0], origin[1], origin[2]
    o = np.empty(3, np.float32)
    o[0], o[1], o[2] = ox, oy, oz
    key_origin = np.empty(3, np.int64)
    origin_inside = True
    for axis in range(3):
        k = np.floor(factor * np.float64(o[axis]))
        if not (k >= -32768.0 and k < 32768.0):
            origin_inside = False
            k = 0.0
        key_origin[axis] = np.int64(k) + 32768
    if not origin_inside:
        return points.shape[0], count
    end = np.empty(3, np.float32)
    direction = np.empty(3, np.float32)
    key_end = np.empty(3, np.int64)
    key = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3, np.float64)
    t_delta = np.empty(3, np.float64)
    half = table.shape[0] // 2
    for i in range(start, points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        dx, dy, dz = px - ox, py - oy, pz - oz
        norm = math.sqrt(np.float64(dx * dx + dy * dy + dz * dz))
        if max_range < 0.0 or norm <= max_range:
            end[0], end[1], end[2] = px, py, pz
        else:
            # (p - origin).normalized() * (float) maxrange + origin
            length = np.float32(norm)
            reach = np.float32(max_range)
            end[0] = ox + (dx / length) * reach
            end[1] = oy + (dy / length) * reach
            end[2] = oz + (dz / length) * reach
        inside = True
        for axis in range(3):
            k = np.floor(factor * np.float64(end[axis]))
            if not (k >= -32768.0 and k < 32768.0):
                inside = False
                break
            key_end[axis] = np.int64(k) + 32768
        if not inside:
            continue
        manhattan = (abs(key_end[0] - key_origin[0]) + abs(key_end[1] - key_origin[1])
                     + abs(key_end[2] - key_origin[2]))
        if count + manhattan + 1 > half:
            return i, count
        if manhattan == 0:
            continue
        ex, ey, ez = end[0] - ox, end[1] - oy, end[2] - oz
        length = np.float32(math.sqrt(np.float64(ex * ex + ey * ey + ez * ez)))
        direction[0], direction[1], direction[2] = ex / length, ey / length, ez / length
        for axis in range(3):
            key[axis] = key_origin[axis]
            if direction[axis] > 0.0:
                step[axis] = 1
            elif direction[axis] < 0.0:
                step[axis] = -1
            else:
                step[axis] = 0
            if step[axis] != 0:
                border = (np.float64(key[axis] - 32768) + 0.5) * resolution
                border += np.float64(np.float32(step[axis] * resolution * 0.5))
                t_max[axis] = (border - np.float64(o[axis])) / np.float64(direction[axis])
                t_delta[axis] = resolution / abs(np.float64(direction[axis]))
            else:
                t_max[axis] = _DOUBLE_MAX
                t_delta[axis] = _DOUBLE_MAX
        while True:  # the origin's key first, then every key the ray enters
            code = np.int64(0)
            for axis in range(3):
                code |= _spread(key[axis]) << axis
            slot = _slot(code, bits, mask)
            while table[slot] != -1 and table[slot] != code:
                slot = (slot + 1) & mask
            if table[slot] == -1:
                table[slot] = code
                count += 1
            if t_max[0] < t_max[1]:
                dim = 0 if t_max[0] < t_max[2] else 2
            else:
                dim = 1 if t_max[1] < t_max[2] else 2
            if step[dim] == 0:
                break
            key[dim] += step[dim]
            t_max[dim] += t_delta[dim]
            if key[dim] < 0 or key[dim] >= 65536:
                break
            if key[0] == key_end[0] and key[1] == key_end[1] and key[2] == key_end[2]:
                break
            # Past the ray's length without reaching the end key (rounding): stop there.
            if min(min(t_max[0], t_max[1]), t_max[2]) > length:
                break
    return points.shape[0], count


@kernel
def _contains(table, codes):
    """Which of ``codes`` are in hash set ``table``."""
    bits, mask = _table_bits(table)
    out = np.zeros(codes.shape[0], np.bool_)
    for i in range(codes.shape[0]):
        code = codes[i]
        slot = _slot(code, bits, mask)
        while table[slot] != -1 and table[slot] != code:
            slot = (slot + 1) & mask
        out[i] = table[slot] == code
    return out


@kernel
def _rehash(old, new):
    """Insert the keys of hash set ``old`` into the empty hash set ``new``."""
    bits, mask = _table_bits(new)
    for i in range(old.shape[0]):
        code = old[i]
        if code == -1:
            continue
        slot = _slot(code, bits, mask)
        while new[slot] != -1:
            slot = (slot + 1) & mask
        new[slot] = code


@kernel
def _rehash_values(old_keys, old_values, new_keys, new_values):
    """Insert the entries of hash map ``old`` into the empty hash map ``new``."""
    bits, mask = _table_bits(new_keys)
    for i in range(old_keys.shape[0]):
        code = old_keys[i]
        if code == -1:
            continue
        slot = _slot(code, bits, mask)
        while new_keys[slot] != -1:
            slot = (slot + 1) & mask
        new_keys[slot] = code
        new_values[slot] = old_values[i]


@kernel
def _apply_batch(codes, delta, keys, values, count, leaf_start, leaf_end, leaf_value,
                 clamp_min, clamp_max):
    """Apply log-odds change ``delta[i]`` (or ``delta[0]`` for all) to voxel ``codes[i]``.

    ``keys``/``values`` is the hash map of the voxels changed so far; a voxel not in it
    takes the value of the original leaf containing it (``leaf_start <= code <
    leaf_end``, sorted), or starts at 0 when no leaf does. ``updateNode``'s rule: no
    change when the voxel exists and is already at the bound the change points to;
    otherwise add and clamp. Entries of ``codes`` equal to -1 are skipped. Returns the
    number of entries of the map; the map must have room for all of ``codes``.
    """
    bits, mask = _table_bits(keys)
    one_delta = delta.shape[0] == 1
    leaves = leaf_start.shape[0]
    for i in range(codes.shape[0]):
        code = codes[i]
        if code == -1:
            continue
        d = delta[0] if one_delta else delta[i]
        slot = _slot(code, bits, mask)
        while keys[slot] != -1 and keys[slot] != code:
            slot = (slot + 1) & mask
        exists = keys[slot] == code
        value = np.float32(0.0)
        if exists:
            value = values[slot]
        elif leaves > 0:
            j = np.searchsorted(leaf_start, code, side="right") - 1
            if j >= 0 and code < leaf_end[j]:
                exists = True
                value = leaf_value[j]
        if exists and ((d >= 0 and value >= clamp_max) or (d <= 0 and value <= clamp_min)):
            continue
        value = value + d
        if value < clamp_min:
            value = clamp_min
        elif value > clamp_max:
            value = clamp_max
        if keys[slot] != code:
            keys[slot] = code
            count += 1
        values[slot] = value
    return count


# --------------------------------------------------------------------------- scans

@dataclass(frozen=True)
class ScanUpdate:
    """The voxels one scan changes: Morton codes of free and of occupied voxels (disjoint)."""

    free: np.ndarray
    occupied: np.ndarray


def _table(capacity: int) -> np.ndarray:
    size = 1 << max(4, int(capacity - 1).bit_length())
    return np.full(size, _EMPTY, np.int64)


def scan_update(points: np.ndarray, origin: np.ndarray, resolution: float,
                max_range: float = -1.0, max_voxels: int | None = None) -> ScanUpdate:
    """The free and occupied voxels of one scan (``computeUpdate``), as Morton codes.

    Parameters
    ----------
    points : ndarray of float32, shape (n, 3)
        End points in the map frame, metres.
    origin : ndarray of float32, shape (3,)
        Sensor origin in the map frame, metres.
    resolution : float
        Voxel edge, metres.
    max_range : float
        Longest ray, metres; negative for no limit (octomap's ``-1``).
    max_voxels : int or None
        Most free voxels one scan may touch.

    Raises
    ------
    PayloadTooLarge
        The scan touches more than ``max_voxels`` free voxels.
    """
    points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    origin = np.ascontiguousarray(origin, dtype=np.float32).reshape(3)
    resolution = check_resolution(resolution, "resolution", "bad_resolution")
    factor = 1.0 / resolution
    occupied = _table(2 * max(1, points.shape[0]))
    _endpoint_keys(points, origin, factor, float(max_range), occupied)
    free = _table(max(1024, 32 * points.shape[0]))
    start, count = 0, 0
    while start < points.shape[0]:
        start, count = _ray_keys(points, origin, resolution, factor, float(max_range),
                                 free, count, start)
        if start < points.shape[0]:
            if max_voxels is not None and count > max_voxels:
                raise PayloadTooLarge(f"a scan frees more than {max_voxels} voxels "
                                      "(setting ROBOEARTH_SCAN_MAX_VOXELS); use a coarser "
                                      "resolution or a max range", code="too_many_voxels")
            grown = np.full(2 * free.shape[0], _EMPTY, np.int64)
            _rehash(free, grown)
            free = grown
    free_codes = free[free != _EMPTY]
    occupied_codes = occupied[occupied != _EMPTY]
    # Free never overrides occupied within one scan (computeUpdate's last loop).
    free_codes = free_codes[~_contains(occupied, free_codes)]
    if max_voxels is not None and free_codes.size > max_voxels:
        raise PayloadTooLarge(f"a scan frees {free_codes.size} voxels, more than "
                              f"{max_voxels} (setting ROBOEARTH_SCAN_MAX_VOXELS)",
                              code="too_many_voxels")
    return ScanUpdate(free_codes, occupied_codes)


def insert_scans(scans: Iterable[Scan], resolution: float, *, octomap: OctoMap | None = None,
                 max_range: float = -1.0, sensor_model: SensorModel = SensorModel(),
                 max_voxels: int | None = None) -> Fused:
    """Insert ``scans``, one after the other, as octomap's ``insertPointCloud`` does.

    Parameters
    ----------
    scans : iterable of Scan
    resolution : float
        Voxel edge, metres; must equal ``octomap.resolution`` when a tree is given.
    octomap : OctoMap or None
        The tree to insert into (its leaves keep their log-odds); None for a new tree.
    max_range : float
        Longest ray, metres; negative for no limit.
    sensor_model : SensorModel
    max_voxels : int or None
        Most voxels the scans may change in all (and free per scan).

    Returns
    -------
    Fused
        An ``OcTree`` with the full log-odds, pruned as octomap leaves it, and how many
        voxels changed value.

    Raises
    ------
    BadInput
        The resolution is bad, or differs from the tree's.
    PayloadTooLarge
        More than ``max_voxels`` voxels would change.
    """
    resolution = check_resolution(resolution, "resolution", "bad_resolution")
    if octomap is not None and not math.isclose(octomap.resolution, resolution, rel_tol=1e-9):
        raise BadInput(f"the scans' resolution {resolution} m differs from the OctoMap's "
                       f"{octomap.resolution} m", code="resolution_mismatch")
    try:
        max_range = float(max_range)
    except (TypeError, ValueError):
        raise BadInput(f"max_range must be a number of metres, got {max_range!r}",
                       code="bad_max_range") from None
    if math.isnan(max_range):
        raise BadInput("max_range must be a number of metres, got NaN", code="bad_max_range")
    hit, miss = sensor_model.hit_log_odds, sensor_model.miss_log_odds

    def batches():
        for scan in scans:
            points, origin = scan.in_map_frame()
            update = scan_update(points, origin, resolution, max_range, max_voxels)
            yield update.free, np.array([miss], np.float32)
            yield update.occupied, np.array([hit], np.float32)

    base = octomap if octomap is not None else _empty_tree(resolution)
    return apply_log_odds_updates(base, batches(), *sensor_model.clamp_log_odds,
                                  max_voxels=max_voxels)


def _empty_tree(resolution: float) -> OctoMap:
    return OctoMap(resolution, "OcTree", np.zeros((0, 3), np.int32), np.zeros(0, np.int32),
                   np.zeros(0, np.float32))


# --------------------------------------------------------------------------- updates

def leaf_codes(octomap: OctoMap) -> tuple[np.ndarray, np.ndarray]:
    """Morton code of each leaf's lower corner voxel and its depth (0 root .. 16 voxel)."""
    codes = morton_codes(octomap.origin.astype(np.int64) + KEY_OFFSET)
    depth = TREE_DEPTH - np.log2(octomap.size).round().astype(np.int64)
    return codes, depth


def apply_log_odds_updates(octomap: OctoMap,
                           batches: Iterable[tuple[np.ndarray, np.ndarray]],
                           clamp_min: float, clamp_max: float, *,
                           max_voxels: int | None = None) -> Fused:
    """Add log-odds changes to voxels of a tree, batch after batch; clamp; prune.

    Each batch is ``(codes, delta)``: int64 Morton codes of distinct voxels and the
    float32 change for each (or one change for all). Within a batch the order does not
    matter (each voxel appears once); batches are applied in order. A voxel changes as
    ``OccupancyOcTreeBase::updateNode(key, delta, lazy_eval=false)`` changes it (see
    the module's description), and the result is pruned as octomap's updates prune:
    on the paths to the voxels that changed only.

    Parameters
    ----------
    octomap : OctoMap
        The tree before; its leaves keep their value where nothing changes.
    batches : iterable of (ndarray of int64, ndarray of float32)
    clamp_min, clamp_max : float
        Clamping bounds as log-odds (float32).
    max_voxels : int or None
        Most voxels that may change in all.

    Returns
    -------
    Fused
        The tree after, an ``OcTree`` (colours and stamps of the tree before are dropped),
        and how many voxels changed value.

    Raises
    ------
    PayloadTooLarge
        More than ``max_voxels`` voxels change.
    """
    clamp_min, clamp_max = np.float32(clamp_min), np.float32(clamp_max)
    start, depth = leaf_codes(octomap)
    order = np.argsort(start, kind="stable")
    start, depth = start[order], depth[order]
    leaf_value = octomap.log_odds[order]
    end = start + (np.int64(1) << (3 * (TREE_DEPTH - depth)))
    keys = np.full(1 << 16, _EMPTY, np.int64)
    values = np.zeros(keys.shape[0], np.float32)
    count = 0
    for codes, delta in batches:
        codes = np.ascontiguousarray(codes, dtype=np.int64)
        delta = np.ascontiguousarray(delta, dtype=np.float32).reshape(-1)
        if delta.shape[0] not in (1, codes.shape[0]):
            raise BadInput(f"a batch has {codes.shape[0]} voxels and {delta.shape[0]} changes")
        if 2 * (count + codes.shape[0]) > keys.shape[0]:
            grown_keys = _table(2 * (count + codes.shape[0]))
            grown_values = np.zeros(grown_keys.shape[0], np.float32)
            _rehash_values(keys, values, grown_keys, grown_values)
            keys, values = grown_keys, grown_values
        count = _apply_batch(codes, delta, keys, values, count, start, end, leaf_value,
                             clamp_min, clamp_max)
        if max_voxels is not None and count > max_voxels:
            raise PayloadTooLarge(f"the scans change more than {max_voxels} voxels "
                                  "(setting ROBOEARTH_SCAN_MAX_VOXELS)", code="too_many_voxels")
    used = keys != _EMPTY
    order = np.argsort(keys[used])
    return set_voxels(octomap, keys[used][order], values[used][order])


def encode_octomap(octomap: OctoMap, file_format: str,
                   sensor_model: SensorModel = SensorModel()) -> bytes:
    """The tree as ``graph2tree`` writes it: ``"ot"`` keeps the full log-odds (its
    ``.bt.ot``); ``"bt"`` is octomap's ``writeBinary``: each leaf made maximum-likelihood
    (``toMaxLikelihood``, to the model's clamping bounds), the tree pruned, occupancy only.

    Raises
    ------
    BadInput
        ``file_format`` is neither ``"ot"`` nor ``"bt"``.
    """
    if file_format == "ot":
        return write_ot(octomap)
    if file_format == "bt":
        return write_bt(prune_tree(max_likelihood(octomap, *sensor_model.clamp_log_odds)))
    raise BadInput(f"an OctoMap is written as 'bt' or 'ot', not {file_format!r}",
                   code="bad_format")
