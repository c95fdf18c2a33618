"""kb.mapping.octomap: decoding against octomap's own reader, the writer, pruning, hostile files."""

from __future__ import annotations

import math
import struct
import time
import tracemalloc

import numpy as np
import pyoctomap
import pytest

from kb.errors import BadInput
from kb.mapping.octomap import (
    CHILDLESS_LOG_ODDS,
    FREE_LOG_ODDS,
    MAX_NODES,
    OCCUPIED_LOG_ODDS,
    OctoMap,
    octomap_from_voxels,
    read_octomap,
    write_bt,
)
from tests.conftest import shared_data_dir, shared_file
from tests.octomap_reference import ReferenceLeaves, octomap_leaves

# The files SOURCES.md lists, plus whatever else is in the folder when the tests run.
KNOWN_OCTOMAPS = [
    "wkentaro_test.bt",
    "simple_legacy_2010.bt",
    "velma_map.bt",
    "velma_map.ot",
    "orbslam2_octomap.ot",
    "geb079.bt",
    "fr_078_tidyup.bt",
    "fr_campus.bt",
]
_FOLDER = shared_data_dir() / "octomaps"
SHARED_OCTOMAPS = sorted(set(KNOWN_OCTOMAPS) | (
    {path.name for path in _FOLDER.iterdir() if path.suffix in (".bt", ".ot")}
    if _FOLDER.is_dir() else set()))


def sorted_leaves(octomap: OctoMap) -> ReferenceLeaves:
    return ReferenceLeaves(octomap.resolution, octomap.origin.astype(np.int64),
                           octomap.size.astype(np.int64), octomap.log_odds,
                           octomap.color).sorted()


def assert_same_leaves(ours: OctoMap, reference: ReferenceLeaves) -> None:
    mine, theirs = sorted_leaves(ours), reference.sorted()
    assert ours.resolution == pytest.approx(reference.resolution, rel=1e-6)
    assert mine.corner.shape == theirs.corner.shape
    np.testing.assert_array_equal(mine.corner, theirs.corner)
    np.testing.assert_array_equal(mine.size, theirs.size)
    np.testing.assert_array_equal(mine.log_odds, theirs.log_odds)
    if theirs.color is not None:
        np.testing.assert_array_equal(mine.color, theirs.color)


# --------------------------------------------------------------------------- real files

@pytest.mark.parametrize("name", SHARED_OCTOMAPS)
def test_leaves_equal_octomaps_own(name):
    path = shared_file(f"octomaps/{name}")
    ours = read_octomap(path.read_bytes())
    assert_same_leaves(ours, octomap_leaves(path))
    assert ours.leaf_count > 0
    assert (ours.color is not None) == (name == "orbslam2_octomap.ot")


def test_tree_types_and_header_values():
    assert read_octomap(shared_file("octomaps/orbslam2_octomap.ot").read_bytes()).tree_type == "ColorOcTree"
    geb079 = read_octomap(shared_file("octomaps/geb079.bt").read_bytes())
    assert (geb079.tree_type, geb079.resolution, geb079.leaf_count) == ("OcTree", 0.08, 428144)
    legacy = read_octomap(shared_file("octomaps/simple_legacy_2010.bt").read_bytes())
    assert (legacy.tree_type, legacy.resolution) == ("OcTree", 0.1)


def test_a_bt_that_says_coloroctree_loads_as_an_octree():
    data = shared_file("octomaps/geb079.bt").read_bytes()
    colour = data.replace(b"\nid OcTree\n", b"\nid ColorOcTree\n", 1)
    assert colour != data
    ours = read_octomap(colour)
    assert ours.tree_type == "OcTree" and ours.color is None
    np.testing.assert_array_equal(ours.origin, read_octomap(data).origin)


def test_bt_leaves_carry_octomaps_clamping_log_odds():
    ours = read_octomap(shared_file("octomaps/geb079.bt").read_bytes())
    assert set(np.unique(ours.log_odds)) == {OCCUPIED_LOG_ODDS, FREE_LOG_ODDS}
    tree = pyoctomap.OcTree(0.1)
    assert OCCUPIED_LOG_ODDS == np.float32(tree.getClampingThresMaxLog())
    assert FREE_LOG_ODDS == np.float32(tree.getClampingThresMinLog())


def test_extent_and_occupancy_helpers():
    ours = read_octomap(shared_file("octomaps/geb079.bt").read_bytes())
    low, high = ours.extent()
    np.testing.assert_allclose(low, [-8.0, -7.52, -0.32])
    np.testing.assert_allclose(high, [30.96, 7.44, 2.8])
    assert ours.occupied().sum() == 143729
    assert ours.occupied(0.99).sum() == 0  # .bt leaves are at most 0.971
    with pytest.raises(BadInput, match="threshold"):
        ours.occupied(1.0)


# --------------------------------------------------------------------------- hand-made files

def bt_file(stream: bytes, size: int, res: str = "0.1", tree_id: str = "OcTree") -> bytes:
    return (b"# Octomap OcTree binary file\n# hand-made\nid " + tree_id.encode()
            + b"\nsize " + str(size).encode() + b"\nres " + res.encode() + b"\ndata\n" + stream)


def ot_file(stream: bytes, size: int, tree_id: str = "OcTree", res: str = "0.1") -> bytes:
    return (b"# Octomap OcTree file\nid " + tree_id.encode() + b"\nsize " + str(size).encode()
            + b"\nres " + res.encode() + b"\ndata\n" + stream)


# Root with child 0 an occupied leaf (bits 10) and child 7 a free leaf (bits 01 at
# pair 3 of the second byte): two half-tree leaves of 32768 voxels a side.
TWO_LEAVES = b"\x02\x40"


def test_hand_made_two_leaf_bt(tmp_path):
    data = bt_file(TWO_LEAVES, 3)
    ours = read_octomap(data)
    np.testing.assert_array_equal(ours.origin, [[-32768, -32768, -32768], [0, 0, 0]])
    np.testing.assert_array_equal(ours.size, [32768, 32768])
    np.testing.assert_array_equal(ours.occupied(), [True, False])
    (tmp_path / "two.bt").write_bytes(data)
    assert_same_leaves(ours, octomap_leaves(tmp_path / "two.bt"))


def test_hand_made_deep_bt_places_child_bits_on_x_y_z():
    # Root: child 6 (x low, y high, z high) is inner (11 at pair 2 of byte 2); its record
    # has child 1 (x high) occupied. Depth-2 leaf of 16384 voxels.
    ours = read_octomap(bt_file(b"\x00\x30" + b"\x08\x00", 3))
    np.testing.assert_array_equal(ours.origin, [[-32768 + 16384, 0, 0]])
    np.testing.assert_array_equal(ours.size, [16384])


def test_inner_node_without_children_is_a_free_leaf_as_in_octomap(tmp_path):
    # Child 0 announced as inner (11) but its record is empty: octomap keeps it as a
    # leaf with getMaxChildLogOdds() of no children, -FLT_MAX.
    data = bt_file(b"\x03\x00" + b"\x00\x00", 2)
    ours = read_octomap(data)
    np.testing.assert_array_equal(ours.size, [32768])
    assert ours.log_odds[0] == CHILDLESS_LOG_ODDS and not ours.occupied()[0]
    (tmp_path / "childless.bt").write_bytes(data)
    assert_same_leaves(ours, octomap_leaves(tmp_path / "childless.bt"))


def test_hand_made_ot_with_colour_and_stamps(tmp_path):
    # Root (log-odds 0.5, children 0 and 3), child 0 leaf 2.0, child 3 leaf -1.25.
    def node(value, extra, mask):
        return struct.pack("<f", value) + extra + bytes([mask])

    plain = node(0.5, b"", 0b1001) + node(2.0, b"", 0) + node(-1.25, b"", 0)
    ours = read_octomap(ot_file(plain, 3))
    np.testing.assert_array_equal(ours.origin, [[-32768, -32768, -32768], [0, 0, -32768]])
    np.testing.assert_array_equal(ours.log_odds, [2.0, -1.25])
    (tmp_path / "plain.ot").write_bytes(ot_file(plain, 3))
    assert_same_leaves(ours, octomap_leaves(tmp_path / "plain.ot"))

    colour = (node(0.5, b"\1\2\3", 0b1001) + node(2.0, b"\10\20\30", 0)
              + node(-1.25, b"\377\0\177", 0))
    ours = read_octomap(ot_file(colour, 3, "ColorOcTree"))
    np.testing.assert_array_equal(ours.color, [[8, 16, 24], [255, 0, 127]])

    stamped = (node(0.5, b"\0\0\0\0", 0b1001) + node(2.0, b"\1\0\0\0", 0)
               + node(-1.25, b"\2\0\0\0", 0))
    ours = read_octomap(ot_file(stamped, 3, "OcTreeStamped"))
    assert ours.tree_type == "OcTreeStamped"
    np.testing.assert_array_equal(ours.log_odds, [2.0, -1.25])


def test_empty_tree():
    empty = read_octomap(bt_file(b"", 0))
    assert empty.leaf_count == 0
    with pytest.raises(BadInput, match="no leaves"):
        empty.extent()


# --------------------------------------------------------------------------- writer

def test_written_bt_reads_back_in_octomap_and_here(tmp_path):
    original = read_octomap(shared_file("octomaps/geb079.bt").read_bytes())
    data = write_bt(original)
    assert_same_leaves(read_octomap(data), octomap_leaves(shared_file("octomaps/geb079.bt")))
    (tmp_path / "copy.bt").write_bytes(data)
    assert_same_leaves(original, octomap_leaves(tmp_path / "copy.bt"))


def test_written_ot_leaves_become_occupancy_only():
    velma = read_octomap(shared_file("octomaps/velma_map.ot").read_bytes())
    again = read_octomap(write_bt(velma))
    np.testing.assert_array_equal(sorted_leaves(again).corner, sorted_leaves(velma).corner)
    np.testing.assert_array_equal(again.occupied()[np.lexsort(again.origin.T[::-1])],
                                  velma.occupied()[np.lexsort(velma.origin.T[::-1])])


def test_writer_rejects_overlapping_and_misaligned_leaves():
    def leaves(origin, size):
        return OctoMap(0.1, "OcTree", np.array(origin), np.array(size),
                       np.full(len(size), OCCUPIED_LOG_ODDS))

    with pytest.raises(BadInput, match="overlap"):
        write_bt(leaves([[0, 0, 0], [0, 0, 0]], [2, 1]))
    with pytest.raises(BadInput, match="twice"):
        write_bt(leaves([[0, 0, 0], [0, 0, 0]], [1, 1]))
    with pytest.raises(BadInput, match="aligned"):
        write_bt(leaves([[1, 0, 0]], [2]))
    with pytest.raises(BadInput, match="power of two"):
        write_bt(leaves([[0, 0, 0]], [3]))
    with pytest.raises(BadInput, match="outside"):
        write_bt(leaves([[32767, 0, 0]], [2]))


# --------------------------------------------------------------------------- pruning

def test_uniform_aligned_block_becomes_one_coarse_leaf():
    full = np.ones((4, 4, 4), bool)
    ours = octomap_from_voxels(full, ~full, 0.05, corner=(-4, 0, 8))
    np.testing.assert_array_equal(ours.origin, [[-4, 0, 8]])
    np.testing.assert_array_equal(ours.size, [4])
    assert ours.occupied().all()


def test_misaligned_block_splits_along_key_boundaries(tmp_path):
    # x from 1 to 4: planes x=1 and x=4 stay voxels (2 x 16), x=2..3 pairs up into
    # 2 x 2 x 2 blocks (y, z pairs: 4 blocks): 36 leaves, worked out on paper.
    full = np.ones((4, 4, 4), bool)
    ours = octomap_from_voxels(full, ~full, 0.1, corner=(1, 0, 0))
    assert ours.leaf_count == 36
    assert (np.sort(ours.size) == [1] * 32 + [2] * 4).all()
    (tmp_path / "split.bt").write_bytes(write_bt(ours))
    assert_same_leaves(ours, octomap_leaves(tmp_path / "split.bt"))


def test_one_different_voxel_keeps_its_block_apart():
    occupied = np.ones((2, 2, 2), bool)
    occupied[1, 1, 1] = False
    free = ~occupied
    ours = octomap_from_voxels(occupied, free, 0.1)
    assert ours.leaf_count == 8 and (ours.size == 1).all()
    assert ours.occupied().sum() == 7


def test_free_space_prunes_to_large_blocks_and_unknown_stays_empty(tmp_path):
    free = np.zeros((64, 64, 32), bool)
    free[:, :, :16] = True
    ours = octomap_from_voxels(np.zeros_like(free), free, 0.1, corner=(-32, -32, 0))
    assert ours.leaf_count == 16 and (ours.size == 16).all()
    assert not ours.occupied().any()
    (tmp_path / "free.bt").write_bytes(write_bt(ours))
    assert_same_leaves(ours, octomap_leaves(tmp_path / "free.bt"))


def test_voxels_are_validated():
    block = np.ones((2, 2, 2), bool)
    with pytest.raises(BadInput, match="both occupied and free"):
        octomap_from_voxels(block, block, 0.1)
    with pytest.raises(BadInput, match="shape"):
        octomap_from_voxels(block, np.ones((2, 2, 3), bool), 0.1)
    with pytest.raises(BadInput, match="resolution"):
        octomap_from_voxels(block, ~block, 0.0)
    with pytest.raises(BadInput, match="key range"):
        octomap_from_voxels(block, ~block, 0.1, corner=(32767, 0, 0))


# --------------------------------------------------------------------------- hostile input

@pytest.fixture(scope="module")
def geb079() -> bytes:
    return shared_file("octomaps/geb079.bt").read_bytes()


def header_replaced(data: bytes, old: bytes, new: bytes) -> bytes:
    assert old in data[:300]
    return data.replace(old, new, 1)


@pytest.mark.parametrize("cut", [0.5, 0.99, 0.0001])
def test_truncated_file(geb079, cut):
    header_end = geb079.index(b"data\n") + 5
    end = header_end + max(1, int((len(geb079) - header_end) * cut))
    with pytest.raises(BadInput, match="truncated"):
        read_octomap(geb079[:end])


def test_truncated_ot():
    data = shared_file("octomaps/velma_map.ot").read_bytes()
    with pytest.raises(BadInput, match="truncated"):
        read_octomap(data[:-3])


@pytest.mark.parametrize("tail", [b"\0", b"\n", b"extra bytes"])
def test_trailing_bytes(geb079, tail):
    with pytest.raises(BadInput, match="bytes after its last node"):
        read_octomap(geb079 + tail)


@pytest.mark.parametrize("size", [b"532565", b"532567", b"1"])
def test_size_disagreeing_with_the_nodes(geb079, size):
    with pytest.raises(BadInput, match="532566|more nodes"):
        read_octomap(header_replaced(geb079, b"size 532566", b"size " + size))


def test_size_of_an_ot_is_checked_too():
    data = shared_file("octomaps/velma_map.ot").read_bytes()
    with pytest.raises(BadInput, match="size"):
        read_octomap(header_replaced(data, b"size 103937", b"size 103936"))


@pytest.mark.parametrize("res", [b"0", b"-0.08", b"nan", b"inf", b"-inf", b"1e-300", b"0.0009",
                                 b"100.5", b"1e300"])
def test_bad_resolution(geb079, res):
    with pytest.raises(BadInput, match="resolution must be from 0.001 to 100 metres"):
        read_octomap(header_replaced(geb079, b"res 0.08", b"res " + res))


def test_resolution_that_is_no_number(geb079):
    with pytest.raises(BadInput, match="res"):
        read_octomap(header_replaced(geb079, b"res 0.08", b"res abc"))


@pytest.mark.parametrize("res", [b"0.001", b"100"])
def test_resolutions_at_the_bounds_are_read(geb079, res):
    assert read_octomap(header_replaced(geb079, b"res 0.08", b"res " + res)).resolution == float(res)


def test_bad_legacy_resolution():
    data = shared_file("octomaps/simple_legacy_2010.bt").read_bytes()
    for res in (0.0, -1.0, math.nan, math.inf, 1e-300, 1e300):
        with pytest.raises(BadInput, match="resolution"):
            read_octomap(data[:4] + struct.pack("<d", res) + data[12:])


@pytest.mark.parametrize("origin, size", [([32767, 0, 0], 2), ([-32769, 0, 0], 1), ([0, 40000, 0], 1),
                                          ([0, 0, 0], 0)])
def test_every_leaf_lies_within_the_key_range(origin, size):
    with pytest.raises(BadInput, match="outside the octree's key range"):
        OctoMap(0.1, "OcTree", np.array([[0, 0, 0], origin]), np.array([1, size]),
                np.full(2, OCCUPIED_LOG_ODDS))


@pytest.mark.parametrize("tree_id", [b"CountingOcTree", b"OcTreeFoo", b"ColorOcTree2"])
def test_unknown_tree_type(geb079, tree_id):
    with pytest.raises(BadInput, match="unknown OctoMap tree type"):
        read_octomap(header_replaced(geb079, b"id OcTree", b"id " + tree_id))
    with pytest.raises(BadInput, match="unknown OctoMap tree type"):
        read_octomap(ot_file(b"", 0, tree_id.decode()))


def test_legacy_layout_with_another_tree_type():
    data = shared_file("octomaps/simple_legacy_2010.bt").read_bytes()
    with pytest.raises(BadInput, match="not 3"):
        read_octomap(struct.pack("<i", 4) + data[4:])


def test_billion_node_size_fails_fast_in_little_memory(geb079):
    hostile = header_replaced(geb079, b"size 532566", b"size 1000000000")
    tracemalloc.start()
    started = time.perf_counter()
    with pytest.raises(BadInput, match=f"more than the {MAX_NODES}"):
        read_octomap(hostile)
    elapsed = time.perf_counter() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 1.0 and peak < 10_000_000


def test_size_under_the_cap_but_far_above_the_stream_allocates_nothing_big(geb079):
    hostile = header_replaced(geb079, b"size 532566", f"size {MAX_NODES}".encode())
    tracemalloc.start()
    with pytest.raises(BadInput, match="532566"):
        read_octomap(hostile)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 3 * len(geb079)


def test_nodes_below_the_voxel_level():
    # 16 levels of "child 0 is inner", then a record with an occupied child: depth 17.
    stream = b"\x03\x00" * 16 + b"\x02\x00"
    with pytest.raises(BadInput, match="below depth 16"):
        read_octomap(bt_file(stream, 18))
    ot_stream = (struct.pack("<f", 0.0) + b"\x01") * 17 + struct.pack("<f", 0.0) + b"\x00"
    with pytest.raises(BadInput, match="below depth 16"):
        read_octomap(ot_file(ot_stream, 18))


def test_nan_log_odds_in_ot():
    stream = struct.pack("<f", 0.0) + b"\x01" + struct.pack("<f", math.nan) + b"\x00"
    with pytest.raises(BadInput, match="NaN"):
        read_octomap(ot_file(stream, 2))


@pytest.mark.parametrize("data", [
    b"",
    b"hello, world",
    b"# Octomap OcTree binary file",  # no newline, no header
    b"# Octomap OcTree binary file\nid OcTree\nsize 3\nres 0.1\n",  # no data line
    b"# Octomap OcTree binary file\nid OcTree\nres 0.1\ndata\n\x02\x40",  # no size
    b"# Octomap OcTree binary file\nsize 3\nres 0.1\ndata\n\x02\x40",  # no id
    b"# Octomap OcTree binary file\nid OcTree\nsize 3\ndata\n\x02\x40",  # no res
    b"# Octomap OcTree binary file\nid OcTree\nsize -3\nres 0.1\ndata\n\x02\x40",
    b"# Octomap OcTree binary file\nid\nsize 3\nres 0.1\ndata\n\x02\x40",
    b"# Octomap OcTree binary file\n" + b"# comment\n" * 10000,
])
def test_not_an_octomap(data):
    with pytest.raises(BadInput):
        read_octomap(data)


def test_header_comments_and_unknown_keywords_are_skipped_as_octomap_does():
    data = (b"# Octomap OcTree binary file\n# a comment\nid OcTree\nflavour vanilla\n"
            b"size 3\nres 0.1\ndata\n" + TWO_LEAVES)
    assert read_octomap(data).leaf_count == 2
