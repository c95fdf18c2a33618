"""The 3D view's boxes: level-of-detail cuts worked on paper, the binary form, colours."""

from __future__ import annotations

import numpy as np
import pytest

from kb.errors import BadInput
from kb.mapping.octomap import octomap_from_voxels, read_octomap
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
