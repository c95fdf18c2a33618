"""Scan files in: octomap's ScanGraph and scan logs, PLY and PCD point clouds.

Formats, recognised by content (never by file name), any of them possibly bzip2-compressed:

- ``.graph``, octomap's binary ScanGraph (``ScanGraph::readBinary``, as ``graph2tree``
  reads it): uint32 node count; per node a point cloud (uint32 n, then n vectors), a
  pose (a vector and a quaternion ``w, x, y, z``) and a uint32 id; then uint32 edge
  count and the edges (two uint32 ids, a pose, a float64 weight), which are read and
  not used. A vector is an int32 (3) and three float64, a quaternion an int32 (4) and four
  float64; octomap keeps them as float32. Little-endian, as octomap writes them on x86.
- a scan log, as ``log2graph`` reads it (``ScanGraph::readPlainASCII``): text lines
  ``NODE x y z roll pitch yaw`` start a scan with that sensor pose (radians), lines
  ``x y z`` are its end points in the sensor's frame, ``#`` lines are comments. Points
  before any ``NODE`` line form a scan taken at the origin (octomap's ``scan.dat``).
- PLY (ascii, binary little- or big-endian): the first element must be ``vertex`` with
  scalar properties ``x``, ``y``, ``z``; other properties and elements are ignored.
- PCD (PCL's format, ``DATA ascii`` or ``binary``; ``binary_compressed`` is refused):
  fields ``x``, ``y``, ``z``; its ``VIEWPOINT`` is the sensor pose unless one is given.

Point clouds (PLY, PCD) take the sensor pose the caller gives (an origin and an
orientation), or identity; graphs and logs carry their own and refuse another. Points
with a non-finite coordinate (PCL's marker of "no return") are dropped.
"""

from __future__ import annotations

import bz2
import math
import re
import struct
from collections.abc import Mapping

import numpy as np

from kb.errors import BadInput, PayloadTooLarge
from kb.mapping.scans import Scan, quaternion_from_euler

#: Most scans (graph nodes, log NODE lines) one file may hold.
MAX_SCANS_PER_FILE = 100_000

_VECTOR = np.dtype([("n", "<i4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
_POSE = struct.Struct("<i3di4d")
_EDGE = struct.Struct("<II")

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
              "double": "f8", "float64": "f8"}


def read_scan_file(data: bytes, *, pose: Mapping | None = None, name: str | None = None,
                   max_points: int, max_bytes: int) -> list[Scan]:
    """The scans of one file.

    Parameters
    ----------
    data : bytes
        The file, possibly bzip2-compressed.
    pose : mapping or None
        For a point cloud, the sensor pose (see :func:`pose_from_json`).
    name : str or None
        Only for messages.
    max_points : int
        Most points the file may hold.
    max_bytes : int
        Most bytes it may hold once decompressed.

    Raises
    ------
    BadInput
        The file is none of the formats, is malformed (the message says where), or is a
        graph or log given a pose.
    PayloadTooLarge
        More than ``max_points`` points or ``max_bytes`` bytes.
    """
    what = name or "the scan file"
    if data.startswith(b"BZh"):
        data = _bunzip(data, max_bytes, what)
    head = data[:4096]
    if head.startswith(b"ply"):
        translation, rotation = pose_from_json(pose)
        return [Scan(_read_ply(data, what, max_points), translation, rotation)]
    if re.search(rb"^(# \.PCD|VERSION|FIELDS)", head, re.M) and b"DATA" in data[:65536]:
        points, viewpoint = _read_pcd(data, what, max_points)
        translation, rotation = pose_from_json(pose) if pose is not None else viewpoint
        return [Scan(points, translation, rotation)]
    if _looks_like_text(head):
        _refuse_pose(pose, what, "scan log")
        return _read_log(data, what, max_points)
    _refuse_pose(pose, what, "ScanGraph")
    return _read_graph(data, what, max_points)


def pose_from_json(pose: Mapping | None) -> tuple[np.ndarray, np.ndarray]:
    """``{"origin": [x, y, z], "orientation": [w, x, y, z]}`` or ``{"origin": ...,
    "rpy": [roll, pitch, yaw]}`` (metres, radians) as (translation, quaternion).

    None (or an empty mapping) is the identity: the sensor at the map's origin.

    Raises
    ------
    BadInput
        Not such a mapping of finite numbers.
    """
    if not pose:
        return np.zeros(3, np.float32), np.array([1, 0, 0, 0], np.float32)
    if not isinstance(pose, Mapping):
        raise BadInput(f"a pose is an object with 'origin' and 'orientation' or 'rpy', "
                       f"got {pose!r}", code="bad_pose")
    unknown = set(pose) - {"origin", "orientation", "rpy"}
    if unknown:
        raise BadInput(f"a pose has no field {sorted(unknown)[0]!r}; it has 'origin' and "
                       "'orientation' (w, x, y, z) or 'rpy' (roll, pitch, yaw)", code="bad_pose")
    if "orientation" in pose and "rpy" in pose:
        raise BadInput("a pose gives 'orientation' or 'rpy', not both", code="bad_pose")
    translation = _numbers(pose.get("origin", [0, 0, 0]), 3, "origin")
    if "rpy" in pose:
        roll, pitch, yaw = _numbers(pose["rpy"], 3, "rpy")
        rotation = quaternion_from_euler(roll, pitch, yaw)
    else:
        rotation = np.array(_numbers(pose.get("orientation", [1, 0, 0, 0]), 4, "orientation"),
                            np.float32)
        if not rotation.any():
            raise BadInput("a pose's orientation quaternion cannot be all 0", code="bad_pose")
    return np.array(translation, np.float32), rotation


def _numbers(value: object, count: int, what: str) -> list[float]:
    if (not isinstance(value, (list, tuple)) or len(value) != count
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       and math.isfinite(v) and abs(v) < 1e9 for v in value)):
        raise BadInput(f"a pose's {what!r} must be {count} finite numbers, got {value!r}",
                       code="bad_pose")
    return [float(v) for v in value]


def _refuse_pose(pose: Mapping | None, what: str, kind: str) -> None:
    if pose:
        raise BadInput(f"{what} is a {kind}, which carries the pose of each scan; "
                       "send no pose for it", code="pose_not_allowed")


def _bunzip(data: bytes, max_bytes: int, what: str) -> bytes:
    decompressor = bz2.BZ2Decompressor()
    try:
        out = decompressor.decompress(data, max_length=max_bytes + 1)
    except (OSError, ValueError) as error:
        raise BadInput(f"{what} is not valid bzip2: {error}", code="bad_scan") from None
    if len(out) > max_bytes:
        raise PayloadTooLarge(f"{what} decompresses to more than {max_bytes} bytes "
                              "(setting ROBOEARTH_MAX_UPLOAD_BYTES)")
    if not decompressor.eof:
        raise BadInput(f"{what} is truncated bzip2", code="bad_scan")
    return out


def _looks_like_text(head: bytes) -> bool:
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    return all(ch.isprintable() or ch in "\r\n\t" for ch in text)


def _check_points(count: int, max_points: int, what: str) -> None:
    if count > max_points:
        raise PayloadTooLarge(f"{what} holds more than {max_points} points "
                              "(setting ROBOEARTH_SCAN_MAX_POINTS)", code="too_many_points")


def _finite(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(points).all(axis=1) & (np.abs(points) < 1e9).all(axis=1)
    return points[keep].astype(np.float32)


# --------------------------------------------------------------------------- ScanGraph

def _read_graph(data: bytes, what: str, max_points: int) -> list[Scan]:
    pos = 0

    def need(size: int, where: str) -> None:
        if pos + size > len(data):
            raise BadInput(f"{what} is truncated in {where} (byte {pos}); it is neither a "
                           "ScanGraph, a scan log, PLY nor PCD, or it is cut short",
                           code="bad_scan")

    need(4, "the node count")
    (nodes,) = struct.unpack_from("<I", data, pos)
    pos += 4
    if nodes > MAX_SCANS_PER_FILE:
        raise BadInput(f"{what} declares {nodes} scans, more than {MAX_SCANS_PER_FILE}",
                       code="bad_scan")
    scans, total = [], 0
    for node in range(nodes):
        need(4, f"scan {node}'s point count")
        (count,) = struct.unpack_from("<I", data, pos)
        pos += 4
        total += count
        _check_points(total, max_points, what)
        need(count * _VECTOR.itemsize + _POSE.size + 4, f"scan {node}")
        vectors = np.frombuffer(data, _VECTOR, count, pos)
        pos += count * _VECTOR.itemsize
        pose = _POSE.unpack_from(data, pos)
        pos += _POSE.size + 4  # the pose, then the node id
        if count and (vectors["n"] != 3).any() or pose[0] != 3 or pose[4] != 4:
            raise BadInput(f"{what}: scan {node} is not a ScanGraph node (its vectors do not "
                           "say they have 3 coordinates)", code="bad_scan")
        points = np.stack([vectors["x"], vectors["y"], vectors["z"]], axis=1)
        with np.errstate(over="ignore"):
            scan_points = points.astype(np.float32)
            translation = np.array(pose[1:4], np.float32)
            rotation = np.array(pose[5:9], np.float32)
        if not (np.isfinite(scan_points).all() and np.isfinite(translation).all()
                and np.isfinite(rotation).all()):
            raise BadInput(f"{what}: scan {node} has a coordinate that is not a finite "
                           "float32", code="bad_scan")
        scans.append(Scan(scan_points, translation, rotation, graph_node=True))
    need(4, "the edge count")
    (edges,) = struct.unpack_from("<I", data, pos)
    pos += 4
    edge_size = _EDGE.size + _POSE.size + 8
    need(edges * edge_size, "the edges")
    pos += edges * edge_size
    if pos != len(data):
        raise BadInput(f"{what} has {len(data) - pos} bytes after its ScanGraph's last edge",
                       code="bad_scan")
    return scans


# --------------------------------------------------------------------------- scan logs

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _read_log(data: bytes, what: str, max_points: int) -> list[Scan]:
    text = data.decode("ascii")
    scans: list[Scan] = []
    pose: tuple[np.ndarray, np.ndarray] | None = None
    rows: list[list[float]] = []

    def finish() -> None:
        if pose is None and not rows:
            return
        translation, rotation = pose if pose is not None else (None, None)
        points = _finite(np.array(rows, np.float64)) if rows else np.zeros((0, 3), np.float32)
        if translation is None:
            scans.append(Scan(points, graph_node=True))
        else:
            scans.append(Scan(points, translation, rotation, graph_node=True))

    total = 0
    for number, line in enumerate(text.splitlines(), 1):
        if not line or line.startswith(("#", " ")):  # as readPlainASCII skips them
            continue
        fields = line.split()
        if fields[0] == "NODE":
            if len(fields) < 7 or not all(re.fullmatch(_NUMBER, f) for f in fields[1:7]):
                raise BadInput(f"{what} line {number}: a NODE line is 'NODE x y z roll pitch "
                               "yaw'", code="bad_scan")
            finish()
            if len(scans) >= MAX_SCANS_PER_FILE:
                raise BadInput(f"{what} has more than {MAX_SCANS_PER_FILE} scans", code="bad_scan")
            # readPlainASCII reads all six as float; Pose6D takes the angles as double.
            x, y, z, roll, pitch, yaw = (float(np.float32(f)) for f in fields[1:7])
            pose = (np.array([x, y, z], np.float32), quaternion_from_euler(roll, pitch, yaw))
            rows = []
            continue
        if len(fields) < 3 or not all(re.fullmatch(_NUMBER, f) for f in fields[:3]):
            raise BadInput(f"{what} line {number}: expected 'x y z' or a NODE line, got "
                           f"{line[:60]!r}", code="bad_scan")
        total += 1
        _check_points(total, max_points, what)
        rows.append([float(f) for f in fields[:3]])
    finish()
    if not scans:
        raise BadInput(f"{what} holds no points", code="bad_scan")
    return scans


# --------------------------------------------------------------------------- PLY

def _read_ply(data: bytes, what: str, max_points: int) -> np.ndarray:
    end = data.find(b"end_header")
    if end < 0 or end > 65536:
        raise BadInput(f"{what}: a PLY header ends with 'end_header'", code="bad_scan")
    body_start = data.index(b"\n", end) + 1 if b"\n" in data[end:] else len(data)
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, vertices, properties, element = None, None, [], None
    for line in lines[1:]:
        fields = line.split()
        if not fields or fields[0] in ("comment", "obj_info"):
            continue
        if fields[0] == "format" and len(fields) >= 2:
            fmt = fields[1]
        elif fields[0] == "element" and len(fields) == 3:
            element = fields[1]
            if vertices is None:
                if element != "vertex" or not fields[2].isdigit():
                    raise BadInput(f"{what}: the first PLY element must be 'vertex N'",
                                   code="bad_scan")
                vertices = int(fields[2])
        elif fields[0] == "property" and element == "vertex" and vertices is not None:
            if fields[1] == "list" or len(fields) != 3 or fields[1] not in _PLY_TYPES:
                raise BadInput(f"{what}: vertex property {' '.join(fields[1:])!r} is not a "
                               "scalar PLY type", code="bad_scan")
            properties.append((fields[2], _PLY_TYPES[fields[1]]))
    names = [n for n, _ in properties]
    if vertices is None or not {"x", "y", "z"} <= set(names):
        raise BadInput(f"{what}: a PLY point cloud needs a vertex element with x, y and z",
                       code="bad_scan")
    _check_points(vertices, max_points, what)
    if fmt == "ascii":
        rows = data[body_start:].split(b"\n", vertices)[:vertices]
        try:
            table = np.array(b" ".join(rows).split(), np.float64)
            table = table.reshape(vertices, len(properties))
        except ValueError:
            raise BadInput(f"{what}: the PLY body does not hold {vertices} vertices of "
                           f"{len(properties)} numbers", code="bad_scan") from None
        columns = [table[:, names.index(axis)] for axis in "xyz"]
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in properties])
        if len(data) - body_start < vertices * dtype.itemsize:
            raise BadInput(f"{what}: the PLY body is shorter than its {vertices} vertices",
                           code="bad_scan")
        table = np.frombuffer(data, dtype, vertices, body_start)
        columns = [table[axis].astype(np.float64) for axis in "xyz"]
    else:
        raise BadInput(f"{what}: PLY format {fmt!r} is not ascii, binary_little_endian or "
                       "binary_big_endian", code="bad_scan")
    return _finite(np.stack(columns, axis=1))


# --------------------------------------------------------------------------- PCD

def _read_pcd(data: bytes, what: str, max_points: int) -> tuple[np.ndarray, tuple]:
    header: dict[str, list[str]] = {}
    pos = 0
    while pos < min(len(data), 65536):
        newline = data.find(b"\n", pos)
        newline = len(data) if newline < 0 else newline
        line = data[pos:newline].decode("ascii", "replace").strip()
        pos = newline + 1
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        header[fields[0].upper()] = fields[1:]
        if fields[0].upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        points = int(header.get("POINTS", [None])[0] or int(header["WIDTH"][0]) * int(header["HEIGHT"][0]))
        encoding = header["DATA"][0].lower()
        viewpoint = [float(v) for v in header.get("VIEWPOINT", "0 0 0 1 0 0 0".split())]
    except (KeyError, IndexError, ValueError):
        raise BadInput(f"{what}: a PCD header needs FIELDS, SIZE, TYPE, POINTS (or WIDTH and "
                       "HEIGHT) and DATA", code="bad_scan") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)) or not {"x", "y", "z"} <= set(names):
        raise BadInput(f"{what}: PCD FIELDS, SIZE, TYPE and COUNT disagree, or x, y, z are "
                       "missing", code="bad_scan")
    if len(viewpoint) != 7 or not all(math.isfinite(v) for v in viewpoint):
        raise BadInput(f"{what}: PCD VIEWPOINT is 'tx ty tz qw qx qy qz'", code="bad_scan")
    _check_points(points, max_points, what)
    if encoding == "ascii":
        width = sum(counts)
        rows = data[pos:].split(b"\n", points)[:points]
        try:
            table = np.array(b" ".join(rows).split(), np.float64).reshape(points, width)
        except ValueError:
            raise BadInput(f"{what}: the PCD body does not hold {points} points of {width} "
                           "values", code="bad_scan") from None
        offsets = np.cumsum([0] + counts)
        columns = [table[:, offsets[names.index(axis)]] for axis in "xyz"]
    elif encoding == "binary":
        kinds = {"F": "f", "I": "i", "U": "u"}
        try:
            dtype = np.dtype([(n, f"<{kinds[t]}{s}", (c,)) for n, s, t, c in
                              zip(names, sizes, types, counts)])
        except (KeyError, TypeError):
            raise BadInput(f"{what}: PCD TYPE/SIZE {types}/{sizes} is not a number type",
                           code="bad_scan") from None
        if len(data) - pos < points * dtype.itemsize:
            raise BadInput(f"{what}: the PCD body is shorter than its {points} points",
                           code="bad_scan")
        table = np.frombuffer(data, dtype, points, pos)
        columns = [table[axis][:, 0].astype(np.float64) for axis in "xyz"]
    else:
        raise BadInput(f"{what}: PCD DATA {encoding!r} is not read (send ascii or binary)",
                       code="bad_scan")
    translation = np.array(viewpoint[:3], np.float32)
    rotation = np.array(viewpoint[3:], np.float32)
    if not rotation.any():
        raise BadInput(f"{what}: PCD VIEWPOINT's quaternion is all 0", code="bad_scan")
    return _finite(np.stack(columns, axis=1)), (translation, rotation)
