"""Transforms, the base laser rules and the bounding box on hand-made robots."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kb.errors import BadInput
from kb.robot.kinematics import bounding_box, choose_base_laser, joint_positions, laser_candidates, link_pose
from kb.robot.model import rpy_matrix
from kb.robot.urdf import read_urdf
from tests.robot_fixtures import MOBILE, ROTATED, box, urdf


def test_rpy_is_rz_ry_rx():
    roll, pitch, yaw = 0.3, -0.7, 1.1
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    assert np.allclose(rpy_matrix(roll, pitch, yaw), rz @ ry @ rx)
    assert not np.allclose(rz @ ry @ rx, rx @ ry @ rz)


def test_rotated_joint_laser_pose_matches_the_paper():
    model = read_urdf(ROTATED)
    pose = link_pose(model, "laser", {})
    # Worked out by hand (tests/robot_fixtures.py): x -> (0, 0, -1), so 1.0 - 0.5.
    assert np.allclose(pose[:3, 3], [0.0, 0.0, 0.5])
    assert np.allclose(pose[:3, :3], [[0, 1, 0], [0, 0, -1], [-1, 0, 0]], atol=1e-12)
    assert choose_base_laser(model, {}).height == pytest.approx(0.5)


@pytest.mark.parametrize("kind, axis, q, expected", [
    ("revolute", "0 0 1", math.pi / 2, [0.0, 0.5, 1.0]),   # x offset turned to y
    ("revolute", "0 1 0", -math.pi / 2, [0.0, 0.0, 1.5]),  # x turned up to z
    ("continuous", "0 0 1", math.pi, [-0.5, 0.0, 1.0]),
    ("prismatic", "0 0 1", 0.25, [0.5, 0.0, 1.25]),
    ("prismatic", "1 0 0", 0.25, [0.75, 0.0, 1.0]),
])
def test_joint_motion(kind, axis, q, expected):
    model = read_urdf(urdf(["base", "arm", "tip"], [
        {"name": "j", "type": kind, "parent": "base", "child": "arm", "xyz": "0 0 1", "axis": axis,
         "limit": (-4, 4)},
        {"name": "tip_joint", "parent": "arm", "child": "tip", "xyz": "0.5 0 0"}]))
    assert np.allclose(link_pose(model, "tip", joint_positions(model, {"j": q}))[:3, 3], expected)


def test_bounding_box_follows_the_prismatic_joint():
    model = read_urdf(MOBILE)
    low_box = bounding_box(model, joint_positions(model, {}))
    assert low_box.minimum == pytest.approx((-0.2, -0.2, 0.0))
    assert low_box.maximum == pytest.approx((0.2, 0.2, 1.05))
    raised = bounding_box(model, joint_positions(model, {"mast_joint": 0.3}))
    assert raised.maximum[2] == pytest.approx(1.35)
    assert choose_base_laser(model, joint_positions(model, {"mast_joint": 0.3})).height == pytest.approx(0.25)


@pytest.mark.parametrize("positions, code", [
    ({"mast_joint": 0.6}, "joint_out_of_limits"),
    ({"mast_joint": -0.1}, "joint_out_of_limits"),
    ({"no_such_joint": 0.1}, "unknown_joint"),
    ({"base_joint": 0.1}, "bad_joint_position"),
    ({"mast_joint": float("nan")}, "bad_joint_position"),
    ({"mast_joint": "high"}, "bad_joint_position"),
])
def test_bad_joint_positions(positions, code):
    model = read_urdf(MOBILE)
    with pytest.raises(BadInput) as error:
        joint_positions(model, positions)
    assert error.value.code == code


def _robot(*lasers, extra_links=(), extra_joints=()):
    links = ["base_footprint", ("base_link", box())] + [name for name, *_ in lasers] + list(extra_links)
    joints = [{"name": "base_joint", "parent": "base_footprint", "child": "base_link", "xyz": "0 0 0.1"}]
    for name, z, *rest in lasers:
        joint = {"name": name + "_joint", "parent": rest[0] if rest else "base_link", "child": name,
                 "xyz": f"0 0 {z}"}
        if len(rest) > 1:
            joint.update(type="revolute", axis="0 1 0", limit=(-1, 1))
        joints.append(joint)
    return read_urdf(urdf(links, joints + list(extra_joints)))


def test_the_one_laser_is_chosen():
    model = _robot(("front_laser", 0.2))
    assert choose_base_laser(model, {}).link == "front_laser"


def test_laser_behind_a_moving_joint_is_not_a_base_laser():
    model = _robot(("base_laser", 0.2), ("tilt_laser", 0.9, "base_link", "moving"))
    assert laser_candidates(model) == ["base_laser"]


def test_floor_frame_is_not_a_laser():
    model = _robot(("laser", 0.2), ("scan_floor", -0.095))
    assert choose_base_laser(model, {}).link == "laser"


def test_sensor_frame_rather_than_its_mount():
    model = _robot(("laser_mount", 0.2), ("laser", 0.05, "laser_mount"))
    assert laser_candidates(model) == ["laser"]


def test_same_height_takes_the_first_by_name_and_says_so():
    model = _robot(("scan_b", 0.2), ("scan_a", 0.2005))
    choice = choose_base_laser(model, {})
    assert choice.link == "scan_a"
    assert "scan_a" in choice.warnings[0] and "scan_b" in choice.warnings[0]


def test_ambiguous_lasers_are_listed_with_heights():
    model = _robot(("front_laser", 0.2), ("rear_laser", 0.4))
    with pytest.raises(BadInput) as error:
        choose_base_laser(model, {})
    assert error.value.code == "ambiguous_laser"
    assert "front_laser at 0.300 m" in error.value.message and "rear_laser at 0.500 m" in error.value.message


def test_no_laser_is_a_clear_error():
    model = _robot()
    with pytest.raises(BadInput, match="has no base laser"):
        choose_base_laser(model, {})


def test_words_that_merely_contain_range_are_not_lasers():
    model = _robot(("orange_link", 0.2), ("range_finder", 0.3))
    assert laser_candidates(model) == ["range_finder"]
