"""Fusing OctoMap updates: octomap's own updateNode / updateInnerOccupancy / prune
(through pyoctomap, tests/octomap_reference.py) is the reference, leaf for leaf."""

from __future__ import annotations

import numpy as np
import pytest

from kb.errors import BadInput
from kb.mapping.fusion import fuse_log_odds, fuse_octomaps
from kb.mapping.octomap import OctoMap, read_octomap, write_ot
from tests.conftest import shared_file
from tests.octomap_reference import assert_same_leaves, reference_fusion


def _empty(resolution: float) -> OctoMap:
    return OctoMap(resolution, "OcTree", np.zeros((0, 3)), np.zeros(0), np.zeros(0))


@pytest.fixture(scope="module")
def tidyup():
    path = shared_file("octomaps/fr_078_tidyup.bt")
    return path, read_octomap(path.read_bytes())


# Split parts of fr_078_tidyup fused back into an empty tree and into the original, over
# HTTP: tests/test_changing_world_e2e.py.


def test_a_shifted_copy_fused_equals_octomaps_fusion(tidyup):
    path, octomap = tidyup
    # A shift by 32 voxels keeps every leaf (at most 32 voxels wide) aligned.
    shifted = OctoMap(octomap.resolution, "OcTree", octomap.origin + [32, -32, 32],
                      octomap.size, octomap.log_odds)
    result = fuse_octomaps(octomap, shifted)
    assert_same_leaves(result.octomap, reference_fusion(
        octomap.resolution, [(shifted.origin, shifted.size, shifted.log_odds)], start=path).sorted())
    assert result.changed_voxels > 0


def test_log_odds_of_an_ot_map_are_added_and_clamped_like_octomap():
    # Arbitrary float32 updates (not octomap's clamping values) on velma's .ot map:
    # additions that round, ones that clamp at either bound, and ones that stop early.
    path = shared_file("octomaps/velma_map.ot")
    octomap = read_octomap(path.read_bytes())
    rng = np.random.default_rng(7)
    pick = rng.choice(octomap.leaf_count, 3000, replace=False)
    updates = rng.choice(np.float32([-2.5, -0.85, -0.4, 0.0, 0.3, 0.85, 1.7]), pick.size)
    part = (octomap.origin[pick] + [0, 0, 64], octomap.size[pick], updates)
    ours = fuse_log_odds(octomap, *part).octomap
    assert_same_leaves(ours, reference_fusion(octomap.resolution, [part], start=path).sorted())


def test_fused_tree_round_trips_through_ot():
    octomap = read_octomap(shared_file("octomaps/velma_map.ot").read_bytes())
    fused = fuse_log_odds(octomap, [[0, 0, 0], [1, 0, 0]], [1, 1], [0.25, -0.125]).octomap
    back = read_octomap(write_ot(fused))
    np.testing.assert_array_equal(back.log_odds, fused.log_odds)
    np.testing.assert_array_equal(back.origin, fused.origin)


def test_ot_writer_gives_octomaps_own_bytes():
    data = shared_file("octomaps/velma_map.ot").read_bytes()
    assert write_ot(read_octomap(data)) == data


@pytest.mark.parametrize("origin, size, log_odds, message", [
    ([[0, 0, 0]], [3], [1.0], "power-of-two"),
    ([[1, 0, 0]], [2], [1.0], "aligned"),
    ([[32768, 0, 0]], [1], [1.0], "key range"),
    ([[0, 0, 0], [0, 0, 0]], [1, 1], [1.0, 1.0], "overlap"),
    ([[0, 0, 0], [1, 1, 1]], [2, 1], [1.0, 1.0], "overlap"),
    ([[0, 0, 0]], [1], [float("nan")], "NaN"),
    ([[0, 0, 0]], [1, 1], [1.0], "agree"),
])
def test_bad_updates_are_refused(origin, size, log_odds, message):
    with pytest.raises(BadInput, match=message):
        fuse_log_odds(_empty(0.1), origin, size, log_odds)


def test_a_different_resolution_is_refused():
    with pytest.raises(BadInput, match="resolution") as error:
        fuse_octomaps(_empty(0.1), _empty(0.05))
    assert error.value.code == "resolution_mismatch"


def test_eight_equal_voxels_become_one_leaf_and_a_ninth_value_splits_them():
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)])
    merged = fuse_log_odds(_empty(0.1), corners, None, np.full(8, 0.5)).octomap
    assert merged.leaf_count == 1 and merged.size[0] == 2 and merged.log_odds[0] == np.float32(0.5)
    split = fuse_log_odds(merged, [[1, 1, 1]], None, [0.25])
    assert split.octomap.leaf_count == 8 and split.changed_voxels == 1
    assert sorted(split.octomap.log_odds.tolist()) == [0.5] * 7 + [0.75]
