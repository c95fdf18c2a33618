"""Real robots' laser heights and boxes; registration in the knowledge base and its queries."""

from __future__ import annotations

import numpy as np
import pytest

from kb.errors import BadInput, Conflict, NotFound, PayloadTooLarge
from kb.robot.kinematics import link_pose
from kb.robot.description import read_robot_description, robot_info
from kb.service.robots import (derive_robot_facts, inferred_graph, kinematic_chain, load_robot_model,
                               register_robot, stored_robot_info)
from kb.settings import Settings
from kb.knowledge import KnowledgeBase
from kb.robot.urdf import read_mesh_extent, read_urdf, urdf_to_srdl
from tests.conftest import shared_file
from tests.robot_fixtures import MOBILE, urdf
from tests.test_srdl import srdl

REAL_LASERS = [
    ("urdf/pr2.urdf", "base_laser_link", 0.303),
    ("urdf/pr2_moveit/urdf/robot.xml", "base_laser_link", 0.303),
    ("urdf/ari.urdf", "base_laser", 0.309),
    ("urdf/turtlebot3_burger.urdf", "${namespace}base_scan", 0.182),
    ("urdf/turtlebot3_waffle.urdf", "${namespace}base_scan", 0.132),
    ("srdl/knowrob_indigo/PR2.owl", "base_laser_link", 0.303),
    ("srdl/knowrob_groovy/PR2.owl.in", "base_laser_link", 0.303),
    ("srdl/knowrob_indigo/pioneer.owl", "base_laser", 0.309),
]


def _read(relative: str):
    path = shared_file(relative)
    return read_robot_description(path.read_bytes(), path.name, source=path)


@pytest.mark.parametrize("relative, link, height", REAL_LASERS)
def test_real_robots_base_laser(relative, link, height):
    info = robot_info(_read(relative))
    assert info.laser.link == link
    assert info.laser.height == pytest.approx(height, abs=5e-4)


@pytest.mark.parametrize("relative", ["urdf/husky.urdf", "urdf/baxter.urdf"])
def test_robots_without_a_base_laser(relative):
    with pytest.raises(BadInput, match="has no base laser") as error:
        robot_info(_read(relative))
    assert error.value.code == "no_base_laser"


def test_pr2_tilting_laser_is_not_the_base_laser_but_can_be_asked_for():
    model = _read("urdf/pr2.urdf")
    assert robot_info(model).laser.link == "base_laser_link"
    assert robot_info(model, laser="laser_tilt_link").laser.height == pytest.approx(1.048, abs=1e-3)


def test_urdf2srdl_then_robot_info_gives_the_same_answer():
    path = shared_file("urdf/pr2.urdf")
    srdl_bytes, model = urdf_to_srdl(path.read_bytes(), source=path)
    direct = robot_info(model)
    converted = robot_info(read_robot_description(srdl_bytes, "pr2.owl"))
    assert converted.laser.height == pytest.approx(0.303)
    assert converted.laser.iri == direct.laser.iri
    assert np.allclose(converted.bounding_box_max, direct.bounding_box_max, atol=1e-9)


def test_raised_pr2_torso_raises_the_box_and_not_the_laser():
    model = _read("urdf/pr2.urdf")
    down = robot_info(model)
    up = robot_info(model, joint_positions={"torso_lift_joint": 0.3})
    assert up.bounding_box_max[2] - down.bounding_box_max[2] == pytest.approx(0.3)
    assert up.laser.height == pytest.approx(down.laser.height)
    with pytest.raises(BadInput, match=r"outside its limits \[0.0, 0.33\]"):
        robot_info(model, joint_positions={"torso_lift_joint": 0.5})


def test_moveit_pr2_box_includes_its_stl_meshes():
    path = shared_file("urdf/pr2_moveit/urdf/robot.xml")
    model = read_urdf(path.read_bytes(), source=path)
    info = robot_info(model)
    meshes = [(link, shape) for link in model.links.values() for shape in link.shapes if shape.kind == "mesh"]
    assert meshes and all(shape.box_min is not None for _, shape in meshes)
    low, high = np.array(info.bounding_box_min), np.array(info.bounding_box_max)
    for link, shape in meshes:
        # The mesh's own extent, read here independently, placed at the link's pose.
        # package://moveit_resources_pr2_description/urdf/meshes/...: the package is pr2_moveit/.
        extent = read_mesh_extent(path.parent.parent / shape.mesh.split("/", 3)[3])
        corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
        local = (extent[0] + corners * (extent[1] - extent[0])) * np.array(shape.size)
        placed = link_pose(model, link.name, {}) @ shape.origin
        world = local @ placed[:3, :3].T + placed[:3, 3]
        assert (world >= low - 1e-6).all() and (world <= high + 1e-6).all(), link.name
    # The base's mesh reaches further out than its frames: the box is not the skeleton's.
    assert high[0] > 0.95


# -- the knowledge base ---------------------------------------------------------------------

def _graphs(knowledge_base):
    return sorted(knowledge_base.store.graph_names())


def test_register_stores_the_description_and_the_inferences(knowledge_base):
    info = register_robot(knowledge_base, "mobile", MOBILE, "mobile.urdf")
    record = knowledge_base.iri("robots", "mobile")
    assert _graphs(knowledge_base) == [record, inferred_graph(record)]
    assert info.laser.height == pytest.approx(0.25)
    rows = knowledge_base.run("robots")
    assert [(str(r["uid"]), float(r["laserHeight"])) for r in rows] == [("mobile", 0.25)]
    ask = knowledge_base.store.query(
        "PREFIX re: <http://www.roboearth.org/kb/mapservice#> PREFIX prov: <http://www.w3.org/ns/prov#> "
        "ASK { GRAPH ?g { ?robot re:boundingBox ?box . ?box re:maxZ ?top ; prov:wasDerivedFrom ?robot ; "
        "prov:wasGeneratedBy ?activity . ?activity prov:endedAtTime ?t } }")
    assert ask is True
    # The stored inferences are only the useful ones.
    trivial = knowledge_base.store.query(
        "ASK { GRAPH ?g { { ?s a <http://www.w3.org/2002/07/owl#Thing> } UNION "
        "{ ?s <http://www.w3.org/2002/07/owl#sameAs> ?s } } }")
    assert trivial is False


def test_robots_by_laser_height(knowledge_base):
    register_robot(knowledge_base, "mobile", MOBILE)
    register_robot(knowledge_base, "tiny", srdl())
    rows = knowledge_base.run("robots-by-laser-height", maxHeight=0.35)
    assert [(str(r["uid"]), round(float(r["laserHeight"]), 3)) for r in rows] == [("mobile", 0.25), ("tiny", 0.3)]
    rows = knowledge_base.run("robots-by-laser-height", maxHeight=0.28)
    assert [str(r["uid"]) for r in rows] == ["mobile"]


def test_kinematic_chain_query_walks_root_to_laser(knowledge_base):
    register_robot(knowledge_base, "mobile", MOBILE)
    chain = kinematic_chain(knowledge_base, "mobile")
    assert [row["jointName"] for row in chain] == ["base_joint", "base_laser_joint"]
    assert [row["depth"] for row in chain] == [0, 1]
    model = load_robot_model(knowledge_base, "mobile")
    assert [joint.name for joint in model.chain("base_laser_link")] == [row["jointName"] for row in chain]


def test_register_real_pr2_and_reload(knowledge_base):
    path = shared_file("srdl/knowrob_indigo/PR2.owl")
    info = register_robot(knowledge_base, "pr2", path.read_bytes(), path.name)
    assert info.laser.height == pytest.approx(0.303)
    assert [row["jointName"] for row in kinematic_chain(knowledge_base, "pr2")] == [
        "base_footprint_joint", "base_laser_joint"]
    model = load_robot_model(knowledge_base, "pr2")
    assert robot_info(model).to_json() == info.to_json()
    assert derive_robot_facts(knowledge_base, "pr2").to_json() == info.to_json()
    assert stored_robot_info(knowledge_base, "pr2").to_json() == info.to_json()
    with pytest.raises(NotFound):
        stored_robot_info(knowledge_base, "nobody")


def test_a_stored_urdf_robot_keeps_its_joints_and_limits(knowledge_base):
    register_robot(knowledge_base, "mobile", MOBILE)
    model = load_robot_model(knowledge_base, "mobile")
    raised = robot_info(model, joint_positions={"mast_joint": 0.3})
    assert raised.bounding_box_max[2] == pytest.approx(1.35)
    with pytest.raises(BadInput):
        robot_info(model, joint_positions={"mast_joint": 0.9})


def test_load_unknown_robot_is_not_found(knowledge_base):
    with pytest.raises(NotFound):
        load_robot_model(knowledge_base, "nobody")


def test_upload_cannot_speak_for_other_records(knowledge_base):
    register_robot(knowledge_base, "mobile", MOBILE)
    other = knowledge_base.iri("robots", "mobile")
    forged = srdl().replace(b"</rdf:RDF>", (
        f'<rdf:Description rdf:about="{other}"><laserHeight xmlns="http://www.roboearth.org/kb/mapservice#" '
        'rdf:datatype="http://www.w3.org/2001/XMLSchema#double">0.01</laserHeight></rdf:Description></rdf:RDF>').encode())
    info = register_robot(knowledge_base, "forger", forged)
    assert any("service's own IRIs" in warning for warning in info.warnings)
    rows = knowledge_base.run("robots-by-laser-height", maxHeight=0.1)
    assert len(rows) == 0


BAD_INPUTS = {
    "external entity": b'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
                       b'<robot name="&x;"><link name="a"/></robot>',
    "entity bomb": ('<?xml version="1.0"?><!DOCTYPE rdf:RDF [<!ENTITY a0 "lol">'
                    + "".join(f'<!ENTITY a{i} "{("&a" + str(i - 1) + ";") * 10}">' for i in range(1, 10))
                    + ']><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">&a9;</rdf:RDF>').encode(),
    "cycle": urdf(["a", "b"], [{"name": "ab", "parent": "a", "child": "b"},
                               {"name": "ba", "parent": "b", "child": "a"}]),
    "two roots": urdf(["a", "b"], []),
    "missing link": urdf(["a"], [{"name": "j", "parent": "a", "child": "ghost"}]),
    "nan origin": urdf(["a", "laser"], [{"name": "j", "parent": "a", "child": "laser", "xyz": "0 0 nan"}]),
    "infinite origin": urdf(["a", "laser"], [{"name": "j", "parent": "a", "child": "laser", "xyz": "inf 0 0"}]),
    "joint without pose": srdl(pose_for_laser=False),
    "no base laser": urdf(["a", "b"], [{"name": "j", "parent": "a", "child": "b"}]),
    "not a description": b"hello world",
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_stores_nothing(knowledge_base, case):
    with pytest.raises(BadInput):
        register_robot(knowledge_base, "bad", BAD_INPUTS[case])
    assert _graphs(knowledge_base) == []


def test_upload_over_the_size_limit_stores_nothing(tmp_path):
    settings = Settings.load({"data": str(tmp_path), "max_upload_bytes": 1000}, environ={})
    knowledge_base = KnowledgeBase(settings, in_memory=True)
    with pytest.raises(PayloadTooLarge):
        register_robot(knowledge_base, "big", MOBILE + b" " * 1000)
    assert _graphs(knowledge_base) == []


def test_bad_uid_stores_nothing(knowledge_base):
    with pytest.raises(BadInput):
        register_robot(knowledge_base, "../etc", MOBILE)
    assert _graphs(knowledge_base) == []


def test_reregistering_replaces_only_when_asked(knowledge_base):
    register_robot(knowledge_base, "r", MOBILE)
    with pytest.raises(Conflict):
        register_robot(knowledge_base, "r", srdl())
    register_robot(knowledge_base, "r", srdl(), replace=True)
    rows = knowledge_base.run("robots")
    assert [round(float(r["laserHeight"]), 3) for r in rows] == [0.3]
    assert load_robot_model(knowledge_base, "r").links.keys() == {"base_footprint", "base_link", "base_laser_link"}


def test_to_json_is_designs_object():
    info = robot_info(read_urdf(MOBILE))
    # The body's box, 0.4 x 0.4 x 0.2 centred 0.15 m up, spans z 0.05 .. 0.25; the mast's
    # 0.1 m cube at 1.0 m reaches 1.05 m; the root frame, on the floor, is the bottom.
    assert info.to_json() == {
        "robot": "http://knowrob.org/kb/mobile.owl#mobile_robot1",
        "laser": {"link": "base_laser_link", "iri": "http://knowrob.org/kb/mobile.owl#mobile_base_laser_link",
                  "height": pytest.approx(0.25)},
        "bounding_box": {"min": pytest.approx([-0.2, -0.2, 0.0]), "max": pytest.approx([0.2, 0.2, 1.05])},
    }


def test_knowrob_srdl_without_axes_cannot_move_joints():
    model = _read("srdl/knowrob_indigo/PR2.owl")
    with pytest.raises(BadInput, match="has no axis in this description"):
        robot_info(model, joint_positions={"torso_lift_joint": 0.1})
