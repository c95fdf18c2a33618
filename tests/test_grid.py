"""kb.mapping.grid: layer arithmetic, the column rule on hand-made trees and real files, the table."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from kb.errors import BadInput
from kb.mapping.grid import (
    MAX_GRID_CELLS,
    OccupancyGrid,
    band_layers,
    layer_index,
    localization_map,
    navigation_map,
    project_layers,
)
from kb.mapping.octomap import FREE_LOG_ODDS, OCCUPIED_LOG_ODDS, OctoMap, octomap_from_voxels, read_octomap, write_bt
from tests.conftest import shared_file
from tests.octomap_reference import octomap_leaves, reference_map

# --------------------------------------------------------------------------- layers


@pytest.mark.parametrize(("z", "resolution", "layer"), [
    (1.6, 0.08, 20),       # 1.6 / 0.08 = 20.000000000000004
    (0.3, 0.1, 3),         # 0.3 / 0.1 = 2.9999999999999996
    (0.0, 0.05, 0),
    (0.049, 0.05, 0),
    (-0.2, 0.08, -3),      # [-0.24, -0.16)
    (-0.08, 0.08, -1),
    (-1e-12, 0.05, 0),     # within the tolerance of 0
    (2.8, 0.08, 35),
])
def test_layer_index(z, resolution, layer):
    assert layer_index(z, resolution) == layer


@pytest.mark.parametrize(("band", "resolution", "layers"), [
    ((0.05, 1.5), 0.05, (1, 29)),
    ((0.0, 1.6), 0.08, (0, 19)),      # 1.6 is the start of layer 20, not in the band
    ((0.0, 1.61), 0.08, (0, 20)),
    ((-0.32, 0.0), 0.08, (-4, -1)),
    ((0.70, 0.75), 0.05, (14, 14)),
    ((0.71, 0.72), 0.05, (14, 14)),
    ((-0.5, 0.5), 0.2, (-3, 2)),
])
def test_band_layers(band, resolution, layers):
    assert band_layers(*band, resolution) == layers


@pytest.mark.parametrize(("call", "message"), [
    (lambda: layer_index(math.nan, 0.1), "height"),
    (lambda: layer_index(math.inf, 0.1), "height"),
    (lambda: layer_index(1.0, 0.0), "resolution"),
    (lambda: band_layers(1.0, 1.0, 0.1), "min_z must be below max_z"),
    (lambda: band_layers(2.0, 1.0, 0.1), "min_z must be below max_z"),
    (lambda: band_layers(math.nan, 1.0, 0.1), "min_z"),
    (lambda: band_layers(0.0, math.inf, 0.1), "max_z"),
    (lambda: band_layers(0.0, 1e-12, 0.1), "no whole voxel layer"),
    (lambda: band_layers("low", 1.0, 0.1), "min_z"),
])
def test_layer_arguments_are_validated(call, message):
    with pytest.raises(BadInput, match=message):
        call()


# --------------------------------------------------------------------------- hand-made


def leaves(rows) -> OctoMap:
    """An OctoMap from (x, y, z, size, occupied) rows."""
    rows = np.array(rows, dtype=np.int64).reshape(-1, 5)
    return OctoMap(0.1, "OcTree", rows[:, :3], rows[:, 3],
                   np.where(rows[:, 4] == 1, OCCUPIED_LOG_ODDS, FREE_LOG_ODDS))


# Worked out on paper, resolution 0.1 m. Columns x = 0..3, rows y = 0..1.
#   occupied voxel (0, 0, 0); free voxel (1, 0, 0); free voxel (1, 0, 5) above it;
#   a pruned occupied block of 2 at (2, 0, 2) spanning layers 2..3;
#   a free voxel (3, 1, 9) high up; nothing else.
TINY = leaves([
    (0, 0, 0, 1, 1),
    (1, 0, 0, 1, 0),
    (1, 0, 5, 1, 0),
    (2, 0, 2, 2, 1),
    (3, 1, 9, 1, 0),
])
U, F, O = -1, 0, 100


@pytest.mark.parametrize(("layers", "expected"), [
    ((0, 0), [[O, F, U, U], [U, U, U, U]]),
    ((1, 1), [[U, U, U, U], [U, U, U, U]]),
    ((3, 3), [[U, U, O, O], [U, U, O, O]]),       # the block's top layer
    ((0, 2), [[O, F, O, O], [U, U, O, O]]),
    ((4, 8), [[U, F, U, U], [U, U, U, U]]),       # free above does not free (1, 1)
    ((0, 9), [[O, F, O, O], [U, U, O, O]]),       # occupied wins over free in a column
    ((9, 9), [[U, U, U, U], [U, U, U, F]]),
])
def test_column_rule_on_a_tiny_tree(layers, expected):
    grid = project_layers(TINY, *layers)
    np.testing.assert_array_equal(grid.cells, expected)
    assert grid.cells.dtype == np.int8
    assert grid.origin == (0.0, 0.0, 0.0) and grid.resolution == 0.1


def test_pruned_block_is_seen_in_every_layer_it_spans_whatever_its_centre():
    # One occupied block of 8 voxels over layers 0..7 (centre at 0.4 m): extract2dMap
    # missed it in a band that did not hold its centre.
    block = leaves([(0, 0, 0, 8, 1)])
    for layer in range(8):
        assert (localization_map(block, layer * 0.1 + 0.05).cells == O).all()
    assert (navigation_map(block, 0.0, 0.2).cells == O).all()
    assert (navigation_map(block, 0.75, 2.0).cells == O).all()
    assert (navigation_map(block, 0.8, 2.0).cells == U).all()
    assert navigation_map(block, 0.0, 0.2).cells.shape == (8, 8)


def test_free_space_only_outside_the_band_leaves_cells_unknown():
    # extract2dMap marked a cell free from free space at any height.
    free_high = leaves([(0, 0, 10, 1, 0), (1, 0, 0, 1, 0)])
    np.testing.assert_array_equal(navigation_map(free_high, 0.0, 0.5).cells, [[U, F]])


def test_negative_heights_and_origin():
    below = leaves([(-5, -3, -4, 1, 1), (-4, -3, -1, 1, 0), (-2, -2, -4, 2, 0)])
    grid = localization_map(below, -0.35)  # layer -4, [-0.4, -0.3)
    assert grid.origin == pytest.approx((-0.5, -0.3, 0.0))
    np.testing.assert_array_equal(grid.cells, [[O, U, U, U, U],
                                               [U, U, U, F, F],
                                               [U, U, U, F, F]])
    np.testing.assert_array_equal(navigation_map(below, -0.3, 0.0).cells,  # layers -3..-1
                                  [[U, F, U, U, U],
                                   [U, U, U, F, F],
                                   [U, U, U, F, F]])


@pytest.mark.parametrize("height", [1e300, -1e300, 3276.8, -3276.9])
def test_heights_beyond_the_tree_give_unknown_maps(height):
    assert (localization_map(TINY, height).cells == U).all()
    assert (navigation_map(TINY, height, height + abs(height) * 1e-3 + 1).cells == U).all()


def test_threshold_decides_occupancy():
    mixed = OctoMap(0.1, "OcTree", [[0, 0, 0], [1, 0, 0]], [1, 1], [0.0, 1.0])
    np.testing.assert_array_equal(localization_map(mixed, 0.0).cells, [[O, O]])  # >= 0.5
    np.testing.assert_array_equal(localization_map(mixed, 0.0, threshold=0.6).cells, [[F, O]])
    np.testing.assert_array_equal(localization_map(mixed, 0.0, threshold=0.8).cells, [[F, F]])


@pytest.mark.parametrize("threshold", [0.0, 1.0, -0.5, 1.5, math.nan, "high"])
def test_threshold_is_validated(threshold):
    with pytest.raises(BadInput, match="threshold"):
        localization_map(TINY, 0.0, threshold=threshold)


def test_map_arguments_are_validated():
    with pytest.raises(BadInput, match="height"):
        localization_map(TINY, math.nan)
    with pytest.raises(BadInput, match="min_z must be below max_z"):
        navigation_map(TINY, 1.0, 0.5)
    with pytest.raises(BadInput, match="first_layer"):
        project_layers(TINY, 3, 2)
    with pytest.raises(BadInput, match="first_layer"):
        project_layers(TINY, 0.5, 2)
    with pytest.raises(BadInput, match="OctoMap"):
        project_layers("a map", 0, 0)


def test_grid_extent_comes_from_all_leaves():
    far_free = leaves([(0, 0, 0, 1, 1), (9, 4, 30, 1, 0)])
    grid = localization_map(far_free, 0.0)
    assert grid.cells.shape == (5, 10)
    assert grid.counts() == {"occupied": 1, "free": 0, "unknown": 49}


def test_empty_map_is_refused():
    empty = OctoMap(0.1, "OcTree", np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    with pytest.raises(BadInput, match="no leaves"):
        localization_map(empty, 0.0)


def test_huge_extent_is_refused_before_allocating():
    far_apart = leaves([(-32768, -32768, 0, 1, 1), (32767, 32767, 0, 1, 1)])
    tracemalloc.start()
    with pytest.raises(BadInput, match=r"65536 x 65536 = 4294967296 cells"):
        localization_map(far_apart, 0.0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 1_000_000
    assert MAX_GRID_CELLS < 65536 ** 2


def test_a_few_huge_blocks_cost_nothing_like_their_area():
    # Four leaves of 4096 voxels a side: 67 M cells of area, the grid 8192 x 8192 is
    # past the cap; at half the size it is 16.7 M cells and must still be quick.
    blocks = leaves([(0, 0, 0, 2048, 1), (2048, 0, 0, 2048, 0),
                     (0, 2048, 0, 2048, 0), (2048, 2048, 0, 2048, 1)])
    grid = localization_map(blocks, 0.0)
    assert grid.counts() == {"occupied": 2 * 2048 ** 2, "free": 2 * 2048 ** 2, "unknown": 0}


# --------------------------------------------------------------------------- real files

REAL_CASES = [
    ("geb079.bt", "height", 0.3),
    ("geb079.bt", "height", -0.2),
    ("geb079.bt", "height", 1.6),
    ("geb079.bt", "band", (0.05, 1.5)),
    ("geb079.bt", "band", (-0.32, 2.8)),
    ("fr_078_tidyup.bt", "height", 0.3),
    ("fr_078_tidyup.bt", "height", -0.5),
    ("fr_078_tidyup.bt", "band", (0.05, 1.5)),
    ("velma_map.ot", "height", 0.3),
    ("velma_map.ot", "height", 0.72),
    ("velma_map.ot", "band", (0.05, 1.5)),
    ("velma_map.ot", "band", (-0.04, 0.0)),
    ("orbslam2_octomap.ot", "height", 1.0),
    ("orbslam2_octomap.ot", "band", (0.7, 1.5)),
]


@pytest.fixture(scope="module")
def decoded():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = read_octomap(shared_file(f"octomaps/{name}").read_bytes())
        return cache[name]

    return get


@pytest.mark.parametrize(("name", "kind", "where"), REAL_CASES)
def test_maps_equal_the_reference_from_octomaps_leaves(decoded, name, kind, where):
    octomap = decoded(name)
    reference = octomap_leaves(shared_file(f"octomaps/{name}"))
    res = reference.resolution
    if kind == "height":
        grid = localization_map(octomap, where)
        first = last = math.floor(where / res + 1e-9)
    else:
        grid = navigation_map(octomap, *where)
        first, last = math.floor(where[0] / res + 1e-9), math.ceil(where[1] / res - 1e-9) - 1
    cells, origin = reference_map(reference, first, last)
    np.testing.assert_array_equal(grid.cells, cells)
    assert grid.origin == pytest.approx((*origin, 0.0), abs=1e-9)
    assert grid.resolution == pytest.approx(res)
    counts = grid.counts()
    assert counts["occupied"] > 0 or kind == "band" and where[1] <= 0.0
    assert counts["unknown"] > 0


# --------------------------------------------------------------------------- the table


RESOLUTION = 0.05


def table_room() -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 m room, 2 m high, with a table: occupied and free voxels.

    Voxel indices from 0: floor at layer -1, walls on the border, four legs of 4 x 4
    voxels (0.2 m, aligned so that they prune into 4-voxel blocks) from the floor to
    0.70 m (layers 0..13) and a 1.4 x 1.4 m top at 0.70-0.75 m (layer 14). Everything
    else inside is free, so large free blocks prune too.
    """
    shape = (80, 80, 41)  # z index 0 here is layer -1
    occupied = np.zeros(shape, bool)
    occupied[:, :, 0] = True                       # floor
    occupied[[0, -1], :, :] = True                 # walls
    occupied[:, [0, -1], :] = True
    for x in (24, 48):
        for y in (24, 48):
            occupied[x:x + 4, y:y + 4, 1:15] = True  # legs, layers 0..13
    occupied[24:52, 24:52, 15] = True              # top, layer 14
    return occupied, ~occupied


@pytest.fixture(scope="module")
def table(tmp_path_factory) -> OctoMap:
    occupied, free = table_room()
    path = tmp_path_factory.mktemp("table") / "table.bt"
    path.write_bytes(write_bt(octomap_from_voxels(occupied, free, RESOLUTION, corner=(0, 0, -1))))
    return read_octomap(path.read_bytes())


def test_table_file_has_pruned_coarse_blocks(table):
    occupied = table.occupied()
    assert (table.size[occupied] >= 4).any()       # leg blocks
    assert (table.size[~occupied] >= 8).any()      # free space


def test_table_localization_map_shows_the_legs_not_the_top(table):
    grid = localization_map(table, 0.30)
    assert grid.cells.shape == (80, 80) and grid.origin == (0.0, 0.0, 0.0)
    expected = np.full((80, 80), F, np.int8)
    expected[[0, -1], :] = O
    expected[:, [0, -1]] = O
    for x in (24, 48):
        for y in (24, 48):
            expected[y:y + 4, x:x + 4] = O
    np.testing.assert_array_equal(grid.cells, expected)
    # the legs' cells come from pruned 4-voxel blocks spanning layers 4..7
    legs = (table.size == 4) & table.occupied() & (table.origin[:, 2] == 4)
    assert legs.sum() == 4


def test_table_navigation_map_shows_the_whole_top(table):
    grid = navigation_map(table, 0.05, 1.5)
    expected = np.full((80, 80), F, np.int8)
    expected[[0, -1], :] = O
    expected[:, [0, -1]] = O
    expected[24:52, 24:52] = O
    np.testing.assert_array_equal(grid.cells, expected)


def test_table_band_just_under_the_top_sees_only_legs_and_the_floor_is_no_obstacle(table):
    under = navigation_map(table, 0.0, 0.70)
    assert under.counts()["occupied"] == 4 * 16 + 4 * 79
    above = navigation_map(table, 0.75, 2.0)
    assert above.counts()["occupied"] == 4 * 79


def test_occupancy_grid_counts():
    grid = OccupancyGrid(np.array([[100, 0], [-1, -1]], np.int8), 0.1, (0.0, 0.0, 0.0))
    assert grid.counts() == {"occupied": 1, "free": 1, "unknown": 2}
    assert (grid.rows, grid.cols) == (2, 2)


@pytest.mark.parametrize(("cells", "resolution", "origin", "message"), [
    (np.zeros(3), 0.1, (0, 0, 0), "2-D"),
    (np.zeros((2, 2)), 0.0, (0, 0, 0), "resolution"),
    (np.zeros((2, 2)), 0.1, (0, 0), "origin"),
    (np.zeros((2, 2)), 0.1, (0, math.nan, 0), "origin"),
    (np.zeros((2, 2)), 0.1, None, "origin"),
])
def test_occupancy_grid_is_validated(cells, resolution, origin, message):
    with pytest.raises(BadInput, match=message):
        OccupancyGrid(cells, resolution, origin)
