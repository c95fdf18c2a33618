"""Collision meshes: every format's vertices, Collada's unit and node transforms, the URDF
scale, the box of moved vertices, and an unreadable mesh's warning where users see it."""

from __future__ import annotations

import numpy as np
import pytest

from kb.robot.description import read_robot_description, robot_info
from kb.robot.meshes import MeshUnreadable, read_mesh_vertices
from kb.robot.urdf import read_urdf
from tests.package_fixtures import binary_stl, collada, zip_of
from tests.robot_fixtures import urdf
from tests.service_client import multipart
from tests.test_api import auth, room_bt, token, upload_environment  # noqa: F401 - fixtures

TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)


def _write(tmp_path, name: str, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("name, data", [
    ("t.stl", binary_stl(TRIANGLE[None])),
    ("t.stl", b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
              b"endloop\nendfacet\nendsolid t\n"),
    ("t.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
    ("t.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
    ("t.dae", collada(1.0, np.eye(4), TRIANGLE)),
])
def test_every_format_gives_its_vertices(tmp_path, name, data):
    vertices = read_mesh_vertices(_write(tmp_path, name, data))
    assert np.allclose(np.unique(vertices, axis=0), np.unique(TRIANGLE, axis=0))


def test_collada_unit_and_node_transform_are_applied(tmp_path):
    # Inches, and a node that turns x into y and lifts by 10 inches.
    node = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 10], [0, 0, 0, 1]], dtype=float)
    vertices = read_mesh_vertices(_write(tmp_path, "t.dae", collada(0.0254, node, TRIANGLE)))
    expected = (TRIANGLE @ node[:3, :3].T + node[:3, 3]) * 0.0254
    assert np.allclose(np.unique(vertices, axis=0), np.unique(expected, axis=0))


@pytest.mark.parametrize("name, data, said", [
    ("t.dae", b"<COLLADA>not", "t.dae"),
    ("t.dae", b'<?xml version="1.0"?><!DOCTYPE c [<!ENTITY e "x">]><COLLADA/>', "DTD"),
    ("t.3ds", b"whatever", "not a mesh format"),
    ("t.stl", b"", "no vertex"),
])
def test_unreadable_meshes_say_why(tmp_path, name, data, said):
    with pytest.raises(MeshUnreadable, match=said):
        read_mesh_vertices(_write(tmp_path, name, data))


def _mesh_robot(mesh: str, scale="1 1 1", rpy="0 0 0"):
    collision = (f'<collision><origin xyz="0 0 0.5" rpy="{rpy}"/><geometry><mesh filename="{mesh}" '
                 f'scale="{scale}"/></geometry></collision>')
    return urdf(["base_footprint", ("body", collision), "laser"],
                [{"name": "body_joint", "parent": "base_footprint", "child": "body"},
                 {"name": "laser_joint", "parent": "body", "child": "laser", "xyz": "0 0 0.2"}], name="meshy")


def test_the_urdf_scale_applies_even_when_it_mirrors(tmp_path):
    _write(tmp_path, "t.stl", binary_stl(TRIANGLE[None]))
    description = _write(tmp_path, "r.urdf", _mesh_robot("t.stl", scale="2 -3 1"))
    info = robot_info(read_urdf(description.read_bytes(), source=description))
    assert info.bounding_box_min == pytest.approx((0.0, -3.0, 0.0))
    assert info.bounding_box_max == pytest.approx((2.0, 0.0, 0.5))


def test_a_rotated_mesh_is_boxed_by_its_moved_vertices(tmp_path):
    _write(tmp_path, "t.stl", binary_stl(TRIANGLE[None]))
    description = _write(tmp_path, "r.urdf", _mesh_robot("t.stl", rpy="0 0 0.7853981633974483"))
    info = robot_info(read_urdf(description.read_bytes(), source=description))
    half = np.sqrt(0.5)
    # The box of the mesh's own box, turned, would reach y = sqrt(2); the vertices reach sqrt(1/2).
    assert info.bounding_box_min == pytest.approx((-half, 0.0, 0.0))
    assert info.bounding_box_max == pytest.approx((half, half, 0.5))
    # The stored SRDL keeps the vertices, so a robot read back is boxed as tightly.
    again = robot_info(read_robot_description(_srdl_of(description), "r.owl"))
    assert again.bounding_box_max == pytest.approx(info.bounding_box_max)


def _srdl_of(path) -> bytes:
    from kb.robot.urdf import urdf_to_srdl

    return urdf_to_srdl(path.read_bytes(), source=path)[0]


def test_an_unreadable_mesh_is_a_warning_on_the_robot_page_and_in_the_map_answer(client, auth, room_bt):  # noqa: F811
    archive = zip_of({"meshy/urdf/r.urdf": _mesh_robot("package://meshy/meshes/broken.dae"),
                      "meshy/meshes/broken.dae": b"<COLLADA>truncated"})
    body, content_type = multipart({"uid": "meshy", "file": "meshy/urdf/r.urdf"},
                                   {"description": ("meshy.zip", archive)})
    response = client.post("/api/robots", data=body, headers=auth, content_type=content_type)
    assert response.status_code == 201, response.get_json()
    warning = next(w for w in response.get_json()["warnings"] if "broken.dae" in w)
    assert "could not be found or read" in warning
    page = client.get("/robots/meshy").get_data(as_text=True)
    assert "broken.dae" in page and "could not be found or read" in page
    assert upload_environment(client, auth, room_bt).status_code == 201
    answer = client.post("/api/map-requests", json={"environment": "room", "robot": "meshy"}).get_json()
    assert any("broken.dae" in w for w in answer["warnings"])
