"""SRDL ingestion as real KnowRob files are written, and as attackers would write them."""

from __future__ import annotations

import time

import pytest

from kb.errors import BadInput
from kb.robot.kinematics import link_pose
from kb.robot.description import description_format, read_robot_description, robot_info
from kb.robot.srdl import make_rdfxml_safe

MATRIX = "".join(f'<knowrob:m{r}{c} rdf:datatype="&xsd;double">{{m{r}{c}}}</knowrob:m{r}{c}>'
                 for r in range(4) for c in range(4))


def _matrix(about: str, z: float, relative: str | None = None, drop: str | None = None) -> str:
    values = {f"m{r}{c}": float(r == c) for r in range(4) for c in range(4)}
    values["m23"] = z
    body = MATRIX.format(**values)
    if drop:
        body = body.replace(f'<knowrob:{drop} rdf:datatype="&xsd;double">{values[drop]}</knowrob:{drop}>', "")
    rel = f'<knowrob:relativeTo rdf:resource="&robot;{relative}"/>' if relative else ""
    return (f'<owl:NamedIndividual rdf:about="&robot;{about}"><rdf:type rdf:resource="&knowrob;RotationMatrix3D"/>'
            f'{rel}{body}</owl:NamedIndividual>')


def srdl(*, family="http://knowrob.org/kb/", quote='"', encoding="proprioception", drop=None,
         extra_dtd="", pose_for_laser=True) -> bytes:
    """base_footprint -(0.1)-> base_link -(0.2)-> base_laser_link: laser at 0.3 m."""
    def pose(joint, matrix, z, relative=None):
        if encoding == "orientation":
            link = f'<rdf:Description rdf:about="&robot;{joint}"><knowrob:orientation rdf:resource="&robot;{matrix}"/></rdf:Description>'
            return link + _matrix(matrix, z, drop=drop if joint == "laser_joint" else None)
        event = (f'<owl:NamedIndividual rdf:about="&robot;ev_{joint}"><rdf:type rdf:resource="&knowrob;Proprioception"/>'
                 f'<knowrob:objectActedOn rdf:resource="&robot;{joint}"/>'
                 f'<knowrob:eventOccursAt rdf:resource="&robot;{matrix}"/></owl:NamedIndividual>')
        return event + _matrix(matrix, z, relative, drop=drop if joint == "laser_joint" else None)

    q = quote
    return f"""<?xml version="1.0"?>
<!DOCTYPE rdf:RDF [
    <!ENTITY owl {q}http://www.w3.org/2002/07/owl#{q} >
    <!ENTITY xsd {q}http://www.w3.org/2001/XMLSchema#{q} >
    <!ENTITY knowrob {q}{family}knowrob.owl#{q} >
    <!ENTITY srdl2-comp {q}{family}srdl2-comp.owl#{q} >
    <!ENTITY robot {q}{family}tiny.owl#{q} >
    <!ENTITY srdl_path 'file://@SRDL_PACKAGE_PATH@/owl/'>
    {extra_dtd}
]>
<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" xmlns:owl="http://www.w3.org/2002/07/owl#"
   xmlns:knowrob="{family}knowrob.owl#" xmlns:srdl2-comp="{family}srdl2-comp.owl#"
   xml:base="{family}tiny.owl">
  <owl:Ontology rdf:about="{family}tiny.owl"><owl:imports rdf:resource="&srdl_path;srdl2-comp.owl"/></owl:Ontology>
  <!-- &robot;tiny -->
  <owl:NamedIndividual rdf:about="&robot;tiny1"><rdf:type rdf:resource="&knowrob;Robot"/>
    <srdl2-comp:succeedingLink rdf:resource="&robot;base_footprint"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="&robot;base_footprint"><rdf:type rdf:resource="&srdl2-comp;UrdfLink"/>
    <srdl2-comp:urdfName>base_footprint</srdl2-comp:urdfName>
    <srdl2-comp:mass_value rdf:datatype="http://qudt.org/vocab/unit#Kilogram">1.0</srdl2-comp:mass_value>
    <srdl2-comp:succeedingJoint rdf:resource="&robot;base_joint"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="&robot;base_joint"><rdf:type rdf:resource="&srdl2-comp;FixedUrdfJoint"/>
    <srdl2-comp:urdfName>base_joint</srdl2-comp:urdfName>
    <srdl2-comp:succeedingLink rdf:resource="&robot;base_link"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="&robot;base_link"><rdf:type rdf:resource="&srdl2-comp;UrdfLink"/>
    <srdl2-comp:urdfName>base_link</srdl2-comp:urdfName>
    <srdl2-comp:box_size rdf:datatype="&xsd;string">0.4 0.4 0.2</srdl2-comp:box_size>
    <srdl2-comp:succeedingJoint rdf:resource="&robot;laser_joint"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="&robot;laser_joint"><rdf:type rdf:resource="&srdl2-comp;FixedUrdfJoint"/>
    <srdl2-comp:urdfName>laser_joint</srdl2-comp:urdfName>
    <srdl2-comp:succeedingLink rdf:resource="&robot;base_laser_link"/></owl:NamedIndividual>
  <owl:NamedIndividual rdf:about="&robot;base_laser_link"><rdf:type rdf:resource="&srdl2-comp;UrdfLink"/>
    <srdl2-comp:urdfName>base_laser_link</srdl2-comp:urdfName></owl:NamedIndividual>
  {pose("base_joint", "M_base", 0.1)}
  {pose("laser_joint", "M_laser", 0.2, "M_base") if pose_for_laser else ""}
</rdf:RDF>
""".encode()


@pytest.mark.parametrize("family", ["http://knowrob.org/kb/", "http://ias.cs.tum.edu/kb/"])
@pytest.mark.parametrize("encoding", ["proprioception", "orientation"])
@pytest.mark.parametrize("quote", ['"', "'"])
def test_both_families_both_encodings_both_quotes(family, encoding, quote):
    model = read_robot_description(srdl(family=family, encoding=encoding, quote=quote), "tiny.owl.in")
    info = robot_info(model)
    assert info.laser.link == "base_laser_link"
    assert info.laser.height == pytest.approx(0.3)
    # Normalised to KnowRob's family, whatever the file used.
    assert info.robot == "http://knowrob.org/kb/tiny.owl#tiny1"
    assert info.laser.iri == "http://knowrob.org/kb/tiny.owl#base_laser_link"
    assert not any("ias.cs.tum.edu" in str(term) for triple in model.srdl for term in triple)
    # KnowRob's link box, placed at the link frame (0.1 m up): z from 0.0 to 0.2.
    assert info.bounding_box_min[2] == pytest.approx(0.0) and info.bounding_box_max[2] == pytest.approx(0.3)
    assert any("@SRDL_PACKAGE_PATH@" in warning for warning in info.warnings)


def test_joint_without_pose_on_the_chain_is_named():
    model = read_robot_description(srdl(pose_for_laser=False))
    with pytest.raises(BadInput, match="'laser_joint'"):
        robot_info(model)


def test_matrix_missing_an_entry_makes_the_pose_unknown():
    model = read_robot_description(srdl(drop="m13"))
    assert any("m13" in warning for warning in model.warnings)
    with pytest.raises(BadInput, match="'laser_joint'"):
        robot_info(model)


def test_turtle_srdl_is_recognised_from_content():
    text = b"""@prefix srdl2-comp: <http://ias.cs.tum.edu/kb/srdl2-comp.owl#> .
@prefix knowrob: <http://knowrob.org/kb/knowrob.owl#> .
@prefix : <http://example.org/r#> .
:r srdl2-comp:succeedingLink :root .
:root a srdl2-comp:UrdfLink ; srdl2-comp:succeedingJoint :j .
:j a srdl2-comp:FixedUrdfJoint ; srdl2-comp:succeedingLink :scanner ; knowrob:orientation :m .
:scanner a srdl2-comp:UrdfLink, srdl2-comp:HokuyoUTM-30LX .
:m knowrob:m00 1.0; knowrob:m01 0; knowrob:m02 0; knowrob:m03 0;
   knowrob:m10 0; knowrob:m11 1.0; knowrob:m12 0; knowrob:m13 0;
   knowrob:m20 0; knowrob:m21 0; knowrob:m22 1.0; knowrob:m23 0.42;
   knowrob:m30 0; knowrob:m31 0; knowrob:m32 0; knowrob:m33 1.0 .
"""
    assert description_format(text) == "turtle"
    info = robot_info(read_robot_description(text, "robot.owl"))
    # Found as a laser by its class (a Hokuyo is a laser scanner), not by its name.
    assert info.laser.link == "scanner" and info.laser.height == pytest.approx(0.42)


@pytest.mark.parametrize("data, expected", [
    (b'<?xml version="1.0"?>\n<!-- c --><robot name="r"/>', "urdf"),
    (b'\xef\xbb\xbf<?xml version="1.0"?><!DOCTYPE rdf:RDF [<!ENTITY a "b">]><rdf:RDF/>', "xml"),
    (b"@prefix : <http://x/> .", "turtle"),
    (b"PREFIX : <http://x/>", "turtle"),
    (b"<http://x/robot> a <http://knowrob.org/kb/knowrob.owl#Robot> .", "turtle"),
    (b"<urn:x:robot> a <urn:x:Robot> .", "turtle"),
])
def test_format_is_recognised_from_content(data, expected):
    assert description_format(data) == expected


def test_unknown_xml_is_refused():
    with pytest.raises(BadInput, match="<sdf>"):
        description_format(b"<sdf version='1.6'/>")


def test_external_entity_in_rdfxml_is_never_read(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-VALUE")
    data = srdl(extra_dtd=f'<!ENTITY leak SYSTEM "file://{secret}">')
    with pytest.raises(BadInput) as error:
        read_robot_description(data)
    assert error.value.code == "xml_entities_refused" and "TOP-SECRET" not in error.value.message


@pytest.mark.parametrize("dtd", [
    '<!ENTITY % p SYSTEM "http://attacker.example/x.dtd"> %p;',
    '<!ELEMENT rdf:RDF ANY>',
    '<!ENTITY x PUBLIC "-//x//EN" "http://attacker.example/x">',
])
def test_other_dtd_declarations_are_refused(dtd):
    with pytest.raises(BadInput) as error:
        read_robot_description(srdl(extra_dtd=dtd))
    assert error.value.code == "xml_entities_refused"


def test_doctype_with_external_subset_is_refused():
    data = b'<?xml version="1.0"?><!DOCTYPE rdf:RDF SYSTEM "file:///etc/passwd"><rdf:RDF/>'
    with pytest.raises(BadInput, match="external identifier"):
        read_robot_description(data)


def test_billion_laughs_is_rejected_fast():
    entities = '<!ENTITY a0 "lol">' + "".join(
        f'<!ENTITY a{i} "{("&a" + str(i - 1) + ";") * 10}">' for i in range(1, 10))
    start = time.perf_counter()
    with pytest.raises(BadInput, match="entity-expansion"):
        read_robot_description(srdl(extra_dtd=entities).replace(b"<!-- &robot;tiny -->", b"&a9;"))
    assert time.perf_counter() - start < 1.0


def test_quadratic_blowup_is_rejected_fast():
    big = "x" * 100_000
    data = ('<?xml version="1.0"?><!DOCTYPE rdf:RDF [<!ENTITY big "' + big + '">]>'
            '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
            + "&big;" * 5000 + "</rdf:RDF>").encode()
    start = time.perf_counter()
    with pytest.raises(BadInput, match="entity expansion"):
        make_rdfxml_safe(data, max_bytes=64 << 20)
    assert time.perf_counter() - start < 1.0


def test_undeclared_entity_and_broken_rdf_are_bad_input():
    with pytest.raises(BadInput, match="undeclared entity &nope;"):
        read_robot_description(srdl().replace(b"<!-- &robot;tiny -->", b"&nope;"))
    with pytest.raises(BadInput) as error:
        read_robot_description(srdl().replace(b"</owl:Ontology>", b"</owl:Ontolgy>"))
    assert error.value.code == "bad_rdf"


def test_rdf_without_a_robot_is_bad_input():
    with pytest.raises(BadInput, match="not an SRDL robot description"):
        read_robot_description(b'<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"/>')


def test_link_pose_uses_the_tree_not_the_file_order():
    model = read_robot_description(srdl())
    assert link_pose(model, "base_link", {})[2, 3] == pytest.approx(0.1)


def test_declared_latin1_encoding_is_honoured():
    data = srdl().replace(b'<?xml version="1.0"?>', b'<?xml version="1.0" encoding="ISO-8859-1"?>')
    data = data.replace(b"<srdl2-comp:urdfName>base_link<", "<srdl2-comp:urdfName>base_link_é<".encode("latin-1"))
    model = read_robot_description(data)
    assert "base_link_é" in model.links
