"""The 3D view's boxes: level-of-detail cuts worked on paper, the binary form, colours."""

from __future__ import annotations

import numpy as np
import pytest

from kb.errors import BadInput
from kb.mapping.octomap import OctoMap, octomap_from_voxels, read_octomap
from kb.mapping.voxels import decode_voxels, encode_voxels, voxel_cut
from tests.conftest import shared_file


def block_tree():
    """A 4×4×4 voxel cube at 0.5 m: an occupied 2×2×2 block at the corner, one occupied
    voxel at (3, 3, 3), every other voxel free."""
    occupied = np.zeros((4, 4, 4), bool)
    occupied[:2, :2, :2] = True
    occupied[3, 3, 3] = True
    return octomap_from_voxels(occupied, ~occupied, 0.5)


def test_the_finest_cut_is_every_occupied_leaf_as_itself():
    cut = voxel_cut(block_tree(), 100)
    assert cut.depth == 16 and cut.occupied == 2
    boxes = sorted(map(tuple, cut.boxes.tolist()))
    assert boxes == [(0.5, 0.5, 0.5, 1.0), (1.75, 1.75, 1.75, 0.5)]  # centre x, y, z, edge


def test_a_small_budget_draws_deeper_leaves_as_their_occupied_ancestor():
    cut = voxel_cut(block_tree(), 1)
    # At depth 14 the whole 4×4×4 cube is one box, occupied because leaves below are.
    assert cut.depth == 14 and cut.occupied == 1
    assert cut.boxes.tolist() == [[1.0, 1.0, 1.0, 2.0]]


def test_free_boxes_are_sent_only_when_asked_and_never_where_a_box_is_occupied():
    assert voxel_cut(block_tree(), 100).boxes.shape[0] == 2
    cut = voxel_cut(block_tree(), 1, free=True)
    assert cut.boxes.shape[0] == 1  # the one box of the cut is occupied
    cut = voxel_cut(block_tree(), 100, free=True)
    assert cut.occupied == 2 and cut.boxes.shape[0] > 2
    assert (cut.boxes[2:, 3] >= 0.5).all()


def test_the_binary_form_reads_back():
    cut = voxel_cut(block_tree(), 100, free=True)
    data = encode_voxels(cut)
    assert data[:4] == b"RVX1" and len(data) == 48 + 16 * cut.boxes.shape[0]
    back = decode_voxels(data)
    assert back["occupied"] == 2 and back["free"] == cut.boxes.shape[0] - 2
    np.testing.assert_array_equal(back["boxes"], cut.boxes)
    assert back["low"] == [0.0, 0.0, 0.0] and back["high"] == [2.0, 2.0, 2.0] and back["color"] is None


def test_a_color_octree_keeps_its_colours():
    octomap = read_octomap(shared_file("octomaps/orbslam2_octomap.ot").read_bytes())
    cut = voxel_cut(octomap, 5000)
    assert cut.color is not None and cut.color.shape == (cut.occupied, 3)
    back = decode_voxels(encode_voxels(cut))
    np.testing.assert_array_equal(back["color"], cut.color)
    assert len(np.unique(back["color"], axis=0)) > 100


@pytest.mark.parametrize("budget", [0, -1, 10**9])
def test_a_budget_out_of_range_is_refused(budget):
    with pytest.raises(BadInput):
        voxel_cut(block_tree(), budget)


def numpy_cut(octomap, max_boxes, threshold=0.5):
    """The cut as first written, in numpy (np.diff over prefixes per depth): the
    reference the one-pass kernels must equal."""
    from kb.mapping.octomap import KEY_OFFSET, TREE_DEPTH
    from kb.mapping.scans import morton_codes, morton_keys

    index = np.flatnonzero(octomap.occupied(threshold))
    codes = morton_codes(octomap.origin[index].astype(np.int64) + KEY_OFFSET)
    depth = TREE_DEPTH - np.log2(octomap.size[index]).astype(np.int64)
    order = np.argsort(codes, kind="stable")
    codes, depth = codes[order], depth[order]
    chosen = 1
    for cut in range(TREE_DEPTH, 0, -1):
        deep = depth > cut
        prefixes = codes[deep] >> (3 * (TREE_DEPTH - cut))
        distinct = int(np.count_nonzero(np.diff(prefixes))) + 1 if prefixes.size else 0
        if int((~deep).sum()) + distinct <= max_boxes:
            chosen = cut
            break
    level = np.minimum(depth, chosen)
    start = (codes >> (3 * (TREE_DEPTH - level))) << (3 * (TREE_DEPTH - level))
    keep = np.ones(start.shape[0], bool)
    keep[1:] = (start[1:] != start[:-1]) | (level[1:] != level[:-1])
    start, level = start[keep], level[keep]
    edge = (np.int64(1) << (TREE_DEPTH - level)).astype(np.float64)
    centre = (morton_keys(start) + edge[:, None] / 2 - KEY_OFFSET) * octomap.resolution
    return chosen, np.column_stack([centre, edge * octomap.resolution]).astype(np.float32)


@pytest.mark.parametrize("name, budgets", [
    ("geb079.bt", (1, 50, 2_000, 4_000_000)),
    ("fr_078_tidyup.bt", (10, 30_000, 4_000_000)),
    ("orbslam2_octomap.ot", (100, 5_000)),
])
def test_the_one_pass_cut_equals_the_per_depth_numpy_cut_on_real_maps(name, budgets):
    octomap = read_octomap(shared_file(f"octomaps/{name}").read_bytes())
    for budget in budgets:
        depth, boxes = numpy_cut(octomap, budget)
        cut = voxel_cut(octomap, budget)
        assert cut.depth == depth and cut.occupied == boxes.shape[0]
        np.testing.assert_array_equal(cut.boxes, boxes)


def test_leaves_out_of_code_order_are_sorted_before_the_cut():
    octomap = read_octomap(shared_file("octomaps/geb079.bt").read_bytes())
    reverse = slice(None, None, -1)
    shuffled = OctoMap(octomap.resolution, octomap.tree_type, octomap.origin[reverse],
                       octomap.size[reverse], octomap.log_odds[reverse])
    for budget in (100, 4_000_000):
        np.testing.assert_array_equal(voxel_cut(shuffled, budget).boxes,
                                      voxel_cut(octomap, budget).boxes)
        assert voxel_cut(shuffled, budget).depth == numpy_cut(octomap, budget)[0]
