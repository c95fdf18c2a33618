"""SRDL ingestion: make an untrusted document safe, parse it, normalise IRIs, read the robot.

Real KnowRob files are written in several ways, all read here:

- two IRI families: ``http://knowrob.org/kb/…`` and the RoboEarth-era
  ``http://ias.cs.tum.edu/kb/…``, normalised to the first;
- two pose encodings: ``knowrob:orientation`` on the joint (RoboEarth, 2011) and
  Proprioception events (``objectActedOn`` the joint, ``eventOccursAt`` the matrix), each
  matrix ``relativeTo`` its parent joint's; both give the joint's transform in its
  parent link's frame;
- RDF/XML quirks: single-quoted ``<!ENTITY …>`` declarations (pyoxigraph's parser refuses
  them), ``@SRDL_PACKAGE_PATH@``-style build placeholders, unit datatypes such as
  ``qudt-unit:Kilogram`` on numbers.

Safety: the DTD of an RDF/XML upload is read here, not by an XML parser. Only internal
entities with plain values are accepted and expanded; external entities, parameter
entities and entities that refer to other entities (the "billion laughs" bomb) are refused
before any parsing, so nothing is ever fetched and expansion is linear.
"""

from __future__ import annotations

import re
from collections import defaultdict
from functools import lru_cache
from importlib import resources

import numpy as np
from rdflib import Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS, SKOS

from kb.errors import BadInput
from kb.robot.limits import DescriptionLimits, check_counts, check_triple_count, check_xml_depth
from kb.robot.model import Joint, Link, RobotModel, Shape, description_number, shape_box
from kb.store import parse_rdf
from kb.vocab import KNOWROB, MATRIX_ENTRIES, RE, SRDL2_COMP

OLD_KB = "http://ias.cs.tum.edu/kb/"
NEW_KB = "http://knowrob.org/kb/"
#: Most entity declarations a DTD may make.
MAX_ENTITIES = 256

JOINT_TYPES_BY_CLASS = {
    SRDL2_COMP.FixedUrdfJoint: "fixed",
    SRDL2_COMP.RevoluteUrdfJoint: "revolute",
    SRDL2_COMP.ContinuousUrdfJoint: "continuous",
    SRDL2_COMP.PrismaticUrdfJoint: "prismatic",
    SRDL2_COMP.FloatingUrdfJoint: "floating",
    SRDL2_COMP.PlanarUrdfJoint: "planar",
}

_COMMENT = re.compile(r"<!--.*?-->", re.DOTALL)
_DOCTYPE = re.compile(r"<!DOCTYPE\s+[\w:.-]+\s*(?:\[(?P<subset>.*?)\]\s*)?>", re.DOTALL)
_ENTITY = re.compile(r"\s*<!ENTITY\s+(?P<name>[A-Za-z_][\w.-]*)\s+"
                     r"(?:\"(?P<double>[^\"]*)\"|'(?P<single>[^']*)')\s*>\s*")
_REFERENCE = re.compile(r"&([A-Za-z_][\w.-]*);")
_PREDEFINED = {"amp", "lt", "gt", "quot", "apos"}
_PLACEHOLDER = re.compile(r"@([A-Z][A-Z0-9_]*)@")


def make_rdfxml_safe(data: bytes, *, max_bytes: int) -> tuple[bytes, list[str]]:
    """Expand the DTD's internal entities and drop the DTD; refuse anything unsafe.

    Returns the document without a DTD (so no XML parser ever sees an entity
    declaration) and the warnings (placeholders replaced).

    Raises
    ------
    BadInput
        Not UTF-8; an external or parameter entity, an entity referring to another, an
        undeclared entity, any other DTD declaration; expansion beyond ``max_bytes`` or
        8 times the input.
    """
    text = _decode(data)
    text = _COMMENT.sub("", text)
    entities: dict[str, str] = {}
    start = text.find("<!DOCTYPE")
    if start >= 0:
        match = _DOCTYPE.match(text, start)
        if match is None:
            raise BadInput("the document's DOCTYPE has an external identifier (SYSTEM or PUBLIC) "
                           "or an unsupported form; uploads may only declare internal entities",
                           code="xml_entities_refused")
        entities = _read_entities(match.group("subset") or "")
        text = text[:start] + text[match.end():]
    if "<!DOCTYPE" in text or "<!ENTITY" in text:
        raise BadInput("the document has more than one DTD", code="xml_entities_refused")
    limit = min(max_bytes, 8 * len(data) + 1_000_000)
    grown = 0

    def expand(match: re.Match) -> str:
        nonlocal grown
        name = match.group(1)
        if name in _PREDEFINED:
            return match.group(0)
        if name not in entities:
            raise BadInput(f"the document uses the undeclared entity &{name};", code="bad_rdf")
        value = entities[name]
        grown += len(value)
        if grown > limit:
            raise BadInput(f"entity expansion would make the document larger than {limit} bytes; "
                           "refused (entity-expansion protection)", code="xml_entities_refused")
        return value

    text = _REFERENCE.sub(expand, text)
    warnings = sorted({f"placeholder @{name}@ left unresolved (a build-time substitution)"
                       for name in _PLACEHOLDER.findall(text)})
    text = _PLACEHOLDER.sub(lambda m: f"unresolved-{m.group(1)}", text)
    return text.encode("utf-8"), warnings


def _read_entities(subset: str) -> dict[str, str]:
    entities: dict[str, str] = {}
    position = 0
    while position < len(subset):
        if subset[position:].strip() == "":
            break
        match = _ENTITY.match(subset, position)
        if match is None:
            declaration = subset[position:].strip()[:80]
            raise BadInput(f"the DTD declares {declaration!r}: only internal general entities with "
                           "a quoted value are accepted (no SYSTEM, PUBLIC, parameter entities, "
                           "ELEMENT or ATTLIST)", code="xml_entities_refused")
        name = match.group("name")
        value = match.group("double") if match.group("double") is not None else match.group("single")
        if "&" in value or "%" in value or "<" in value:
            raise BadInput(f"entity {name!r} refers to another entity or holds markup; nested "
                           "entities are refused (entity-expansion protection)",
                           code="xml_entities_refused")
        entities[name] = value.replace('"', "&quot;").replace("'", "&apos;")
        if len(entities) > MAX_ENTITIES:
            raise BadInput(f"the DTD declares more than {MAX_ENTITIES} entities",
                           code="xml_entities_refused")
        position = match.end()
    return entities


_ENCODING = re.compile(rb"""^<\?xml[^>]*?encoding\s*=\s*["']([A-Za-z0-9._-]+)["']""")


def _decode(data: bytes) -> str:
    """The document as text, decoded as its XML declaration says (UTF-8 by default).

    The result is re-encoded as UTF-8, so the declaration is rewritten to say so.
    """
    data = data.removeprefix(b"\xef\xbb\xbf")
    declared = _ENCODING.match(data)
    encoding = declared.group(1).decode("ascii") if declared else "utf-8"
    try:
        text = data.decode(encoding)
    except LookupError:
        raise BadInput(f"the document declares the unknown encoding {encoding!r}", code="bad_rdf") from None
    except UnicodeDecodeError as error:
        raise BadInput(f"the document is not valid {encoding} text: {error}", code="bad_rdf") from None
    if declared:
        start, end = declared.span(1)
        text = text[:start] + "UTF-8" + text[end:]
    return text


def normalise_iris(text: bytes) -> bytes:
    """Rewrite the RoboEarth-era IRI family to KnowRob's (``ias.cs.tum.edu/kb`` -> ``knowrob.org/kb``).

    Done on the text, before parsing: the old family only ever appears in IRIs and
    prefix declarations of these files, and one C-level replace beats rewriting terms.
    """
    return text.replace(OLD_KB.encode(), NEW_KB.encode())


def parse_srdl(data: bytes, format: str, *, base_iri: str, max_bytes: int,
               limits: DescriptionLimits | None = None) -> tuple[list, list[str]]:
    """Safe, normalised triples of an SRDL document (``format`` ``xml`` or ``turtle``), and warnings.

    RDF/XML is checked for its nesting depth (:func:`kb.robot.limits.check_xml_depth`) once
    its DTD is gone and before it is parsed; either format is parsed up to the triple limit.

    Raises
    ------
    BadInput
        Unsafe entities, not well-formed, does not parse.
    PayloadTooLarge
        Nested too deep, or more triples than ``limits`` allow.
    """
    limits = limits or DescriptionLimits.from_settings()
    warnings: list[str] = []
    if format == "xml":
        data, warnings = make_rdfxml_safe(data, max_bytes=max_bytes)
        check_xml_depth(data, limits)
    triples = parse_rdf(normalise_iris(data), format, base_iri, max_triples=limits.max_triples)
    check_triple_count(len(triples), limits)
    return triples, warnings


# -- the robot model -----------------------------------------------------------------------

@lru_cache(maxsize=1)
def laser_classes() -> frozenset[URIRef]:
    """srdl2-comp:LaserScanner and every class ``ontologies/srdl.ttl`` puts below it."""
    text = resources.files("ontologies").joinpath("srdl.ttl").read_bytes()
    below: dict = defaultdict(set)
    for subject, predicate, obj in parse_rdf(text, "turtle"):
        if predicate == RDFS.subClassOf:
            below[obj].add(subject)
    found = {SRDL2_COMP.LaserScanner}
    frontier = [SRDL2_COMP.LaserScanner]
    while frontier:
        for child in below[frontier.pop()] - found:
            found.add(child)
            frontier.append(child)
    return frozenset(found)


def model_from_srdl(triples: list, *, warnings: list[str] | None = None,
                    limits: DescriptionLimits | None = None) -> RobotModel:
    """Read the robot's links, joints, poses and collision shapes from its SRDL triples.

    Raises
    ------
    BadInput
        No joints or links; a malformed number, or one beyond 1 km (:data:`~kb.robot.model.MAX_MAGNITUDE`);
        the joints do not make one tree (a cycle, two roots, a joint without its links).
    PayloadTooLarge
        More links or joints than ``limits`` allow (the settings' defaults if ``None``).
    """
    warnings = list(warnings or [])
    index: dict = defaultdict(lambda: defaultdict(list))
    # One pass to index the document by predicate; every lookup below is then a dict access.
    for subject, predicate, obj in triples:
        index[predicate][subject].append(obj)
    types = index[RDF.type]
    names = index[SRDL2_COMP.urdfName]

    def name_of(node) -> str:
        values = names.get(node)
        if values:
            return str(values[0])
        text = str(node)
        return re.split(r"[#/]", text)[-1] or text

    joint_nodes = {node: next((JOINT_TYPES_BY_CLASS[c] for c in classes if c in JOINT_TYPES_BY_CLASS), None)
                   for node, classes in types.items()
                   if any(c in JOINT_TYPES_BY_CLASS or c == SRDL2_COMP.UrdfJoint for c in classes)}
    link_nodes = {node for node, classes in types.items() if SRDL2_COMP.UrdfLink in classes}
    link_nodes.update(index[SRDL2_COMP.succeedingJoint])
    for joint in joint_nodes:
        link_nodes.update(index[SRDL2_COMP.succeedingLink].get(joint, ()))
    if not joint_nodes and not link_nodes:
        raise BadInput("the description has no srdl2-comp:UrdfLink and no URDF joint: it is not "
                       "an SRDL robot description", code="bad_srdl")
    check_counts(len(link_nodes), len(joint_nodes), limits or DescriptionLimits.from_settings())

    lasers = laser_classes()
    links: dict[str, Link] = {}
    link_name: dict = {}
    for node in sorted(link_nodes, key=str):
        name = name_of(node)
        if name in links:
            raise BadInput(f"two links are named {name!r} ({links[name].iri} and {node})", code="bad_srdl")
        link = Link(name, iri=str(node), is_laser=any(c in lasers for c in types.get(node, ())))
        _sensor(index, node, link)
        link.shapes = _shapes(index, node, name, warnings)
        links[name] = link
        link_name[node] = name
    # A laser component that is not itself a link but names one (KnowRob's compositions).
    for node, classes in types.items():
        if node not in link_nodes and any(c in lasers for c in classes):
            targets = (index[SRDL2_COMP.baseLinkOfComposition].get(node, [])
                       + index[SRDL2_COMP.endLinkOfComposition].get(node, []))
            for target in targets:
                if target in link_name:
                    links[link_name[target]].is_laser = True
            for value in names.get(node, []):
                if str(value) in links:
                    links[str(value)].is_laser = True

    parent_of: dict = {}
    for link, joints in index[SRDL2_COMP.succeedingJoint].items():
        for joint in joints:
            if joint in joint_nodes:
                if joint in parent_of and parent_of[joint] != link:
                    raise BadInput(f"joint {name_of(joint)!r} follows two links, {name_of(parent_of[joint])!r} "
                                   f"and {name_of(link)!r}", code="bad_robot")
                parent_of[joint] = link
    event_pose = {}
    acted_on = index[KNOWROB.objectActedOn]
    occurs_at = index[KNOWROB.eventOccursAt]
    for event, objects in acted_on.items():
        for obj in objects:
            if obj in joint_nodes and occurs_at.get(event):
                event_pose.setdefault(obj, occurs_at[event][0])

    joints: dict[str, Joint] = {}
    for node, kind in sorted(joint_nodes.items(), key=lambda item: str(item[0])):
        name = name_of(node)
        if kind is None:
            warnings.append(f"joint {name!r} is only typed srdl2-comp:UrdfJoint; read as fixed")
            kind = "fixed"
        children = index[SRDL2_COMP.succeedingLink].get(node, [])
        if node not in parent_of:
            raise BadInput(f"joint {name!r} has no parent link (no link names it with "
                           "srdl2-comp:succeedingJoint)", code="bad_robot")
        if len(children) != 1:
            raise BadInput(f"joint {name!r} has {len(children)} child links (srdl2-comp:succeedingLink); "
                           "a joint has exactly one", code="bad_robot")
        matrix_node = (index[KNOWROB.orientation].get(node) or [None])[0] or event_pose.get(node)
        origin = _matrix(index, matrix_node, f"joint {name!r}", warnings) if matrix_node is not None else None
        if name in joints:
            raise BadInput(f"two joints are named {name!r}", code="bad_srdl")
        joint = Joint(name, kind, link_name[parent_of[node]], link_name[children[0]], origin, iri=str(node))
        axis = [_float(index, node, RE["axis" + a], f"joint {name!r}") for a in "XYZ"]
        if kind in ("revolute", "continuous", "prismatic") and all(v is not None for v in axis):
            vector = np.array(axis)
            length = float(np.linalg.norm(vector))
            if length < 1e-12:
                raise BadInput(f"joint {name!r} has a zero axis", code="bad_srdl")
            joint.axis = vector / length
        joint.lower = _float(index, node, RE.lowerLimit, f"joint {name!r}")
        joint.upper = _float(index, node, RE.upperLimit, f"joint {name!r}")
        if (joint.lower is None) != (joint.upper is None):
            joint.lower = joint.upper = None
        mimic = index[RE.mimicJoint].get(node)
        if mimic:
            joint.mimic = name_of(mimic[0])
            joint.mimic_multiplier = _float(index, node, RE.mimicMultiplier, name) or 1.0
            joint.mimic_offset = _float(index, node, RE.mimicOffset, name) or 0.0
        joints[name] = joint

    robot_iri, robot_name = _robot_individual(index, types, joint_nodes, link_nodes, name_of)
    model = RobotModel(robot_name, links, joints, robot_iri=robot_iri, srdl=triples, warnings=warnings)
    if not model.robot_iri:
        model.robot_iri = model.links[model.root].iri
        model.warnings.append("the description names no robot individual (one whose "
                              "srdl2-comp:succeedingLink is the root link); using the root link's IRI")
    return model


def _robot_individual(index, types, joint_nodes, link_nodes, name_of) -> tuple[str, str]:
    # KnowRob's robots name their root link with srdl2-comp:succeedingLink.
    candidates = sorted((node for node in index[SRDL2_COMP.succeedingLink]
                         if node not in joint_nodes and node not in link_nodes), key=str)
    if not candidates:
        candidates = sorted((node for node, classes in types.items() if KNOWROB.Robot in classes), key=str)
    if not candidates:
        ontologies = sorted((node for node, classes in types.items() if OWL.Ontology in classes), key=str)
        name = name_of(ontologies[0]).removesuffix(".owl") if ontologies else "robot"
        return "", name
    node = candidates[0]
    labels = index[SRDL2_COMP.urdfName].get(node) or index[RDFS.label].get(node) \
        or index[SKOS.prefLabel].get(node)
    return str(node), str(labels[0]) if labels else name_of(node)


def _sensor(index, node, link: Link) -> None:
    """The sensor urdf2srdl recorded on a link (``re:RangeSensor``, ``re:DepthCamera``, a
    Gazebo scanner's ``re:sensorEvidence``)."""
    classes = index[RDF.type].get(node, ())
    evidence = index[RE.sensorEvidence].get(node)
    note = str(evidence[0]) if evidence else ""
    if RE.RangeSensor in classes:
        link.sensor, link.sensor_note, link.is_laser = "range", note or "typed re:RangeSensor", False
    elif RE.DepthCamera in classes:
        link.sensor, link.sensor_note = "depth_camera", note or "typed re:DepthCamera"
    elif link.is_laser and note:
        link.sensor, link.sensor_note = "scanner", note


def _shapes(index, node, link: str, warnings: list[str]) -> list[Shape]:
    shapes = []
    for shape_node in index[RE.collisionShape].get(node, []):
        where = f"collision shape {shape_node} of link {link!r}"
        kind = str((index[RE.shapeKind].get(shape_node) or ["mesh"])[0])
        matrix_node = (index[KNOWROB.orientation].get(shape_node) or [None])[0]
        origin = _matrix(index, matrix_node, where, warnings) if matrix_node is not None else np.eye(4)
        if origin is None:
            origin = np.eye(4)
        shape = Shape(kind, origin, iri=str(shape_node))
        shape.mesh = str((index[SRDL2_COMP.mesh_filename].get(shape_node) or [""])[0]) or None
        bounds = [_float(index, shape_node, RE[f"{end}{axis}"], where)
                  for end in ("min", "max") for axis in "XYZ"]
        if all(value is not None for value in bounds):
            shape.box_min, shape.box_max = np.array(bounds[:3]), np.array(bounds[3:])
            shape.points = _vertices(index, shape_node, where)
        else:
            size = _primitive_size(index, shape_node, kind, where)
            box = shape_box(kind, size) if size is not None else None
            if box is not None:
                shape.box_min, shape.box_max = box
                shape.size = size
            # else: an unknown extent, which robot_info reports once for all such links
        shapes.append(shape)
    if shapes:
        return shapes
    # KnowRob's own files put the geometry on the link, with no pose: at the link frame.
    for kind in ("box", "cylinder"):
        for size in _primitive_sizes(index, node, kind, f"link {link!r}"):
            shape = Shape(kind, np.eye(4), size)
            shape.box_min, shape.box_max = shape_box(kind, size)
            shapes.append(shape)
    meshes = index[SRDL2_COMP.mesh_filename].get(node, []) or index[KNOWROB.pathToCadModel].get(node, [])
    if meshes and not shapes:
        # KnowRob gives no mesh extents: unknown, reported once by robot_info.
        shapes.append(Shape("mesh", np.eye(4), mesh=str(meshes[0])))
    return shapes


def _vertices(index, node, where: str) -> np.ndarray | None:
    """A mesh's ``re:meshVertices``, or ``None`` (not stored, or not x y z triples of numbers)."""
    values = index[RE.meshVertices].get(node)
    if not values:
        return None
    try:
        numbers = np.array(str(values[0]).split(), dtype=float)
    except ValueError:
        return None
    if len(numbers) == 0 or len(numbers) % 3 or not np.isfinite(numbers).all():
        return None
    return numbers.reshape(-1, 3)


def _primitive_size(index, node, kind, where):
    sizes = _primitive_sizes(index, node, kind, where)
    return sizes[0] if sizes else None


def _primitive_sizes(index, node, kind, where) -> list[tuple[float, ...]]:
    if kind == "box":
        sizes = []
        for value in index[SRDL2_COMP.box_size].get(node, []):
            parts = str(value).split()
            if len(parts) != 3:
                raise BadInput(f"{where}: box_size {str(value)!r} is not three numbers", code="bad_srdl")
            sizes.append(tuple(_finite(part, where) for part in parts))
        return sizes
    if kind == "cylinder":
        radius = _float(index, node, SRDL2_COMP.cylinder_radius, where)
        length = _float(index, node, SRDL2_COMP.cylinder_length, where)
        return [(radius, length)] if radius is not None and length is not None else []
    if kind == "sphere":
        radius = _float(index, node, KNOWROB.radius, where)
        return [(radius,)] if radius is not None else []
    return []


def _matrix(index, node, where: str, warnings: list[str]) -> np.ndarray | None:
    values = []
    for entry in MATRIX_ENTRIES:
        found = index[entry].get(node)
        if not found:
            warnings.append(f"{where}: matrix {node} has no {entry.split('#')[-1]}; its pose is unknown")
            return None
        values.append(_finite(found[0], f"{where}: matrix {node} {entry.split('#')[-1]}"))
    return np.array(values).reshape(4, 4)


def _float(index, node, predicate, where: str) -> float | None:
    found = index[predicate].get(node)
    return _finite(found[0], f"{where} {predicate.split('#')[-1]}") if found else None


def _finite(value, where: str) -> float:
    # The datatype is ignored on purpose: KnowRob writes numbers as xsd:double, as
    # qudt-unit:Kilogram, or as plain strings.
    return description_number(str(value) if isinstance(value, Literal) else value, where, "bad_srdl")
