"""OctoMap files in and out: ``.bt`` and ``.ot`` decoded into a flat table of leaves.

An OctoMap is an octree over a cube of 2**16 voxels a side. This module never builds
the tree: compiled kernels walk the file's depth-first node stream (the walk is
inherently sequential), one pass to count and check it, one to fill the leaf table,
and only the leaves are kept, as numpy arrays.

Axis convention, used by every function here and in :mod:`kb.mapping.grid`: a *voxel index*
``i`` along x, y or z is octomap's key minus 32768, and spans ``[i * res, (i + 1) * res)``
metres. A leaf at depth ``d`` (0 = root, 16 = one voxel) is an aligned cube of
``2**(16 - d)`` voxels a side; :attr:`OctoMap.origin` holds the voxel index of its
lower corner and :attr:`OctoMap.size` that edge length in voxels.

Formats read, all by content (never by file name), following octomap's own readers:

- ``.bt`` (``AbstractOccupancyOcTree::readBinary``): the text header
  ``# Octomap OcTree binary file`` / ``id`` / ``size`` / ``res`` / ``data``, or the
  header-less 2010 layout (int32 tree type 3, float64 resolution, uint32 size). The node
  stream stores two bytes per inner node, two bits per child: ``01`` free leaf, ``10``
  occupied leaf, ``11`` inner node (its own two bytes follow, depth first), ``00`` none
  (``OccupancyOcTreeBase::readBinaryNode``). Leaves get octomap's clamping log-odds.
  Every occupancy tree writes the same stream, so a ``ColorOcTree`` or ``OcTreeStamped``
  header loads as an ``OcTree``, as octomap does.
- ``.ot`` (``AbstractOcTree::read``): header ``# Octomap OcTree file``, then per node,
  depth first, its data (float32 log-odds; plus r, g, b for ``ColorOcTree``; plus a uint32
  timestamp for ``OcTreeStamped``) and a byte whose bit ``i`` says child ``i`` follows
  (``OcTreeBaseImpl::readNodesRecurs``).

Child ``i`` of a node lies at ``+half`` along x if bit 0 of ``i`` is set, y for bit 1,
z for bit 2 (octomap's ``computeChildKey``).

Untrusted input: every read is bounds-checked; a file is rejected with
:class:`~kb.errors.BadInput` when it is truncated, has bytes after its last node,
declares a ``size`` that is not the number of nodes it holds, more than
:data:`MAX_NODES` nodes, a resolution outside 1 mm to 100 m, an unknown
tree type, a node below depth 16, or a NaN log-odds. Memory is allocated only after the
structure has been counted, so it is proportional to what the file really holds.
"""

from __future__ import annotations

import functools
import math
import re
import struct
from dataclasses import dataclass

import numpy as np

from kb.compiled import kernel
from kb.errors import BadInput

#: Most nodes (inner and leaves) a file may declare and hold: four times Freiburg's
#: campus map (5.5 M nodes). The leaf table costs 20 bytes a leaf, so this bounds the
#: decoder's memory at about 400 MB whatever an upload claims.
MAX_NODES = 20_000_000

#: Most header bytes read before ``data`` must have appeared.
MAX_HEADER_BYTES = 64 * 1024

TREE_DEPTH = 16
KEY_OFFSET = 32768  # octomap's tree_max_val: key of voxel index 0

#: The resolutions (metres) a map may have. octomap accepts any double, but a tree of
#: 2**16 voxels a side at 1e-300 m spans nothing, so heights in metres fall outside its key
#: range; below 1 mm no sensor maps, above 100 m a voxel is bigger than any building.
MIN_RESOLUTION = 0.001
MAX_RESOLUTION = 100.0

BT_HEADER = b"# Octomap OcTree binary file"
OT_HEADER = b"# Octomap OcTree file"

#: Bytes of node data before the child byte in ``.ot``, by tree type
#: (``OcTreeNode``: float log-odds; ``ColorOcTreeNode``: + 3 colour bytes;
#: ``OcTreeNodeStamped``: + uint32 timestamp).
OT_NODE_DATA_BYTES = {"OcTree": 4, "ColorOcTree": 7, "OcTreeStamped": 8}

#: Tree types whose ``writeBinary`` produces the occupancy-only ``.bt`` stream.
BT_TREE_TYPES = ("OcTree", "ColorOcTree", "OcTreeStamped")


def _logodds(probability: float) -> np.float32:
    """octomap's ``logodds(p) = log(p / (1 - p))``, stored as a float like octomap does."""
    return np.float32(math.log(probability / (1.0 - probability)))


#: Log-odds octomap gives ``.bt`` leaves: its default clamping thresholds 0.971 and
#: 0.1192 (``OccupancyOcTreeBase``'s constructor), i.e. 3.5110307 and -2.0000279.
OCCUPIED_LOG_ODDS = _logodds(0.971)
FREE_LOG_ODDS = _logodds(0.1192)
#: Log-odds octomap gives a ``.bt`` inner node that turns out to have no children:
#: ``getMaxChildLogOdds()`` of no children, ``-FLT_MAX``. Such a node is a (free) leaf.
CHILDLESS_LOG_ODDS = np.float32(-np.finfo(np.float32).max)


@dataclass(frozen=True)
class OctoMap:
    """The leaves of an OctoMap, as a flat table.

    Attributes
    ----------
    resolution : float
        Edge of one voxel, metres.
    tree_type : str
        ``"OcTree"``, ``"ColorOcTree"`` or ``"OcTreeStamped"``.
    origin : ndarray of int32, shape (n, 3)
        Voxel index (x, y, z) of each leaf's lower corner: octomap key minus 32768.
    size : ndarray of int32, shape (n,)
        Edge of each leaf in voxels, ``2**(16 - depth)``.
    log_odds : ndarray of float32, shape (n,)
        Each leaf's occupancy log-odds.
    color : ndarray of uint8, shape (n, 3), or None
        r, g, b of each leaf for a ``ColorOcTree`` read from ``.ot``, else None.
    """

    resolution: float
    tree_type: str
    origin: np.ndarray
    size: np.ndarray
    log_odds: np.ndarray
    color: np.ndarray | None = None

    def __post_init__(self) -> None:
        # Arrays are coerced once, here, to the dtypes the kernels are compiled for.
        origin = np.ascontiguousarray(self.origin, dtype=np.int32)
        n = origin.shape[0] if origin.ndim == 2 else -1
        if origin.ndim != 2 or origin.shape[1] != 3:
            raise BadInput(f"origin must have shape (n, 3), got {origin.shape}")
        size = np.ascontiguousarray(self.size, dtype=np.int32)
        log_odds = np.ascontiguousarray(self.log_odds, dtype=np.float32)
        if size.shape != (n,) or log_odds.shape != (n,):
            raise BadInput(f"size and log_odds must have shape ({n},), got {size.shape} "
                           f"and {log_odds.shape}")
        color = self.color
        if color is not None:
            color = np.ascontiguousarray(color, dtype=np.uint8)
            if color.shape != (n, 3):
                raise BadInput(f"color must have shape ({n}, 3), got {color.shape}")
        if self.tree_type not in OT_NODE_DATA_BYTES:
            raise BadInput(f"tree_type must be one of {', '.join(OT_NODE_DATA_BYTES)}, "
                           f"got {self.tree_type!r}")
        resolution = check_resolution(self.resolution)
        for name, value in (("resolution", resolution), ("origin", origin), ("size", size),
                            ("log_odds", log_odds), ("color", color)):
            object.__setattr__(self, name, value)
        if n > 0:
            low, high = self._bounds
            if (low < -KEY_OFFSET).any() or (high > KEY_OFFSET).any() or (size < 1).any():
                raise BadInput("a leaf lies outside the octree's key range [-32768, 32768) voxels "
                               f"(the leaves span {low.tolist()} to {high.tolist()})", code="bad_octomap")

    @property
    def leaf_count(self) -> int:
        return int(self.size.shape[0])

    def occupied(self, threshold: float = 0.5) -> np.ndarray:
        """Boolean mask of the occupied leaves.

        A leaf is occupied when its log-odds is at least ``logodds(threshold)``, compared
        in float32 as octomap's ``isNodeOccupied`` does.

        Parameters
        ----------
        threshold : float
            Occupancy probability, strictly between 0 and 1.

        Raises
        ------
        BadInput
            ``threshold`` is not strictly between 0 and 1.
        """
        return self.log_odds >= occupancy_log_odds(threshold)

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corner (x, y, z) of the box around all leaves, metres.

        Raises
        ------
        BadInput
            The map has no leaves.
        """
        low, high = self.voxel_bounds()
        return low * self.resolution, high * self.resolution

    def voxel_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lowest voxel index and one past the highest, (x, y, z), over all leaves (int64).

        Raises
        ------
        BadInput
            The map has no leaves.
        """
        if self.leaf_count == 0:
            raise BadInput("the OctoMap has no leaves", code="empty_octomap")
        low, high = self._bounds
        return low.copy(), high.copy()

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return _leaf_bounds(self.origin, self.size)


def occupancy_log_odds(threshold: float) -> np.float32:
    """``logodds(threshold)`` as the float32 octomap compares leaves with.

    Raises
    ------
    BadInput
        ``threshold`` is not a number strictly between 0 and 1.
    """
    try:
        value = float(threshold)
    except (TypeError, ValueError):
        raise BadInput(f"threshold must be a probability, got {threshold!r}") from None
    if not 0.0 < value < 1.0:
        raise BadInput(f"threshold must be strictly between 0 and 1, got {threshold!r}")
    return _logodds(value)


# --------------------------------------------------------------------------- kernels

# Status codes the fill kernels return; turned into messages by _check_fill.
_OK, _TRUNCATED, _TOO_DEEP = 0, 1, 2

# Both node streams are depth first, so the next record always belongs to the most
# recently announced inner node that has not been read yet: a stack of pending nodes
# (at most 7 siblings per level, plus one node's 8 children) replays the recursion.
_STACK = 8 * (TREE_DEPTH + 1)


@kernel
def _fill_bt_leaves(buf, pos, records, origin, size, log_odds):
    """Walk ``records`` two-byte ``.bt`` records from ``buf[pos]`` (the root's).

    Writes each leaf's lower corner (voxel index), size (voxels) and log-odds (octomap's
    clamping values; ``-FLT_MAX`` for an inner node without children) into the arrays,
    which must hold every leaf. Returns ``(status, record index where it stopped,
    leaves written)``.
    """
    n = buf.shape[0]
    capacity = min(origin.shape[0], size.shape[0], log_odds.shape[0])
    corner = np.empty((_STACK, 3), np.int64)
    level = np.empty(_STACK, np.int64)
    corner[0, 0] = -32768
    corner[0, 1] = -32768
    corner[0, 2] = -32768
    level[0] = 0
    top = 1
    leaves = 0
    for r in range(records):
        if top == 0 or pos + 2 > n:
            return _TRUNCATED, r, leaves
        top -= 1
        x = corner[top, 0]
        y = corner[top, 1]
        z = corner[top, 2]
        depth = level[top]
        code = np.int64(buf[pos]) | (np.int64(buf[pos + 1]) << 8)
        pos += 2
        if code == 0:
            # octomap makes it a leaf with getMaxChildLogOdds() of no children.
            if leaves == capacity:
                return _TRUNCATED, r, leaves
            origin[leaves, 0] = x
            origin[leaves, 1] = y
            origin[leaves, 2] = z
            size[leaves] = np.int64(1) << (TREE_DEPTH - depth)
            log_odds[leaves] = CHILDLESS_LOG_ODDS
            leaves += 1
            continue
        if depth == TREE_DEPTH:
            return _TOO_DEEP, r, leaves
        half = np.int64(1) << (TREE_DEPTH - 1 - depth)
        for i in range(8):
            kind = (code >> (2 * i)) & 3
            if kind == 1 or kind == 2:
                if leaves == capacity:  # never past the arrays, whatever the count said
                    return _TRUNCATED, r, leaves
                origin[leaves, 0] = x + half * (i & 1)
                origin[leaves, 1] = y + half * ((i >> 1) & 1)
                origin[leaves, 2] = z + half * ((i >> 2) & 1)
                size[leaves] = half
                log_odds[leaves] = OCCUPIED_LOG_ODDS if kind == 2 else FREE_LOG_ODDS
                leaves += 1
        # Push inner children last-first so child 0's subtree is read next.
        for i in range(7, -1, -1):
            if (code >> (2 * i)) & 3 == 3:
                if top == _STACK:
                    return _TOO_DEEP, r, leaves
                corner[top, 0] = x + half * (i & 1)
                corner[top, 1] = y + half * ((i >> 1) & 1)
                corner[top, 2] = z + half * ((i >> 2) & 1)
                level[top] = depth + 1
                top += 1
    return _OK, records, leaves


@kernel
def _fill_ot_leaves(buf, pos, step, records, origin, size, bits, color):
    """Walk ``records`` ``.ot`` node records of ``step`` bytes (data, then the child
    byte) from ``buf[pos]``, the root's.

    Writes each leaf's lower corner, size, the 32 bits of its little-endian float32
    log-odds (``bits``, viewed as float32 afterwards), and, when ``color`` has a row per
    leaf, the r, g, b bytes that follow the log-odds. Returns ``(status, record index,
    leaves)``.
    """
    n = buf.shape[0]
    capacity = min(origin.shape[0], size.shape[0], bits.shape[0])
    with_color = color.shape[0] == capacity
    corner = np.empty((_STACK, 3), np.int64)
    level = np.empty(_STACK, np.int64)
    corner[0, 0] = -32768
    corner[0, 1] = -32768
    corner[0, 2] = -32768
    level[0] = 0
    top = 1
    leaves = 0
    for r in range(records):
        if top == 0 or pos + step > n:
            return _TRUNCATED, r, leaves
        top -= 1
        x = corner[top, 0]
        y = corner[top, 1]
        z = corner[top, 2]
        depth = level[top]
        mask = np.int64(buf[pos + step - 1])
        if mask == 0:
            if leaves == capacity:  # never past the arrays, whatever the count said
                return _TRUNCATED, r, leaves
            origin[leaves, 0] = x
            origin[leaves, 1] = y
            origin[leaves, 2] = z
            size[leaves] = np.int64(1) << (TREE_DEPTH - depth)
            bits[leaves] = (np.uint32(buf[pos]) | (np.uint32(buf[pos + 1]) << 8)
                            | (np.uint32(buf[pos + 2]) << 16) | (np.uint32(buf[pos + 3]) << 24))
            if with_color and step >= 8:
                color[leaves, 0] = buf[pos + 4]
                color[leaves, 1] = buf[pos + 5]
                color[leaves, 2] = buf[pos + 6]
            leaves += 1
        elif depth == TREE_DEPTH:
            return _TOO_DEEP, r, leaves
        else:
            half = np.int64(1) << (TREE_DEPTH - 1 - depth)
            for i in range(7, -1, -1):
                if (mask >> i) & 1:
                    if top == _STACK:
                        return _TOO_DEEP, r, leaves
                    corner[top, 0] = x + half * (i & 1)
                    corner[top, 1] = y + half * ((i >> 1) & 1)
                    corner[top, 2] = z + half * ((i >> 2) & 1)
                    level[top] = depth + 1
                    top += 1
        pos += step
    return _OK, records, leaves


@kernel
def _leaf_bounds(origin, size):
    """Per axis, the lowest lower corner and the highest upper corner of the leaves."""
    low = np.full(3, 1 << 40, np.int64)  # beyond any voxel index
    high = np.full(3, -(1 << 40), np.int64)
    for leaf in range(size.shape[0]):
        for axis in range(3):
            corner = np.int64(origin[leaf, axis])
            low[axis] = min(low[axis], corner)
            high[axis] = max(high[axis], corner + size[leaf])
    return low, high


# --------------------------------------------------------------------------- reading

def read_octomap(data: bytes) -> OctoMap:
    """Decode an OctoMap file (``.bt`` with or without text header, or ``.ot``).

    The format is recognised by content. Leaves come out in depth-first order.

    Parameters
    ----------
    data : bytes
        The whole file.

    Returns
    -------
    OctoMap
        The leaves. ``.bt`` leaves carry octomap's clamping log-odds
        (:data:`OCCUPIED_LOG_ODDS`, :data:`FREE_LOG_ODDS`).

    Raises
    ------
    BadInput
        The bytes are not a well-formed OctoMap (the message says what is wrong and
        where).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise BadInput(f"data must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if data.startswith(BT_HEADER):
        header, start = _read_text_header(data, "binary (.bt)")
        tree_type = _bt_tree_type(header["id"])
        return _read_bt_stream(data, start, header["size"], header["res"], tree_type)
    if data.startswith(OT_HEADER):
        header, start = _read_text_header(data, ".ot")
        tree_type = header["id"]
        if tree_type not in OT_NODE_DATA_BYTES:
            raise BadInput(f"unknown OctoMap tree type {tree_type!r} in the .ot header "
                           f"(known: {', '.join(OT_NODE_DATA_BYTES)})", code="bad_octomap")
        return _read_ot_stream(data, start, header["size"], header["res"], tree_type)
    return _read_legacy_bt(data)


def _read_text_header(data: bytes, what: str) -> tuple[dict, int]:
    """Parse the header lines after the first, up to ``data``, like octomap's
    ``readBinaryFileHeader``/``readHeader``: ``#`` lines and unknown keywords are skipped,
    ``id``, ``size`` and ``res`` take the next word. Returns the values and the offset of
    the first node byte."""
    first_end = data.find(b"\n")
    if first_end < 0:
        raise BadInput(f"OctoMap {what} header ends after its first line", code="bad_octomap")
    pos = first_end + 1
    values: dict[str, str] = {}
    while True:
        end = data.find(b"\n", pos, pos + MAX_HEADER_BYTES)
        if end < 0 or end > MAX_HEADER_BYTES:
            raise BadInput(f"OctoMap {what} header has no 'data' line in its first "
                           f"{MAX_HEADER_BYTES} bytes", code="bad_octomap")
        words = data[pos:end].split()
        pos = end + 1
        if not words or words[0].startswith(b"#"):
            continue
        keyword = words[0].decode("latin-1")
        if keyword == "data":
            break
        if keyword in ("id", "size", "res"):
            if len(words) < 2:
                raise BadInput(f"OctoMap {what} header line {keyword!r} has no value",
                               code="bad_octomap")
            values[keyword] = words[1].decode("latin-1")
    if "id" not in values:
        raise BadInput(f"OctoMap {what} header has no 'id' (tree type)", code="bad_octomap")
    if "size" not in values:
        raise BadInput(f"OctoMap {what} header has no 'size'", code="bad_octomap")
    if "res" not in values:
        raise BadInput(f"OctoMap {what} header has no 'res'", code="bad_octomap")
    if not re.fullmatch(r"[0-9]{1,12}", values["size"]):
        raise BadInput(f"OctoMap header 'size' must be a node count, got {values['size']!r}",
                       code="bad_octomap")
    try:
        resolution = float(values["res"])
    except ValueError:
        raise BadInput(f"OctoMap header 'res' must be a number, got {values['res']!r}",
                       code="bad_octomap") from None
    return {"id": values["id"], "size": int(values["size"]), "res": resolution}, pos


def _bt_tree_type(tree_id: str) -> str:
    if tree_id == "1":  # octomap's deprecated id for OcTree
        return "OcTree"
    if tree_id not in BT_TREE_TYPES:
        raise BadInput(f"unknown OctoMap tree type {tree_id!r} in the .bt header "
                       f"(known: {', '.join(BT_TREE_TYPES)})", code="bad_octomap")
    # The binary stream holds occupancy only: every occupancy tree reads as an OcTree.
    return "OcTree"


def _read_legacy_bt(data: bytes) -> OctoMap:
    """The header-less 2010 ``.bt``: int32 tree type (3 = OcTree), float64 resolution,
    uint32 size (``readBinaryLegacyHeader``)."""
    if len(data) < 16:
        raise BadInput("not an OctoMap file: no '# Octomap OcTree' header and too short "
                       "for the 2010 binary layout", code="bad_octomap")
    tree_type, resolution, size = struct.unpack_from("<idI", data, 0)
    if tree_type != 3:
        raise BadInput("not an OctoMap file: no '# Octomap OcTree' header, and the 2010 "
                       f"binary layout's tree type is {tree_type}, not 3 (OcTree)",
                       code="bad_octomap")
    return _read_bt_stream(data, 16, size, resolution, "OcTree")


def check_resolution(resolution: object, what: str = "OctoMap resolution", code: str = "bad_octomap") -> float:
    """``resolution`` as a float, if it is a number of metres from :data:`MIN_RESOLUTION` to
    :data:`MAX_RESOLUTION`.

    ``what`` names it in the error (an OctoMap header's, or a caller's argument) and ``code``
    is the error's code.

    Raises
    ------
    BadInput
        It is not a number in that range (``code``, ``bad_octomap`` by default).
    """
    try:
        value = float(resolution)
    except (TypeError, ValueError):
        value = math.nan
    if not (MIN_RESOLUTION <= value <= MAX_RESOLUTION):
        raise BadInput(f"{what} must be from {MIN_RESOLUTION} to {MAX_RESOLUTION:g} metres, "
                       f"got {resolution!r}", code=code)
    return value


def _check_header_values(declared_size: int, resolution: float) -> None:
    check_resolution(resolution)
    if declared_size > MAX_NODES:
        raise BadInput(f"OctoMap 'size' claims {declared_size} nodes, more than the "
                       f"{MAX_NODES} this service reads", code="octomap_too_large")


@kernel
def _count_bt_records(buf, pos):
    """Count the records of the ``.bt`` node stream starting at ``buf[pos]``.

    One node (the root) is pending before any record; each record consumes one and
    announces its ``11`` children; the tree ends when none is pending. Returns
    ``(records, nodes, leaves, pending)``: ``pending > 0`` means the bytes ran out first.
    """
    n = buf.shape[0]
    pending = 1
    records = 0
    nodes = 1
    inner = 0  # records with at least one child
    while pending > 0 and pos + 2 <= n:
        code = np.int64(buf[pos]) | (np.int64(buf[pos + 1]) << 8)
        pos += 2
        records += 1
        pending -= 1
        if code != 0:
            inner += 1
            for i in range(8):
                kind = (code >> (2 * i)) & 3
                if kind != 0:
                    nodes += 1
                    if kind == 3:
                        pending += 1
    return records, nodes, nodes - inner, pending


@kernel
def _count_ot_records(buf, pos, step):
    """Count the ``step``-byte records of the ``.ot`` node stream from ``buf[pos]``.

    Returns ``(records, leaves, pending)`` as :func:`_count_bt_records` (every record is
    a node; a leaf is a record with child byte 0).
    """
    n = buf.shape[0]
    pending = 1
    records = 0
    leaves = 0
    while pending > 0 and pos + step <= n:
        mask = buf[pos + step - 1]
        pos += step
        records += 1
        pending -= 1
        if mask == 0:
            leaves += 1
        else:
            for i in range(8):
                pending += (mask >> i) & 1
    return records, leaves, pending


def _check_truncated(pending: int) -> None:
    if pending > 0:
        raise BadInput(f"OctoMap file is truncated: its node stream ends with {pending} "
                       "announced nodes still unread", code="bad_octomap")


def _check_stream(declared_size: int, nodes: int, end: int, length: int) -> None:
    if nodes != declared_size:
        raise BadInput(f"OctoMap 'size' says {declared_size} nodes but the file holds "
                       f"{nodes}", code="bad_octomap")
    if end != length:
        raise BadInput(f"OctoMap file has {length - end} bytes after its last node "
                       f"(at byte {end})", code="bad_octomap")


def _check_fill(status: int, record: int, at: int) -> None:
    if status == _TOO_DEEP:
        raise BadInput(f"OctoMap node record {record} (byte {at}) has children below "
                       f"depth {TREE_DEPTH}, the voxel level", code="bad_octomap")
    if status != _OK:  # cannot happen after a successful count; never trust it silently
        raise BadInput(f"OctoMap node stream is inconsistent at record {record} (byte {at})",
                       code="bad_octomap")


def _read_bt_stream(data: bytes, start: int, declared_size: int, resolution: float,
                    tree_type: str) -> OctoMap:
    _check_header_values(declared_size, resolution)
    if declared_size == 0:
        # octomap reads no node stream for an empty tree.
        _check_stream(0, 0, start, len(data))
        return _empty(resolution, tree_type)
    buf = np.frombuffer(data, dtype=np.uint8)
    records, nodes, leaves, pending = _count_bt_records(buf, start)
    _check_truncated(pending)
    _check_stream(declared_size, nodes, start + 2 * records, len(data))
    origin = np.empty((leaves, 3), np.int32)
    size = np.empty(leaves, np.int32)
    log_odds = np.empty(leaves, np.float32)
    status, record, _ = _fill_bt_leaves(buf, start, records, origin, size, log_odds)
    _check_fill(status, record, start + 2 * record)
    return OctoMap(float(resolution), tree_type, origin, size, log_odds)


def _read_ot_stream(data: bytes, start: int, declared_size: int, resolution: float,
                    tree_type: str) -> OctoMap:
    _check_header_values(declared_size, resolution)
    if declared_size == 0:
        _check_stream(0, 0, start, len(data))
        return _empty(resolution, tree_type)
    step = OT_NODE_DATA_BYTES[tree_type] + 1
    buf = np.frombuffer(data, dtype=np.uint8)
    records, leaves, pending = _count_ot_records(buf, start, step)
    _check_truncated(pending)
    _check_stream(declared_size, records, start + step * records, len(data))
    origin = np.empty((leaves, 3), np.int32)
    size = np.empty(leaves, np.int32)
    bits = np.empty(leaves, np.uint32)
    color = np.empty((leaves if tree_type == "ColorOcTree" else 0, 3), np.uint8)
    status, at, _ = _fill_ot_leaves(buf, start, step, records, origin, size, bits, color)
    _check_fill(status, at, start + step * at)
    log_odds = bits.view("<f4")  # the file's float32, as written (little-endian, as octomap's)
    nan = np.flatnonzero(np.isnan(log_odds))
    if nan.size:
        raise BadInput(f"OctoMap leaf {int(nan[0])} (depth-first) has a NaN log-odds",
                       code="bad_octomap")
    color = color if tree_type == "ColorOcTree" else None
    return OctoMap(float(resolution), tree_type, origin, size, log_odds, color)


def _empty(resolution: float, tree_type: str) -> OctoMap:
    return OctoMap(float(resolution), tree_type, np.zeros((0, 3), np.int32),
                   np.zeros(0, np.int32), np.zeros(0, np.float32),
                   np.zeros((0, 3), np.uint8) if tree_type == "ColorOcTree" else None)


# --------------------------------------------------------------------------- writing

def write_bt(octomap: OctoMap) -> bytes:
    """Encode the leaves as a ``.bt`` file with a text header, as octomap's ``writeBinary``.

    A ``.bt`` stores occupancy only: a leaf is written occupied when its log-odds is
    >= 0 (octomap's ``isNodeOccupied`` at 0.5), so octomap reads it back with the
    clamping log-odds :data:`OCCUPIED_LOG_ODDS` / :data:`FREE_LOG_ODDS`. The leaves are
    written as given (no pruning): octomap reads back exactly this leaf set.

    Parameters
    ----------
    octomap : OctoMap
        Leaves that are aligned cubes of 1 to 2**15 voxels inside the key range and do
        not overlap.

    Returns
    -------
    bytes
        The file.

    Raises
    ------
    BadInput
        A leaf is misaligned, outside the tree, overlaps another, or covers the whole
        tree (which ``.bt`` cannot express).
    """
    resolution = check_resolution(octomap.resolution)
    origin = np.asarray(octomap.origin, dtype=np.int64).reshape(-1, 3)
    size = np.asarray(octomap.size, dtype=np.int64).reshape(-1)
    occupied = np.asarray(octomap.log_odds, dtype=np.float32).reshape(-1) >= np.float32(0.0)
    if not origin.shape[0] == size.shape[0] == occupied.shape[0]:
        raise BadInput(f"origin, size and log_odds disagree on the number of leaves: "
                       f"{origin.shape[0]}, {size.shape[0]}, {occupied.shape[0]}")
    depth = _leaf_depth(origin, size)
    morton = _morton(origin + KEY_OFFSET)
    inner = _inner_nodes(morton, depth)

    codes = [np.zeros(prefixes.size, np.int64) for prefixes in inner]
    for k in range(TREE_DEPTH):
        # Leaf children of depth-k inner nodes, then inner children (depth k + 1).
        here = depth == k + 1
        child = morton[here] >> (3 * (TREE_DEPTH - k - 1))
        value = np.where(occupied[here], 2, 1)
        if k + 1 < TREE_DEPTH:
            child = np.concatenate([child, inner[k + 1]])
            value = np.concatenate([value, np.full(inner[k + 1].size, 3)])
        parent = np.searchsorted(inner[k], child >> 3)
        np.bitwise_or.at(codes[k], parent, value << (2 * (child & 7)))

    # The stream lists inner nodes depth first: by position, ancestors before descendants.
    full = np.concatenate([p << (3 * (TREE_DEPTH - k)) for k, p in enumerate(inner)])
    node_depth = np.concatenate([np.full(p.size, k) for k, p in enumerate(inner)])
    order = np.lexsort((node_depth, full))
    stream = np.concatenate(codes)[order]
    records = np.empty((stream.size, 2), np.uint8)
    records[:, 0] = stream & 0xFF
    records[:, 1] = stream >> 8
    nodes = stream.size + morton.size
    header = (f"{BT_HEADER.decode()}\n"
              "# (feel free to add / change comments, but leave the first line as it is!)\n#\n"
              f"id OcTree\nsize {nodes}\nres {resolution!r}\ndata\n").encode()
    return header + (records.tobytes() if nodes else b"")


def _inner_nodes(morton: np.ndarray, depth: np.ndarray) -> list[np.ndarray]:
    """Per depth k < 16, the sorted prefix codes (``morton >> 3 * (16 - k)``) of the
    inner nodes above the leaves; checks that no leaf contains another or repeats."""
    inner = []
    for k in range(TREE_DEPTH):
        prefixes = np.unique(morton[depth > k] >> (3 * (TREE_DEPTH - k)))
        leaves_here = morton[depth == k] >> (3 * (TREE_DEPTH - k))
        if leaves_here.size and np.isin(leaves_here, prefixes).any():
            raise BadInput("leaves overlap: a leaf contains another leaf")
        inner.append(prefixes)
    if np.unique(np.stack([morton, depth]), axis=1).shape[1] != morton.size:
        raise BadInput("leaves overlap: the same leaf appears twice")
    return inner


def write_ot(octomap: OctoMap) -> bytes:
    """Encode the leaves as an ``OcTree`` ``.ot`` file, as octomap's ``write``: every node
    depth first, its float32 log-odds then a byte whose bit ``i`` says child ``i``
    follows. Leaves keep their log-odds exactly; an inner node carries its children's
    maximum, as after octomap's ``updateInnerOccupancy``. Colours are not written.

    Raises
    ------
    BadInput
        A leaf is misaligned, outside the tree, or overlaps another.
    """
    resolution = check_resolution(octomap.resolution)
    origin = np.asarray(octomap.origin, dtype=np.int64).reshape(-1, 3)
    size = np.asarray(octomap.size, dtype=np.int64).reshape(-1)
    log_odds = np.asarray(octomap.log_odds, dtype=np.float32).reshape(-1)
    if size.size == 1 and size[0] == 2 ** TREE_DEPTH and (origin == -KEY_OFFSET).all():
        level, code = np.full(1, TREE_DEPTH, np.int64), np.zeros(1, np.int64)  # the root alone
    else:
        level = TREE_DEPTH - _leaf_depth(origin, size)
        code = _morton(np.ascontiguousarray(origin + KEY_OFFSET))
    order = np.argsort(code, kind="stable")
    code, level, log_odds = code[order], level[order], log_odds[order]
    if code.size > 1 and (code[1:] < code[:-1] + (np.int64(1) << (3 * level[:-1]))).any():
        raise BadInput("leaves overlap: a leaf contains another leaf or appears twice")
    nodes = _ot_nodes(code, level, log_odds, np.zeros(0, np.float32), np.zeros(0, np.uint8))
    values = np.empty(nodes, np.float32)
    masks = np.empty(nodes, np.uint8)
    _ot_nodes(code, level, log_odds, values, masks)
    records = np.empty(nodes, dtype=[("log_odds", "<f4"), ("children", "u1")])
    records["log_odds"] = values
    records["children"] = masks
    header = (f"{OT_HEADER.decode()}\n"
              "# (feel free to add / change comments, but leave the first line as it is!)\n#\n"
              f"id OcTree\nsize {nodes}\nres {resolution!r}\ndata\n").encode()
    return header + records.tobytes()


@kernel
def _ot_nodes(code, level, log_odds, values, masks):
    """The ``.ot`` node records (log-odds, child mask) of leaves sorted by Morton code,
    depth first; counts them only when ``values`` is empty. Returns the node count.

    Ancestors are opened as a leaf needs them (their record reserved, depth first) and
    closed, with their children's maximum, when a leaf lies outside them.
    """
    write = values.shape[0] > 0
    open_base = np.empty(TREE_DEPTH + 1, np.int64)
    open_level = np.empty(TREE_DEPTH + 1, np.int64)
    open_record = np.empty(TREE_DEPTH + 1, np.int64)
    open_max = np.empty(TREE_DEPTH + 1, np.float32)
    top = 0
    nodes = 0
    lowest = np.float32(-np.finfo(np.float32).max)  # getMaxChildLogOdds of no children
    for leaf in range(code.shape[0]):
        lo = code[leaf]
        # Close the open nodes this leaf lies outside of, each giving its maximum up.
        while top > 0 and (lo >> (3 * open_level[top - 1])) != (open_base[top - 1] >> (3 * open_level[top - 1])):
            top -= 1
            if write:
                values[open_record[top]] = open_max[top]
            if top > 0 and open_max[top] > open_max[top - 1]:
                open_max[top - 1] = open_max[top]
        if top == 0 and level[leaf] < TREE_DEPTH:
            open_base[0] = 0
            open_level[0] = TREE_DEPTH
            open_record[0] = nodes
            open_max[0] = lowest
            if write:
                masks[nodes] = 0
            nodes += 1
            top = 1
        # Open the inner nodes between the deepest open one and the leaf.
        while top > 0 and open_level[top - 1] - 1 > level[leaf]:
            child_level = open_level[top - 1] - 1
            if write:
                masks[open_record[top - 1]] |= np.uint8(1) << np.uint8((lo >> (3 * child_level)) & 7)
            open_base[top] = (lo >> (3 * child_level)) << (3 * child_level)
            open_level[top] = child_level
            open_record[top] = nodes
            open_max[top] = lowest
            if write:
                masks[nodes] = 0
            nodes += 1
            top += 1
        if top > 0:
            if write:
                masks[open_record[top - 1]] |= np.uint8(1) << np.uint8((lo >> (3 * level[leaf])) & 7)
            if log_odds[leaf] > open_max[top - 1]:
                open_max[top - 1] = log_odds[leaf]
        if write:
            values[nodes] = log_odds[leaf]
            masks[nodes] = 0
        nodes += 1
    while top > 0:
        top -= 1
        if write:
            values[open_record[top]] = open_max[top]
        if top > 0 and open_max[top] > open_max[top - 1]:
            open_max[top - 1] = open_max[top]
    return nodes


def max_likelihood(octomap: OctoMap, clamp_min: float = float(FREE_LOG_ODDS),
                   clamp_max: float = float(OCCUPIED_LOG_ODDS)) -> OctoMap:
    """octomap's ``toMaxLikelihood``: occupied leaves (log-odds >= 0) get ``clamp_max``,
    the others ``clamp_min`` (log-odds, float32)."""
    log_odds = np.where(octomap.log_odds >= np.float32(0.0), np.float32(clamp_max),
                        np.float32(clamp_min)).astype(np.float32)
    return OctoMap(octomap.resolution, octomap.tree_type, octomap.origin, octomap.size,
                   log_odds, octomap.color)


def _leaf_depth(origin: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Depth of each leaf from its size; checks sizes, alignment and the key range."""
    if size.size == 0:
        return np.zeros(0, np.int64)
    if ((size < 1) | (size > 2 ** 15) | (size & (size - 1) != 0)).any():
        bad = size[(size < 1) | (size > 2 ** 15) | (size & (size - 1) != 0)][0]
        raise BadInput(f"leaf size must be a power of two from 1 to 32768 voxels, got {int(bad)}")
    key = origin + KEY_OFFSET
    if ((key < 0) | (key + size[:, None] > 2 ** TREE_DEPTH)).any():
        raise BadInput("a leaf lies outside the octree's key range [-32768, 32768) voxels")
    if (key % size[:, None] != 0).any():
        raise BadInput("a leaf's lower corner is not aligned to its size")
    return TREE_DEPTH - np.log2(size).round().astype(np.int64)


@kernel
def _morton(key):
    """Interleave the 16 key bits of x, y, z (x lowest), octomap's child order: the
    Morton code of each row of ``key`` (octomap keys), so that a depth-first walk of the
    tree lists leaves by increasing code."""
    code = np.zeros(key.shape[0], np.int64)
    for row in range(key.shape[0]):
        value = np.int64(0)
        for bit in range(TREE_DEPTH):
            for axis in range(3):
                value |= ((np.int64(key[row, axis]) >> bit) & 1) << (3 * bit + axis)
        code[row] = value
    return code


def octomap_from_voxels(occupied: np.ndarray, free: np.ndarray, resolution: float,
                        corner=(0, 0, 0)) -> OctoMap:
    """Build the pruned leaf set of a voxel grid, as octomap's ``prune`` leaves it.

    Every aligned block of 2**k voxels a side (aligned in octomap's key space, k <= 15)
    whose voxels are all occupied, or all free, becomes one leaf; voxels neither occupied
    nor free are unknown (no leaf).

    Parameters
    ----------
    occupied, free : ndarray of bool, shape (nx, ny, nz)
        Which voxels are occupied and which are free; never both.
    resolution : float
        Voxel edge, metres.
    corner : sequence of 3 int
        Voxel index (x, y, z) of element ``[0, 0, 0]``.

    Returns
    -------
    OctoMap
        An ``OcTree`` with octomap's clamping log-odds.

    Raises
    ------
    BadInput
        The arrays differ in shape, are not 3-D booleans, overlap, or reach outside the
        key range; or the resolution is not a finite positive number.
    """
    occupied = np.asarray(occupied)
    free = np.asarray(free)
    if occupied.ndim != 3 or occupied.dtype != bool:
        raise BadInput(f"occupied must be a 3-D bool array, got {occupied.ndim}-D {occupied.dtype}")
    if free.shape != occupied.shape or free.dtype != bool:
        raise BadInput(f"free must be a bool array of shape {occupied.shape}, "
                       f"got {free.shape} {free.dtype}")
    if (occupied & free).any():
        raise BadInput("a voxel cannot be both occupied and free")
    resolution = float(resolution)
    if not (math.isfinite(resolution) and resolution > 0):
        raise BadInput(f"resolution must be a finite number > 0 metres, got {resolution!r}")
    lo = np.asarray(corner, dtype=np.int64).reshape(-1)
    if lo.shape != (3,):
        raise BadInput(f"corner must be 3 voxel indices, got {corner!r}")
    lo = lo + KEY_OFFSET
    if (lo < 0).any() or (lo + occupied.shape > 2 ** TREE_DEPTH).any():
        raise BadInput(f"voxels at corner {tuple(corner)} with shape {occupied.shape} reach "
                       "outside the octree's key range [-32768, 32768)")

    MIXED = 3  # a block holding leaves that are not all one leaf
    state = np.zeros(occupied.shape, np.uint8)
    state[free] = 1
    state[occupied] = 2
    origins, sizes, states = [], [], []

    def emit(mask, level, lo_level):
        index = np.argwhere(mask)
        origins.append(((index + lo_level) << level) - KEY_OFFSET)
        sizes.append(np.full(index.shape[0], 1 << level))
        states.append(state[mask])

    for level in range(TREE_DEPTH - 1):
        if state.size == 0:
            break
        pad_lo = lo % 2
        pad_hi = -(lo + state.shape) % 2
        padded = np.pad(state, list(zip(pad_lo, pad_hi)))
        nx, ny, nz = (s // 2 for s in padded.shape)
        children = padded.reshape(nx, 2, ny, 2, nz, 2).transpose(0, 2, 4, 1, 3, 5).reshape(nx, ny, nz, 8)
        first = children[..., 0]
        same = (children == first[..., None]).all(axis=-1)
        parent = np.where(same, first, MIXED).astype(np.uint8)
        # A leaf is a uniform block whose parent block is not uniform.
        leaf = (state == 1) | (state == 2)
        leaf &= np.repeat(np.repeat(np.repeat(parent == MIXED, 2, 0), 2, 1), 2, 2)[
            pad_lo[0]:pad_lo[0] + state.shape[0],
            pad_lo[1]:pad_lo[1] + state.shape[1],
            pad_lo[2]:pad_lo[2] + state.shape[2]]
        emit(leaf, level, lo)
        state = parent
        lo = (lo - pad_lo) // 2
    else:
        emit((state == 1) | (state == 2), TREE_DEPTH - 1, lo)

    origin = np.concatenate(origins).astype(np.int32) if origins else np.zeros((0, 3), np.int32)
    size = np.concatenate(sizes).astype(np.int32) if sizes else np.zeros(0, np.int32)
    leaf_state = np.concatenate(states) if states else np.zeros(0, np.uint8)
    log_odds = np.where(leaf_state == 2, OCCUPIED_LOG_ODDS, FREE_LOG_ODDS).astype(np.float32)
    return OctoMap(resolution, "OcTree", origin, size, log_odds)
