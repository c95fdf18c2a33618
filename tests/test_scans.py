"""Scan insertion: octomap's insertPointCloud leaf for leaf; scan files in; build-octomap.

The reference is octomap itself: pyoctomap's insertPointCloud on the same points, and
octomap-tools' graph2tree on the same ScanGraph (byte for byte).
"""

from __future__ import annotations

import bz2
import json
import shutil
import struct
import subprocess

import numpy as np
import pyoctomap
import pytest
from click.testing import CliRunner

from kb.errors import BadInput, PayloadTooLarge
from kb.mapping.octomap import read_octomap, write_ot
from kb.mapping.scan_files import read_scan_file
from kb.mapping.scans import (Scan, SensorModel, encode_octomap, insert_scans,
                              quaternion_from_euler, scan_update)
from kb.service.demo import hospital_room_scan
from server.cli import main
from tests.conftest import shared_file
from tests.octomap_reference import assert_same_leaves, inserted_by_octomap, sorted_leaves, tree_leaves

LIMITS = {"max_points": 10_000_000, "max_bytes": 1 << 30}
HIT, MISS = np.float32(np.log(0.7 / 0.3)), np.float32(np.log(0.4 / 0.6))
#: Sensor poses in the demo room: x, y, z, roll, pitch, yaw.
ROOM_POSES = [(2.0, 2.5, 1.2, 0.0, 0.0, 0.3), (6.0, 4.0, 0.8, 0.0, 0.0, -2.0),
              (4.0, 1.0, 1.6, 0.0, 0.0, 1.2)]


def room_scans(poses=ROOM_POSES):
    """Synthetic scans of the demo room (sensor-frame points) with their poses."""
    return [(hospital_room_scan(pose[:3], pose[5], azimuths=120, elevations=40), pose)
            for pose in poses]


def as_scan(points, pose) -> Scan:
    return Scan(points, pose[:3], quaternion_from_euler(*pose[3:]))


# -- worked on paper -------------------------------------------------------------------

def test_a_ray_along_x_frees_the_voxels_before_its_end_and_occupies_the_end():
    # Sensor in voxel (0, 0, 0), end point in voxel (3, 0, 0) at 0.1 m: voxels 0, 1, 2 free.
    update = scan_update(np.array([[0.35, 0.05, 0.05]], np.float32),
                         np.array([0.05, 0.05, 0.05], np.float32), 0.1)
    tree = insert_scans([Scan(np.array([[0.60, 0.0, 0.0]], np.float32),
                              [-0.25, 0.0, 0.0])], 0.1).octomap
    assert update.free.size == 3 and update.occupied.size == 1
    corner, size, log_odds = sorted_leaves(tree)
    assert corner[:, 0].tolist() == [-3, -2, -1, 0, 1, 2, 3]
    assert (size == 1).all()
    assert log_odds.tolist() == [MISS] * 6 + [HIT]


def test_an_end_point_is_never_also_freed_by_another_ray_of_the_same_scan():
    # The first ray ends in voxel 2; the second passes through it to voxel 4.
    points = np.array([[0.20, 0.0, 0.0], [0.40, 0.0, 0.0]], np.float32)  # sensor frame
    tree = insert_scans([Scan(points, [0.05, 0.05, 0.05])], 0.1).octomap
    corner, _, log_odds = sorted_leaves(tree)
    assert dict(zip(corner[:, 0].tolist(), log_odds.tolist())) == {
        0: MISS, 1: MISS, 2: HIT, 3: MISS, 4: HIT}


def test_a_point_beyond_max_range_frees_the_ray_up_to_that_range_only():
    tree = insert_scans([Scan(np.array([[1.05, 0.05, 0.05]], np.float32), [0.05, 0.05, 0.05])],
                        0.1, max_range=0.5).octomap
    corner, _, log_odds = sorted_leaves(tree)
    assert corner[:, 0].tolist() == [0, 1, 2, 3, 4] and (log_odds == MISS).all()


def test_repeated_scans_saturate_at_the_clamping_thresholds():
    scan = Scan(np.array([[0.35, 0.05, 0.05]], np.float32), [0.05, 0.05, 0.05])
    tree = insert_scans([scan] * 10, 0.1).octomap
    low, high = SensorModel().clamp_log_odds
    _, _, log_odds = sorted_leaves(tree)
    assert log_odds.tolist() == [low, low, low, high]


def test_eight_equal_siblings_are_pruned_into_one_leaf():
    # From inside one 2×2×2 block, rays to its 8 voxels: each is an end point, none free.
    block = np.array([[x, y, z] for x in (0.05, 0.15) for y in (0.05, 0.15) for z in (0.05, 0.15)],
                     np.float32)
    tree = insert_scans([Scan(block)], 0.1).octomap
    assert tree.leaf_count == 1
    corner, size, log_odds = sorted_leaves(tree)
    assert [0, 0, 0] in corner.tolist()
    assert size[corner.tolist().index([0, 0, 0])] == 2
    assert log_odds[corner.tolist().index([0, 0, 0])] == HIT


# -- against octomap -------------------------------------------------------------------------

def test_a_real_scan_gives_octomaps_leaves_with_and_without_max_range():
    points = np.loadtxt(bz2.open(shared_file("scans/scan.dat.bz2"), "rt"), dtype=np.float64)
    for resolution, max_range in ((0.2, -1.0), (0.1, 8.0)):
        reference = inserted_by_octomap([(points, (0, 0, 0, 0, 0, 0))], resolution,
                                        max_range=max_range)
        ours = insert_scans([Scan(points)], resolution, max_range=max_range).octomap
        assert_same_leaves(ours, tree_leaves(reference))


def test_demo_room_scans_from_several_poses_give_octomaps_leaves_once_and_twice():
    scans = room_scans()
    model = SensorModel(0.8, 0.3, 0.15, 0.95)
    reference = inserted_by_octomap(scans, 0.05, model=model)
    ours = insert_scans([as_scan(*s) for s in scans], 0.05, sensor_model=model).octomap
    assert_same_leaves(ours, tree_leaves(reference))
    # Into the tree as stored (.ot, full log-odds) again: octomap's tree, twice updated.
    again = insert_scans([as_scan(*s) for s in scans], 0.05, sensor_model=model,
                         octomap=read_octomap(write_ot(ours))).octomap
    assert_same_leaves(again, tree_leaves(inserted_by_octomap(scans, 0.05, tree=reference)))


def test_rotated_poses_move_points_as_octomaps_pose6d_does():
    points = np.random.default_rng(7).uniform(-5, 5, (500, 3)).astype(np.float32)
    for pose in ((1.0, -2.0, 0.5, 0.3, -0.7, 2.9), (0.0, 0.0, 0.0, -3.0, 1.5, -0.2)):
        cloud = pyoctomap.Pointcloud(points.astype(np.float64))
        cloud.transform(*pose)
        moved, origin = as_scan(points, pose).in_map_frame()
        np.testing.assert_array_equal(moved, cloud.to_numpy().astype(np.float32))
        assert origin.tolist() == list(np.array(pose[:3], np.float32))


def test_ot_written_is_read_by_octomap_with_the_same_leaves(tmp_path):
    ours = insert_scans([as_scan(*s) for s in room_scans()[:1]], 0.05).octomap
    path = tmp_path / "room.ot"
    path.write_bytes(encode_octomap(ours, "ot"))
    assert_same_leaves(ours, tree_leaves(pyoctomap.OcTree(0.1).read(str(path))))


@pytest.mark.skipif(shutil.which("graph2tree") is None, reason="octomap-tools is not installed")
def test_build_octomap_writes_graph2trees_files_byte_for_byte(tmp_path):
    graph = shared_file("scans/spherical_scan.graph")
    subprocess.run(["graph2tree", "-i", str(graph), "-o", str(tmp_path / "ref.bt"), "-res", "0.1",
                    "-m", "4"], check=True, capture_output=True, timeout=120)
    for suffix, reference in (("ot", "ref.bt.ot"), ("bt", "ref.bt")):
        out = tmp_path / f"ours.{suffix}"
        result = CliRunner().invoke(main, ["build-octomap", str(graph), "--resolution", "0.1",
                                           "--max-range", "4", "-o", str(out)])
        assert result.exit_code == 0, result.output
        assert "1 scans, 10201 points" in result.output
        assert out.read_bytes() == (tmp_path / reference).read_bytes()


def test_build_octomap_reads_a_point_cloud_with_its_pose_sidecar(tmp_path):
    points, pose = room_scans()[0]
    cloud = tmp_path / "room.ply"
    cloud.write_bytes(ply_binary(points))
    (tmp_path / "room.ply.pose.json").write_text(json.dumps({"origin": pose[:3], "rpy": pose[3:]}))
    result = CliRunner().invoke(main, ["build-octomap", str(cloud), "--resolution", "0.05",
                                       "-o", str(tmp_path / "room.ot")])
    assert result.exit_code == 0, result.output
    assert_same_leaves(read_octomap((tmp_path / "room.ot").read_bytes()),
                       tree_leaves(inserted_by_octomap([(points, pose)], 0.05)))


def test_build_octomap_refuses_another_output_format(tmp_path):
    result = CliRunner().invoke(main, ["build-octomap", str(shared_file("scans/spherical_scan.graph")),
                                       "--resolution", "0.1", "-o", str(tmp_path / "map.png")])
    assert result.exit_code != 0 and ".bt or .ot" in result.output


# -- scan files ------------------------------------------------------------------------

def ply_binary(points: np.ndarray) -> bytes:
    header = (f"ply\nformat binary_little_endian 1.0\ncomment made by a test\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\nproperty uchar intensity\n"
              "element face 0\nproperty list uchar int vertex_indices\nend_header\n").encode()
    table = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1")])
    table["x"], table["y"], table["z"] = points.T
    return header + table.tobytes()


def test_ply_ascii_and_binary_and_pcd_give_the_same_points():
    points = np.array([[1.5, -2.25, 0.125], [np.nan, 0, 0], [3.0, 4.0, 5.0]], np.float32)
    ascii_ply = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                 "property float z\nend_header\n1.5 -2.25 0.125\nnan 0 0\n3 4 5\n").encode()
    big_endian = ply_binary(points).replace(b"binary_little_endian", b"binary_big_endian")
    big_endian = big_endian[:big_endian.index(b"end_header\n") + 11] + np.array(
        [tuple(p) + (0,) for p in points],
        dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("i", "u1")]).tobytes()
    pcd = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
           "WIDTH 3\nHEIGHT 1\nVIEWPOINT 1 2 3 0 0 0 1\nPOINTS 3\nDATA binary\n").encode() + points.tobytes()
    for data in (ascii_ply, ply_binary(points), big_endian, pcd, bz2.compress(pcd)):
        (scan,) = read_scan_file(data, **LIMITS)
        assert scan.points.tolist() == [[1.5, -2.25, 0.125], [3.0, 4.0, 5.0]]  # NaN dropped
    (scan,) = read_scan_file(pcd, **LIMITS)
    assert scan.translation.tolist() == [1, 2, 3] and scan.rotation.tolist() == [0, 0, 0, 1]
    (scan,) = read_scan_file(pcd, pose={"origin": [0, 0, 1]}, **LIMITS)
    assert scan.translation.tolist() == [0, 0, 1] and scan.rotation.tolist() == [1, 0, 0, 0]


def test_a_scan_log_is_read_as_log2graph_reads_it():
    log = b"# two scans\nNODE 1 2 0 0 0 1.5707963\n1 0 0\n2 0 0\n\nNODE 0 0 0 0 0 0\n0 0 1\n"
    first, second = read_scan_file(log, **LIMITS)
    assert first.point_count == 2 and second.point_count == 1
    assert first.graph_node and first.translation.tolist() == [1, 2, 0]
    assert first.rotation.tolist() == quaternion_from_euler(0, 0, float(np.float32(1.5707963))).tolist()


@pytest.mark.parametrize("data, code", [
    (b"ply\nformat ascii 1.0\nelement face 1\nend_header\n", "bad_scan"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n1 2 3\n", "bad_scan"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n\0\0\0\0", "bad_scan"),
    (b"NODE 1 2\n", "bad_scan"),
    (b"1 2 3\nbanana\n", "bad_scan"),
    (struct.pack("<II", 1, 5) + b"\0" * 20, "bad_scan"),               # truncated ScanGraph
    (struct.pack("<III", 0, 0, 7), "bad_scan"),                        # bytes after its edges
    (b"BZh9not really bzip2", "bad_scan"),
])
def test_malformed_scan_files_are_refused_with_a_reason(data, code):
    with pytest.raises(BadInput) as error:
        read_scan_file(data, **LIMITS)
    assert error.value.code == code


def test_too_many_points_and_a_pose_for_a_graph_are_refused():
    graph = shared_file("scans/spherical_scan.graph").read_bytes()
    with pytest.raises(PayloadTooLarge):
        read_scan_file(graph, max_points=100, max_bytes=1 << 30)
    with pytest.raises(BadInput) as error:
        read_scan_file(graph, pose={"origin": [0, 0, 0]}, **LIMITS)
    assert error.value.code == "pose_not_allowed"
    with pytest.raises(BadInput):
        read_scan_file(ply_binary(np.zeros((1, 3), np.float32)), pose={"origin": [0, 0]}, **LIMITS)


def test_bad_sensor_models_and_resolutions_are_refused():
    for model in ({"prob_hit": 1.0}, {"clamp_min": 0.9, "clamp_max": 0.8}, {"prob_miss": "x"}):
        with pytest.raises(BadInput):
            SensorModel(**model)
    for resolution in (0, -1, float("nan"), "a"):
        with pytest.raises(BadInput):
            insert_scans([], resolution)
    tree = insert_scans([], 0.1).octomap
    with pytest.raises(BadInput) as error:
        insert_scans([], 0.05, octomap=tree)
    assert error.value.code == "resolution_mismatch"
