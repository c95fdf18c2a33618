"""URDF reading (untrusted input), mesh extents, and the SRDL urdf2srdl writes."""

from __future__ import annotations

import struct
import time

import numpy as np
import pyoxigraph
import pytest
import rdflib

from kb.errors import BadInput
from kb.robot.kinematics import bounding_box
from kb.robot.srdl import model_from_srdl
from kb.robot.urdf import read_mesh_extent, read_urdf, urdf_to_srdl
from kb.vocab import KNOWROB, SRDL2_COMP
from tests.robot_fixtures import MOBILE, ROTATED, urdf


def _bad(data: bytes, *fragments: str) -> BadInput:
    with pytest.raises(BadInput) as error:
        read_urdf(data)
    for fragment in fragments:
        assert fragment in error.value.message
    return error.value


def test_joint_cycle_is_refused():
    _bad(urdf(["a", "b", "c"], [{"name": "ab", "parent": "a", "child": "b"},
                                {"name": "bc", "parent": "b", "child": "c"},
                                {"name": "ca", "parent": "c", "child": "a"}]), "cycle")


def test_cycle_apart_from_the_tree_is_refused():
    _bad(urdf(["root", "a", "b"], [{"name": "ab", "parent": "a", "child": "b"},
                                   {"name": "ba", "parent": "b", "child": "a"}]), "cycle")


def test_two_root_links_are_refused():
    _bad(urdf(["a", "b", "c"], [{"name": "ab", "parent": "a", "child": "b"}]), "2 root links", "a", "c")


def test_joint_naming_a_missing_link_is_refused():
    _bad(urdf(["a"], [{"name": "j", "parent": "a", "child": "ghost"}]), "'j'", "'ghost'")


def test_link_with_two_parents_is_refused():
    _bad(urdf(["a", "b", "c"], [{"name": "ac", "parent": "a", "child": "c"},
                                {"name": "bc", "parent": "b", "child": "c"}]), "two parent joints")


@pytest.mark.parametrize("xyz", ["nan 0 0", "0 inf 0", "0 0 -inf", "0 0", "0 0 x"])
def test_non_finite_or_malformed_origin_is_refused(xyz):
    _bad(urdf(["a", "b"], [{"name": "j", "parent": "a", "child": "b", "xyz": xyz}]), "joint 'j'")


def test_unknown_joint_type_is_refused():
    _bad(urdf(["a", "b"], [{"name": "j", "type": "screw", "parent": "a", "child": "b"}]), "screw")


def test_external_entity_is_never_read(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-VALUE")
    data = (f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file://{secret}">]>'
            '<robot name="&x;"><link name="a"/></robot>').encode()
    error = _bad(data)
    assert error.code == "xml_entities_refused"
    assert "TOP-SECRET" not in error.message


def test_entity_expansion_bomb_is_rejected_fast():
    entities = '<!ENTITY a0 "lol">' + "".join(
        f'<!ENTITY a{i} "{("&a" + str(i - 1) + ";") * 10}">' for i in range(1, 10))
    data = (f'<?xml version="1.0"?><!DOCTYPE robot [{entities}]>'
            '<robot name="&a9;"><link name="a"/></robot>').encode()
    start = time.perf_counter()
    _bad(data)
    assert time.perf_counter() - start < 1.0


def test_not_xml_and_not_a_robot():
    _bad(b"<robot name='x'><link name='a'></robot>", "not well-formed")
    _bad(b"<sdf><model/></sdf>", "<robot>")


def _binary_stl(vertices) -> bytes:
    triangles = np.asarray(vertices, dtype="<f4").reshape(-1, 3, 3)
    body = b"".join(struct.pack("<12fH", 0, 0, 0, *t.reshape(-1), 0) for t in triangles)
    return b"solid but really binary".ljust(80, b" ") + struct.pack("<I", len(triangles)) + body


def test_stl_extents(tmp_path):
    binary = tmp_path / "part.stl"
    binary.write_bytes(_binary_stl([[0, 0, 0], [1, 0, 0], [0, 2, -1]]))
    assert [list(v) for v in read_mesh_extent(binary)] == [[0, 0, -1], [1, 2, 0]]
    ascii_stl = tmp_path / "part_ascii.STL"
    ascii_stl.write_text("solid p\nfacet normal 0 0 1\nouter loop\nvertex -1 0 0\nvertex 0 3 0\n"
                         "vertex 0 0 0.5\nendloop\nendfacet\nendsolid p\n")
    assert [list(v) for v in read_mesh_extent(ascii_stl)] == [[-1, 0, 0], [0, 3, 0.5]]


def _mesh_robot(filename: str) -> bytes:
    collision = (f'<collision><origin xyz="0 0 1"/><geometry><mesh filename="{filename}" '
                 'scale="2 2 2"/></geometry></collision>')
    return urdf(["base", ("body", collision)], [{"name": "j", "parent": "base", "child": "body"}])


def test_mesh_found_through_the_package_folder_or_a_parent_folder(tmp_path):
    package = tmp_path / "my_robot"
    (package / "meshes").mkdir(parents=True)
    (package / "urdf").mkdir()
    (package / "meshes" / "body.stl").write_bytes(_binary_stl([[0, 0, 0], [0.1, 0.2, 0.3], [0, 0, 0]]))
    source = package / "urdf" / "robot.urdf"
    data = _mesh_robot("package://my_robot/meshes/body.stl")
    for model in (read_urdf(data, source=source),
                  read_urdf(data, package_paths={"my_robot": package})):
        assert model.warnings == []
        box = bounding_box(model, {})
        assert box.maximum == pytest.approx((0.2, 0.4, 1.6))
        assert box.unknown == ()


def test_missing_mesh_is_a_warning_and_an_unknown_extent(tmp_path):
    model = read_urdf(_mesh_robot("package://nowhere/body.stl"), source=tmp_path / "robot.urdf")
    assert "could not be found" in model.warnings[0]
    box = bounding_box(model, {})
    assert box.unknown == ("body",)
    # Only the link frame counts (at the origin), not a zero-size box where the mesh is.
    assert box.maximum == pytest.approx((0, 0, 0)) and box.minimum == pytest.approx((0, 0, 0))


def test_upload_never_looks_for_meshes():
    model = read_urdf(_mesh_robot("file:///etc/hostname"))
    assert "could not be found" in model.warnings[0]


def test_srdl_loads_in_rdflib_and_pyoxigraph_and_reads_back():
    srdl, model = urdf_to_srdl(MOBILE)
    graph = rdflib.Graph().parse(data=srdl, format="xml")
    assert len(graph) == len(list(pyoxigraph.parse(srdl, format=pyoxigraph.RdfFormat.RDF_XML)))
    assert (None, rdflib.RDF.type, SRDL2_COMP.PrismaticUrdfJoint) in graph
    # Proprioception form: an event acting on each joint, occurring at its matrix.
    assert len(set(graph.subjects(KNOWROB.objectActedOn, None))) == len(model.joints)
    back = model_from_srdl(list(graph))
    assert bounding_box(back, {"mast_joint": 0.3}) == bounding_box(model, {"mast_joint": 0.3})
    assert back.joints["mast_joint"].lower == 0 and back.joints["mast_joint"].upper == 0.5


def test_matrices_are_relative_to_the_parent_joint():
    srdl, model = urdf_to_srdl(ROTATED)
    graph = rdflib.Graph().parse(data=srdl, format="xml")
    relative = list(graph.subject_objects(KNOWROB.relativeTo))
    assert len(relative) == 1
    child, parent = relative[0]
    assert str(child).endswith("laser_joint") and str(parent).endswith("mount_joint")


def test_names_with_a_namespace_prefix_become_valid_iris():
    data = urdf(["${namespace}base", "${namespace}base_scan"],
                [{"name": "${namespace}scan_joint", "parent": "${namespace}base",
                  "child": "${namespace}base_scan", "xyz": "0 0 0.2"}])
    srdl, model = urdf_to_srdl(data)
    assert "%24%7Bnamespace%7D" in model.links["${namespace}base_scan"].iri
    list(pyoxigraph.parse(srdl, format=pyoxigraph.RdfFormat.RDF_XML))


def test_urdf_in_an_xml_namespace_reads_like_one_without():
    data = MOBILE.replace(b'<robot name="mobile">', b'<robot name="mobile" xmlns="http://www.ros.org">')
    assert read_urdf(data).links.keys() == read_urdf(MOBILE).links.keys()
