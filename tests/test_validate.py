"""kb.robot.validate: each check on tiny broken robots, then KnowRob's PR2 and every shared URDF."""

from __future__ import annotations

from collections import Counter

import pytest
from rdflib import Graph, Literal, Namespace, URIRef
from rdflib.namespace import RDF, XSD

from kb.errors import BadInput, PayloadTooLarge
from kb.robot.urdf import read_urdf, urdf_to_srdl
from kb.robot.validate import Finding, Report, validate_description
from kb.vocab import KNOWROB, RE, SRDL2_COMP
from tests.conftest import shared_file
from tests.robot_fixtures import MOBILE, box, urdf

M = Namespace("http://knowrob.org/kb/mobile.owl#")
ROBOT = M.mobile_robot1
BASE_FOOTPRINT, BASE_LINK, LASER, MAST = (M.mobile_base_footprint, M.mobile_base_link,
                                          M.mobile_base_laser_link, M.mobile_mast)
BASE_JOINT, LASER_JOINT, MAST_JOINT = M.mobile_base_joint, M.mobile_base_laser_joint, M.mobile_mast_joint


def matrix_of(joint: URIRef) -> URIRef:
    return M["RotationMatrix3D_mobile_" + str(joint).split("mobile_", 2)[-1]]


def mobile_srdl(change=None, *, robot: bytes = MOBILE) -> bytes:
    """The SRDL urdf2srdl makes of ``robot`` (default MOBILE), after ``change(graph)``, as Turtle."""
    graph = Graph()
    graph.addN((s, p, o, graph) for s, p, o in read_urdf(robot).srdl)
    if change is not None:
        change(graph)
    return graph.serialize(format="turtle", encoding="utf-8")


def add_joint(graph: Graph, name: str, parent: URIRef, child: URIRef) -> URIRef:
    joint = M["mobile_" + name]
    graph.add((joint, RDF.type, SRDL2_COMP.FixedUrdfJoint))
    graph.add((joint, SRDL2_COMP.urdfName, Literal(name)))
    graph.add((parent, SRDL2_COMP.succeedingJoint, joint))
    graph.add((joint, SRDL2_COMP.succeedingLink, child))
    return joint


def add_link(graph: Graph, name: str) -> URIRef:
    link = M["mobile_" + name]
    graph.add((link, RDF.type, SRDL2_COMP.UrdfLink))
    graph.add((link, SRDL2_COMP.urdfName, Literal(name)))
    return link


def set_entry(graph: Graph, matrix: URIRef, entry: str, value: float) -> None:
    graph.set((matrix, KNOWROB[entry], Literal(repr(value), datatype=XSD.double)))


def findings(report: Report, check: str | None = None, severity: str | None = None) -> list[Finding]:
    return [f for f in report.findings
            if (check is None or f.check == check) and (severity is None or f.severity == severity)]


def the_robot_is_a_joint(finding: Finding, robot: str, root: str) -> bool:
    """The one warning every KnowRob-style robot gets: succeedingLink's domain is UrdfJoint."""
    return (finding.check == "inferred-type" and finding.severity == "warning"
            and finding.individual == robot and finding.property == str(SRDL2_COMP.succeedingLink)
            and "UrdfJoint" in finding.message and root.rsplit("#", 1)[-1] in finding.message)


# -- a sound robot ----------------------------------------------------------------------------

def test_a_sound_robot_has_only_the_warning_knowrobs_convention_brings():
    report = validate_description(mobile_srdl(), "mobile.ttl")
    assert report.errors == 0
    assert len(report.findings) == 1
    assert the_robot_is_a_joint(report.findings[0], str(ROBOT), str(BASE_FOOTPRINT))
    assert "mobile_robot1 srdl2-comp:succeedingLink mobile_base_footprint" in report.findings[0].message


def test_the_report_as_json():
    report = validate_description(mobile_srdl(lambda g: set_entry(g, matrix_of(MAST_JOINT), "m01", 0.3)),
                                  "mobile.ttl")
    body = report.to_json()
    # Issue 14: the report lists every link the base laser choice considered, with why.
    assert set(body) == {"file", "errors", "warnings", "findings", "laser_candidates"}
    assert body["file"] == "mobile.ttl"
    assert (body["errors"], body["warnings"]) == (report.errors, report.warnings) == (1, 1)
    for finding in body["findings"]:
        assert set(finding) == {"severity", "check", "individual", "property", "message"}
    assert [f["severity"] for f in body["findings"]] == ["error", "warning"]  # errors first


# -- the joint tree ---------------------------------------------------------------------------

def test_a_cycle_through_the_root_is_found():
    # mast -> base_footprint closes a loop: no link is left without a parent.
    report = validate_description(mobile_srdl(lambda g: add_joint(g, "loop_joint", MAST, BASE_FOOTPRINT)))
    cycle = findings(report, "cycle")
    assert len(cycle) == 1 and cycle[0].severity == "error"
    assert "no root link" in cycle[0].message and "remove the joint that closes the loop" in cycle[0].message


def test_a_cycle_apart_from_the_tree_is_found_and_names_its_links():
    def loop(graph):
        first, second = add_link(graph, "loose_a"), add_link(graph, "loose_b")
        add_joint(graph, "a_to_b", first, second)
        add_joint(graph, "b_to_a", second, first)

    report = validate_description(mobile_srdl(loop))
    (cycle,) = findings(report, "cycle")
    assert cycle.individual == str(M.mobile_loose_a)
    assert "mobile_loose_a" in cycle.message and "mobile_loose_b" in cycle.message
    assert findings(report, "single-root") == []


def test_two_roots_are_found_and_named():
    report = validate_description(mobile_srdl(lambda g: add_link(g, "orphan")))
    (roots,) = findings(report, "single-root")
    assert (roots.severity, roots.individual) == ("error", str(M.mobile_orphan))
    assert "2 root links" in roots.message
    assert str(M.mobile_orphan) in roots.message and str(BASE_FOOTPRINT) in roots.message


def test_a_link_with_two_parent_joints_is_found():
    report = validate_description(mobile_srdl(lambda g: add_joint(g, "second_joint", BASE_LINK, MAST)))
    (twice,) = findings(report, "single-parent")
    assert twice.severity == "error" and str(MAST) in twice.message


def test_a_missing_child_link_is_found_by_shacl():
    report = validate_description(mobile_srdl(lambda g: g.remove((LASER_JOINT, SRDL2_COMP.succeedingLink, None))))
    shacl = [f for f in findings(report, "shacl")
             if f.individual == str(LASER_JOINT) and f.property == str(SRDL2_COMP.succeedingLink)]
    assert len(shacl) == 1 and shacl[0].severity == "error"
    assert "has no srdl2-comp:succeedingLink" in shacl[0].message and "child link" in shacl[0].message
    # The laser link it carried is now loose: a second root, which is true.
    assert str(LASER) in findings(report, "single-root")[0].message


def test_a_missing_parent_link_is_found_by_shacl():
    report = validate_description(mobile_srdl(lambda g: g.remove((BASE_LINK, SRDL2_COMP.succeedingJoint, MAST_JOINT))))
    (shacl,) = [f for f in findings(report, "shacl") if f.individual == str(MAST_JOINT)]
    assert shacl.property == str(SRDL2_COMP.succeedingJoint)
    assert "is the object of no srdl2-comp:succeedingJoint triple" in shacl.message
    assert "parent link" in shacl.message


def test_a_joint_without_a_urdf_name_is_found_by_shacl():
    report = validate_description(mobile_srdl(lambda g: g.remove((MAST_JOINT, SRDL2_COMP.urdfName, None))))
    (shacl,) = findings(report, "shacl")
    assert (shacl.individual, shacl.property, shacl.severity) == (
        str(MAST_JOINT), str(SRDL2_COMP.urdfName), "error")


def test_a_robot_naming_a_link_that_is_not_the_root_is_found():
    report = validate_description(mobile_srdl(lambda g: g.set((ROBOT, SRDL2_COMP.succeedingLink, BASE_LINK))))
    (root,) = findings(report, "root-link")
    assert root.severity == "error" and root.individual == str(ROBOT)
    assert "mobile_base_footprint" in root.message


def test_a_robot_without_its_root_link_is_found_by_shacl():
    report = validate_description(mobile_srdl(lambda g: g.remove((ROBOT, SRDL2_COMP.succeedingLink, None))))
    (shacl,) = findings(report, "shacl")
    assert (shacl.individual, shacl.property) == (str(ROBOT), str(SRDL2_COMP.succeedingLink))
    assert findings(report, "inferred-type") == []  # the triple that made it a joint is gone


# -- the matrices -----------------------------------------------------------------------------

def test_a_shear_is_found_and_the_entry_named():
    report = validate_description(mobile_srdl(lambda g: set_entry(g, matrix_of(MAST_JOINT), "m01", 0.3)))
    (shear,) = findings(report, "rigid-transform")
    assert shear.severity == "error"
    assert (shear.individual, shear.property) == (str(matrix_of(MAST_JOINT)), str(KNOWROB.m01))
    assert "not orthonormal" in shear.message and "shears" in shear.message


def test_a_reflection_is_not_a_rotation():
    def mirror(graph):
        set_entry(graph, matrix_of(LASER_JOINT), "m00", -1.0)

    (reflection,) = findings(validate_description(mobile_srdl(mirror)), "rigid-transform")
    assert "determinant -1" in reflection.message and reflection.individual == str(matrix_of(LASER_JOINT))


def test_a_wrong_last_row_is_found():
    report = validate_description(mobile_srdl(lambda g: set_entry(g, matrix_of(BASE_JOINT), "m32", 0.5)))
    (row,) = findings(report, "rigid-transform")
    assert row.property == str(KNOWROB.m32) and "0 0 0 1" in row.message


def test_a_rotation_within_the_tolerance_passes():
    # cos and sin written to 9 digits: off by < 1e-9, well inside 1e-6.
    rotated = urdf(["base_footprint", "tilted"], [{"name": "tilt", "parent": "base_footprint",
                                                    "child": "tilted", "rpy": "0.3 0.2 0.1"}], name="tilted")

    def rounded(graph):
        matrix = URIRef("http://knowrob.org/kb/tilted.owl#RotationMatrix3D_tilted_tilt")
        for row in range(3):
            for column in range(3):
                entry = KNOWROB[f"m{row}{column}"]
                graph.set((matrix, entry, Literal(f"{float(graph.value(matrix, entry)):.9f}", datatype=XSD.double)))

    assert findings(validate_description(mobile_srdl(rounded, robot=rotated)), "rigid-transform") == []


def test_a_missing_matrix_entry_is_found_by_shacl():
    report = validate_description(mobile_srdl(lambda g: g.remove((matrix_of(MAST_JOINT), KNOWROB.m23, None))))
    shacl = findings(report, "shacl")
    assert [(f.individual, f.property, f.severity) for f in shacl] == [
        (str(matrix_of(MAST_JOINT)), str(KNOWROB.m23), "error")]
    assert "has no knowrob:m23" in shacl[0].message
    assert findings(report, "rigid-transform") == []  # an incomplete matrix is not judged twice


def test_a_matrix_entry_that_is_not_a_number_is_found_by_shacl_not_a_crash():
    report = validate_description(mobile_srdl(
        lambda g: g.set((matrix_of(MAST_JOINT), KNOWROB.m03, Literal("a lot\nhttp://knowrob.org/kb/knowrob.owl#m00 1")))))
    (shacl,) = findings(report, "shacl")
    assert shacl.property == str(KNOWROB.m03) and "not a number" in shacl.message
    # The service cannot read the robot either, and says why.
    assert [f.check for f in findings(report, severity="error")] == ["reading", "shacl"]


def test_a_matrix_entry_given_twice_is_a_functional_property_clash():
    report = validate_description(mobile_srdl(
        lambda g: g.add((matrix_of(MAST_JOINT), KNOWROB.m03, Literal("0.25", datatype=XSD.double)))))
    (clash,) = findings(report, "functional-property")
    assert (clash.severity, clash.individual, clash.property) == ("error", str(matrix_of(MAST_JOINT)),
                                                                  str(KNOWROB.m03))
    assert findings(report, "shacl") == [] and findings(report, "rigid-transform") == []


def test_one_number_written_twice_is_not_a_clash():
    report = validate_description(mobile_srdl(
        lambda g: g.add((matrix_of(MAST_JOINT), KNOWROB.m03, Literal("0", datatype=XSD.double)))))
    assert findings(report, "functional-property") == []


def test_relative_to_must_follow_the_joint_tree():
    # The laser's matrix made relative to the mast's: the tree says base_joint's.
    report = validate_description(mobile_srdl(
        lambda g: g.set((matrix_of(LASER_JOINT), KNOWROB.relativeTo, matrix_of(MAST_JOINT)))))
    (wrong,) = findings(report, "relative-to")
    assert (wrong.severity, wrong.individual, wrong.property) == ("error", str(matrix_of(LASER_JOINT)),
                                                                  str(KNOWROB.relativeTo))
    assert "RotationMatrix3D_mobile_base_joint" in wrong.message


def test_a_matrix_without_relative_to_is_a_warning():
    report = validate_description(mobile_srdl(lambda g: g.remove((matrix_of(MAST_JOINT), KNOWROB.relativeTo, None))))
    (missing,) = findings(report, "relative-to")
    assert missing.severity == "warning" and "add knowrob:relativeTo RotationMatrix3D_mobile_base_joint" in missing.message


# -- kinematics -------------------------------------------------------------------------------

def test_a_joint_without_a_pose_is_found():
    def no_pose(graph):
        event = M.Proprioception_mobile_base_laser_joint
        graph.remove((event, None, None))

    report = validate_description(mobile_srdl(no_pose))
    (pose,) = findings(report, "joint-pose")
    assert (pose.severity, pose.individual) == ("error", str(LASER_JOINT))
    # The laser hangs below it, so the service cannot place it either.
    assert findings(report, "base-laser")[0].severity == "warning"


def test_a_description_without_a_robot_individual_gets_a_warning():
    def anonymous(graph):
        graph.remove((ROBOT, None, None))

    report = validate_description(mobile_srdl(anonymous))
    (robot,) = findings(report, "root-link")
    assert robot.severity == "warning" and "names no robot individual" in robot.message
    assert report.errors == 0


def test_a_robot_without_a_base_laser_gets_a_warning():
    armless = urdf(["base_footprint", ("body", box())], [{"name": "body_joint", "parent": "base_footprint",
                                                        "child": "body", "xyz": "0 0 0.1"}], name="blind")
    report = validate_description(armless, "blind.urdf")
    (laser,) = findings(report, "base-laser")
    assert laser.severity == "warning" and "no base laser" in laser.message
    assert report.errors == 0


def test_geometry_below_the_root_frame_gets_a_warning_naming_the_link():
    sunken = urdf(["base_link", ("wheel", box("0.2 0.2 0.2")), "laser"],
                  [{"name": "wheel_joint", "parent": "base_link", "child": "wheel", "xyz": "0 0 -0.05"},
                   {"name": "laser_joint", "parent": "base_link", "child": "laser", "xyz": "0 0 0.3"}],
                  name="sunken")
    report = validate_description(sunken, "sunken.urdf")
    (low,) = findings(report, "below-floor")
    assert low.severity == "warning"
    assert (low.individual, low.property) == ("http://knowrob.org/kb/sunken.owl#sunken_wheel", str(RE.collisionShape))
    assert "z = -0.150 m" in low.message


def test_geometry_within_two_centimetres_of_the_root_frame_passes():
    resting = urdf(["base_link", ("wheel", box("0.2 0.2 0.2")), "laser"],
                   [{"name": "wheel_joint", "parent": "base_link", "child": "wheel", "xyz": "0 0 0.085"},
                    {"name": "laser_joint", "parent": "base_link", "child": "laser", "xyz": "0 0 0.3"}],
                   name="resting")
    assert findings(validate_description(resting), "below-floor") == []


# -- URDF input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("joints, check", [
    ([{"name": "a", "parent": "base", "child": "arm"}, {"name": "b", "parent": "arm", "child": "base"}], "cycle"),
    ([{"name": "a", "parent": "base", "child": "arm"}], "single-root"),
    ([{"name": "a", "parent": "base", "child": "arm"}, {"name": "b", "parent": "arm", "child": "hand"},
      {"name": "c", "parent": "base", "child": "hand"}], "single-parent"),
    ([{"name": "a", "parent": "base", "child": "arm"}, {"name": "b", "parent": "arm", "child": "claw"}],
     "missing-link"),
])
def test_a_urdfs_structural_error_is_a_finding_not_an_exception(joints, check):
    report = validate_description(urdf(["base", "arm", "hand"], joints, name="broken"), "broken.urdf")
    # Every problem is reported (the missing claw also leaves "hand" as a second root).
    finding = next(f for f in report.findings if f.check == check)
    assert finding.severity == "error"
    assert finding.individual


def test_a_urdf_attribute_error_is_a_finding():
    report = validate_description(b'<robot name="r"><link name="a"/><joint name="j" type="fixed">'
                                  b'<parent link="a"/></joint></robot>', "r.urdf")
    (finding,) = report.findings
    assert finding.check == "reading" and "<child link=...>" in finding.message


def test_a_urdf_is_validated_as_urdf2srdl_writes_it():
    data = MOBILE
    direct = validate_description(data, "mobile.urdf")
    srdl, _ = urdf_to_srdl(data)
    converted = validate_description(srdl, "mobile.owl")
    assert direct.findings == converted.findings


# -- unreadable input ---------------------------------------------------------------------------

@pytest.mark.parametrize("data", [
    b"\x00\x01 not text",
    b"this is not turtle .",
    b"<html><body>hello</body></html>",
    b'<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description',
    b'<robot name="r"><link name="a"></robot>',
    # XXE and the billion laughs, in RDF/XML and in URDF
    b'<?xml version="1.0"?><!DOCTYPE rdf:RDF [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
    b'<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">&x;</rdf:RDF>',
    b'<?xml version="1.0"?><!DOCTYPE rdf:RDF [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;">]>'
    b'<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">&b;</rdf:RDF>',
    b'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file:///etc/passwd">]><robot name="&x;"/>',
    b'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY a "aaaa"><!ENTITY b "&a;&a;">]><robot name="&b;"/>',
])
def test_what_cannot_be_read_raises_bad_input(data):
    with pytest.raises(BadInput):
        validate_description(data, "bad")


def test_a_file_beyond_the_size_limit_is_refused():
    with pytest.raises(PayloadTooLarge):
        validate_description(mobile_srdl(), max_bytes=100)


@pytest.mark.parametrize("data", [b"", b"@prefix ex: <http://example.org/> . ex:a ex:b ex:c ."])
def test_rdf_that_is_no_robot_is_an_error_finding(data):
    report = validate_description(data)
    assert report.errors == 1 and report.findings[0].check == "reading"
    assert "not an SRDL robot description" in report.findings[0].message


# -- real data ----------------------------------------------------------------------------------

PR2 = "http://knowrob.org/kb/PR2.owl#"


@pytest.fixture(scope="module")
def pr2_report() -> Report:
    path = shared_file("srdl/knowrob_indigo/PR2.owl")
    return validate_description(path.read_bytes(), path.name)


def test_knowrobs_pr2_has_two_functional_property_clashes(pr2_report):
    errors = {(f.check, f.individual, f.property) for f in findings(pr2_report, severity="error")}
    assert errors == {
        # The known one: base_footprint's box_size is "0.01 0.01 0.01" and "0.001 0.001 0.001".
        ("functional-property", PR2 + "pr2_base_footprint", str(SRDL2_COMP.box_size)),
        # Also true: two Gazebo sensors merged into one link give it two cameraName values
        # ("prosilica_camera_1mb" and "prosilica_camera_1mb_sim_pcd"); cameraName is
        # functional in srdl2-comp.owl.
        ("functional-property", PR2 + "pr2_head_mount_prosilica_link", str(SRDL2_COMP.cameraName)),
    }
    (box_size,) = [f for f in pr2_report.findings if f.property == str(SRDL2_COMP.box_size)]
    assert "'0.001 0.001 0.001' and '0.01 0.01 0.01'" in box_size.message


def test_knowrobs_pr2_robot_is_inferred_to_be_a_joint(pr2_report):
    (inferred,) = findings(pr2_report, "inferred-type")
    assert the_robot_is_a_joint(inferred, PR2 + "PR2Robot1", PR2 + "pr2_base_footprint")
    assert "PR2Robot1 srdl2-comp:succeedingLink pr2_base_footprint" in inferred.message


def test_knowrobs_pr2_other_warnings_are_its_meshes_of_unknown_extent(pr2_report):
    others = [f for f in pr2_report.findings if f.check not in ("functional-property", "inferred-type")]
    # KnowRob's PR2 names its collision meshes by package:// path only; none can be read.
    assert {f.check for f in others} == {"unknown-extent"} and len(others) == 35
    assert all(f.severity == "warning" and f.individual.startswith(PR2) and
               f.property == str(SRDL2_COMP.mesh_filename) and "(package://" in f.message
               for f in others)
    (base,) = [f for f in others if f.individual == PR2 + "pr2_base_link"]
    assert "base_v0/base.dae" in base.message


#: Per URDF of the shared data: the warnings validate reports on urdf2srdl's output beside
#: the robot-is-a-joint one, each checked by hand against the URDF.
URDF_WARNINGS = {
    # 37 links with meshes of package pr2_description, which the shared data does not hold.
    "pr2.urdf": {"unknown-extent": 37},
    "ari.urdf": {},
    # No laser at all (its *_hand_range links are IR range sensors on the arms); its root
    # "base" is at the top of the pedestal: the pedestal box (0.3 m high at z -0.775)
    # reaches -0.925 m, the torso cylinder (0.7 m long, centred on the base) -0.35 m.
    "baxter.urdf": {"base-laser": 1, "below-floor": 2},
    "turtlebot3_burger.urdf": {},
    "turtlebot3_waffle.urdf": {},
    # No laser; root base_link sits 0.13228 m up (its child base_footprint is on the
    # ground): the four wheels (radius 0.1651 at z 0.03282) reach -0.132 m. top_plate.dae
    # is not in the shared data.
    "husky.urdf": {"base-laser": 1, "below-floor": 4, "unknown-extent": 1},
    # Every collision mesh of the moveit copy is beside it.
    "pr2_moveit/urdf/robot.xml": {},
}


def robot_iri_of(report: Report) -> str:
    return next(f.individual for f in report.findings if f.check == "inferred-type")


@pytest.mark.parametrize("name", sorted(URDF_WARNINGS))
def test_every_shared_urdf_validates_with_only_true_warnings(name):
    path = shared_file(f"urdf/{name}")
    srdl, model = urdf_to_srdl(path.read_bytes(), source=path)
    report = validate_description(srdl, path.name + ".owl")
    assert report.errors == 0, [f.message for f in report.findings if f.severity == "error"]
    counts = Counter(f.check for f in report.findings)
    assert counts.pop("inferred-type") == 1
    assert dict(counts) == URDF_WARNINGS[name]
    root_iri = model.links[model.root].iri
    assert the_robot_is_a_joint(findings(report, "inferred-type")[0], model.robot_iri, root_iri)
    for finding in findings(report, "unknown-extent"):
        assert "package://" in finding.message and finding.individual.startswith(model.robot_iri.rsplit("#", 1)[0])
    for finding in findings(report, "below-floor"):
        assert float(finding.message.split("z = ")[1].split(" m")[0]) < -0.02


def test_baxters_and_huskys_low_links_are_the_ones_worked_out_by_hand():
    baxter = validate_description(shared_file("urdf/baxter.urdf").read_bytes(), "baxter.urdf")
    assert {f.individual.split("#")[-1]: f.message.split("z = ")[1][:6]
            for f in findings(baxter, "below-floor")} == {"baxter_pedestal": "-0.925", "baxter_torso": "-0.350"}
    husky = validate_description(shared_file("urdf/husky.urdf").read_bytes(), "husky.urdf")
    assert {f.individual.split("#")[-1] for f in findings(husky, "below-floor")} == {
        f"husky_{side}_wheel_link" for side in ("front_left", "front_right", "rear_left", "rear_right")}
    assert all("z = -0.132 m" in f.message for f in findings(husky, "below-floor"))


@pytest.mark.parametrize("name, errors, warnings", [
    # The RoboEarth-era build of the same PR2: the same two clashes and meshes, and an
    # unresolved build placeholder (@SRDL_PACKAGE_PATH@).
    ("srdl/knowrob_groovy/PR2.owl.in", {"pr2_base_footprint box_size", "pr2_head_mount_prosilica_link cameraName"},
     {"inferred-type": 1, "unknown-extent": 35, "reading": 1}),
    # KnowRob's Pioneer (its robot individual is called ari_robot1 there).
    ("srdl/knowrob_indigo/pioneer.owl", set(), {"inferred-type": 1}),
])
def test_the_other_shared_srdl_robots(name, errors, warnings):
    path = shared_file(name)
    report = validate_description(path.read_bytes(), path.name)
    assert {f"{f.individual.split('#')[-1]} {f.property.split('#')[-1]}"
            for f in findings(report, severity="error")} == errors
    assert dict(Counter(f.check for f in findings(report, severity="warning"))) == warnings


def test_every_structural_problem_of_a_urdf_is_reported_not_just_the_first():
    from kb.robot.validate import validate_description

    urdf = b"""<robot name="broken">
  <link name="base"/><link name="a"/><link name="b"/><link name="loose"/>
  <joint name="j1" type="fixed"><parent link="base"/><child link="a"/></joint>
  <joint name="j2" type="fixed"><parent link="a"/><child link="ghost"/></joint>
  <joint name="j3" type="fixed"><parent link="base"/><child link="b"/></joint>
  <joint name="j4" type="fixed"><parent link="a"/><child link="b"/></joint>
</robot>"""
    report = validate_description(urdf, "broken.urdf")
    checks = sorted(finding.check for finding in report.findings if finding.severity == "error")
    assert "missing-link" in checks and "single-parent" in checks and "single-root" in checks, checks
    ghost = next(f for f in report.findings if f.check == "missing-link")
    assert ghost.individual == "j2" and "ghost" in ghost.message
