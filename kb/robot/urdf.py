"""URDF -> robot model -> SRDL.

:func:`read_urdf` reads a URDF document (untrusted: no DTD entity is ever expanded) into
a :class:`~kb.robot.model.RobotModel`; :func:`srdl_triples` writes a model as SRDL in
KnowRob's vocabulary, in the Proprioception form KnowRob's own files use (one
``knowrob:RotationMatrix3D`` per joint, ``relativeTo`` its parent joint's matrix);
:func:`urdf_to_srdl` does both and serialises RDF/XML.

Mesh extents are computed at conversion time when the mesh file can be found, and only
then: an upload without a folder never touches the file system.
"""

from __future__ import annotations

import math
import re
import urllib.parse
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from defusedxml import DefusedXmlException
from defusedxml import ElementTree as SafeElementTree
from rdflib import Graph, Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS, XSD

from kb.errors import BadInput
from kb.robot.limits import (DescriptionLimits, check_chain_cost, check_counts, check_triple_count,
                             check_xml_depth, model_chain_edges)
from kb.robot.model import JOINT_TYPES, MAX_MAGNITUDE, Joint, Link, RobotModel, Shape, shape_box, transform
from kb.literals import double
from kb.vocab import KNOWROB, MATRIX_ENTRIES, RE, SRDL2_COMP

#: SRDL class of each URDF joint type.
JOINT_CLASSES = {
    "fixed": SRDL2_COMP.FixedUrdfJoint,
    "revolute": SRDL2_COMP.RevoluteUrdfJoint,
    "continuous": SRDL2_COMP.ContinuousUrdfJoint,
    "prismatic": SRDL2_COMP.PrismaticUrdfJoint,
    "floating": SRDL2_COMP.FloatingUrdfJoint,
    "planar": SRDL2_COMP.PlanarUrdfJoint,
}
#: Gazebo sensor types that are laser scanners (``<gazebo reference=...><sensor type=...>``).
_LASER_SENSOR_TYPES = {"ray", "gpu_ray", "lidar", "gpu_lidar"}
# Stricter than kinematics.LASER_NAME on purpose: this one types a link as a laser scanner
# in the SRDL, where an IR "range" sensor or a laser's mount would be a false statement;
# that one only picks candidates for the base laser, which the other rules then narrow.
_LASER_NAME = re.compile(r"laser|lidar|hokuyo|sick|scan", re.IGNORECASE)


def read_urdf(data: bytes, *, source: Path | None = None,
              package_paths: Mapping[str, Path] | None = None,
              base_iri: str | None = None, limits: DescriptionLimits | None = None) -> RobotModel:
    """Read a URDF document into a validated robot model with its SRDL.

    Parameters
    ----------
    data:
        The URDF's bytes.
    source:
        The file it was read from; mesh files are looked for beside it and in its parent
        folders. ``None`` (an upload): meshes are never looked for, their extents are unknown.
    package_paths:
        ``package://NAME/...`` -> the folder of package NAME.
    base_iri:
        Namespace of the SRDL individuals (default ``http://knowrob.org/kb/NAME.owl#``).
    limits:
        What the document may cost (the settings' defaults if ``None``).

    Raises
    ------
    BadInput
        Not XML, declares entities, not a ``<robot>``, a missing or malformed attribute or
        number (named; every number finite and within 1 km), or the joints do not make one tree.
    PayloadTooLarge
        Nested deeper, or more links, joints or SRDL triples, than ``limits`` allow.
    """
    limits = limits or DescriptionLimits.from_settings()
    root = parse_urdf_document(data, limits)
    check_counts(len(root.findall("link")), len(root.findall("joint")), limits)
    name = root.get("name") or "robot"
    warnings: list[str] = []
    unreadable: list[str] = []

    links: dict[str, Link] = {}
    for element in root.findall("link"):
        link_name = _required(element, "name", "a <link>")
        if link_name in links:
            raise BadInput(f"two links are named {link_name!r}", code="bad_urdf")
        link = Link(link_name)
        for index, collision in enumerate(element.findall("collision")):
            shape = _read_shape(collision, f"collision {index} of link {link_name!r}", source,
                                package_paths or {}, unreadable)
            if shape is not None:
                link.shapes.append(shape)
        links[link_name] = link

    # Typed as laser scanners: links named as one (not a mount, not an IR "range" sensor)
    # and links carrying a Gazebo ray sensor.
    for link in links.values():
        if _LASER_NAME.search(link.name) and "mount" not in link.name.lower():
            link.is_laser = True
    for gazebo in root.findall("gazebo"):
        reference = gazebo.get("reference")
        if reference in links and any(sensor.get("type") in _LASER_SENSOR_TYPES
                                      for sensor in gazebo.iter("sensor")):
            links[reference].is_laser = True

    if unreadable:
        listed = ", ".join(unreadable[:5]) + (", ..." if len(unreadable) > 5 else "")
        warnings.append(f"{len(unreadable)} collision mesh(es) could not be found or read ({listed}); "
                        "their extent is unknown and left out of the bounding box"
                        + ("" if source is not None else " (an upload's meshes are never looked for)"))
    joints: dict[str, Joint] = {}
    # Only <robot>'s own <joint> children: <transmission> elements nest <joint name=...>
    # references (and old PR2 files nest whole "screw" joints there).
    for element in root.findall("joint"):
        joint = _read_joint(element)
        if joint.name in joints:
            raise BadInput(f"two joints are named {joint.name!r}", code="bad_urdf")
        joints[joint.name] = joint

    model = RobotModel(name, links, joints, warnings=warnings)
    # Before the SRDL is written: its size, and the reasoner's work, grow with the chain.
    check_chain_cost(model_chain_edges(model), limits)
    namespace = base_iri or default_base_iri(name)
    assign_iris(model, namespace)
    model.srdl = srdl_triples(model, namespace)
    check_triple_count(len(model.srdl), limits)
    return model


def parse_urdf_document(data: bytes, limits: DescriptionLimits | None = None):
    """The ``<robot>`` element of a URDF document, parsed safely (no entity is ever expanded).

    Its nesting depth is checked first, by a streaming pass that builds nothing
    (:func:`kb.robot.limits.check_xml_depth`).

    Raises
    ------
    BadInput
        Not well-formed XML (``bad_urdf``), entities or external references
        (``xml_entities_refused``), a root element other than ``<robot>`` (``bad_urdf``).
    PayloadTooLarge
        Elements nested deeper than ``limits`` allow (``xml_too_deep``).
    """
    check_xml_depth(data, limits or DescriptionLimits.from_settings(), what="the URDF", malformed="bad_urdf")
    try:
        root = SafeElementTree.fromstring(data, forbid_dtd=False, forbid_entities=True,
                                          forbid_external=True)
    except DefusedXmlException as error:
        raise BadInput(f"the URDF was refused: it declares XML entities or external references "
                       f"({type(error).__name__}), which an upload may not use",
                       code="xml_entities_refused") from None
    except SafeElementTree.ParseError as error:
        raise BadInput(f"the URDF is not well-formed XML: {error}", code="bad_urdf") from None
    # A URDF in an XML namespace (some exporters write one) reads like one without.
    for element in root.iter():
        if isinstance(element.tag, str) and element.tag.startswith("{"):
            element.tag = element.tag.split("}", 1)[1]
    if root.tag != "robot":
        raise BadInput(f"a URDF's root element is <robot>, not <{root.tag}>", code="bad_urdf")
    return root


def default_base_iri(robot_name: str) -> str:
    """KnowRob's convention: ``http://knowrob.org/kb/NAME.owl#``."""
    return f"http://knowrob.org/kb/{_local(robot_name)}.owl#"


def assign_iris(model: RobotModel, namespace: str) -> None:
    """Name the robot, its links, joints and shapes as KnowRob's converter does (``robot_link``)."""
    prefix = namespace + _local(model.name) + "_"
    model.robot_iri = namespace + _local(model.name) + "_robot1"
    for link in model.links.values():
        link.iri = prefix + _local(link.name)
        for index, shape in enumerate(link.shapes):
            shape.iri = f"{prefix}{_local(link.name)}_collision{index}"
    for joint in model.joints.values():
        # URDF lets a joint and a link share a name; IRIs may not.
        clash = joint.name in model.links
        joint.iri = prefix + ("joint_" if clash else "") + _local(joint.name)


def srdl_triples(model: RobotModel, namespace: str) -> list:
    """The model as SRDL triples (rdflib terms), KnowRob's Proprioception form."""
    triples: list = []
    add = triples.append
    ontology = URIRef(namespace.rstrip("#"))
    add((ontology, RDF.type, OWL.Ontology))
    add((ontology, RDFS.comment, Literal(f"SRDL of {model.name}, converted from URDF by roboearth urdf2srdl")))
    robot = URIRef(model.robot_iri)
    add((robot, RDF.type, KNOWROB.Robot))
    add((robot, SRDL2_COMP.urdfName, Literal(model.name)))
    add((robot, RDFS.label, Literal(model.name)))
    add((robot, SRDL2_COMP.succeedingLink, URIRef(model.links[model.root].iri)))
    matrix_of = {name: URIRef(f"{namespace}RotationMatrix3D_{_local(model.name)}_{_local(name)}")
                 for name in model.joints}

    for link in model.links.values():
        subject = URIRef(link.iri)
        add((subject, RDF.type, SRDL2_COMP.UrdfLink))
        if link.is_laser:
            add((subject, RDF.type, SRDL2_COMP.LaserScanner))
        add((subject, SRDL2_COMP.urdfName, Literal(link.name)))
        for joint_name in model.child_joints[link.name]:
            add((subject, SRDL2_COMP.succeedingJoint, URIRef(model.joints[joint_name].iri)))
        for shape in link.shapes:
            node = URIRef(shape.iri)
            add((subject, RE.collisionShape, node))
            add((node, RDF.type, RE.CollisionShape))
            add((node, RE.shapeKind, Literal(shape.kind)))
            if shape.kind == "box":
                add((node, SRDL2_COMP.box_size, Literal(" ".join(_format(v) for v in shape.size))))
            elif shape.kind == "cylinder":
                add((node, SRDL2_COMP.cylinder_radius, double(shape.size[0])))
                add((node, SRDL2_COMP.cylinder_length, double(shape.size[1])))
            elif shape.kind == "sphere":
                add((node, KNOWROB.radius, double(shape.size[0])))
            else:
                add((node, SRDL2_COMP.mesh_filename, Literal(shape.mesh)))
                add((node, RE.meshScale, Literal(" ".join(_format(v) for v in shape.size))))
            if shape.box_min is not None:
                for axis, low, high in zip("XYZ", shape.box_min, shape.box_max):
                    add((node, RE["min" + axis], double(low)))
                    add((node, RE["max" + axis], double(high)))
            shape_matrix = URIRef(f"{shape.iri}_pose")
            add((node, KNOWROB.orientation, shape_matrix))
            _add_matrix(triples, shape_matrix, shape.origin)

    for joint in model.joints.values():
        subject = URIRef(joint.iri)
        add((subject, RDF.type, JOINT_CLASSES[joint.type]))
        add((subject, SRDL2_COMP.urdfName, Literal(joint.name)))
        add((subject, SRDL2_COMP.succeedingLink, URIRef(model.links[joint.child].iri)))
        if joint.axis is not None and joint.type != "fixed":
            for axis, value in zip("XYZ", joint.axis):
                add((subject, RE["axis" + axis], double(value)))
        if joint.lower is not None:
            add((subject, RE.lowerLimit, double(joint.lower)))
        if joint.upper is not None:
            add((subject, RE.upperLimit, double(joint.upper)))
        if joint.mimic is not None and joint.mimic in model.joints:
            add((subject, RE.mimicJoint, URIRef(model.joints[joint.mimic].iri)))
            add((subject, RE.mimicMultiplier, double(joint.mimic_multiplier)))
            add((subject, RE.mimicOffset, double(joint.mimic_offset)))
        matrix = matrix_of[joint.name]
        event = URIRef(f"{namespace}Proprioception_{_local(model.name)}_{_local(joint.name)}")
        add((event, RDF.type, KNOWROB.Proprioception))
        add((event, KNOWROB.objectActedOn, subject))
        add((event, KNOWROB.eventOccursAt, matrix))
        _add_matrix(triples, matrix, joint.origin)
        parent_joint = model.parent_joint.get(joint.parent)
        if parent_joint is not None:
            add((matrix, KNOWROB.relativeTo, matrix_of[parent_joint]))
    return triples


def urdf_to_srdl(data: bytes, *, source: Path | None = None,
                 package_paths: Mapping[str, Path] | None = None,
                 base_iri: str | None = None) -> tuple[bytes, RobotModel]:
    """Convert a URDF to SRDL RDF/XML (loadable by rdflib and pyoxigraph); also return the model."""
    model = read_urdf(data, source=source, package_paths=package_paths, base_iri=base_iri)
    graph = Graph()
    for prefix, namespace in (("knowrob", KNOWROB), ("srdl2-comp", SRDL2_COMP), ("re", RE),
                              ("owl", OWL), ("xsd", XSD)):
        graph.bind(prefix, namespace)
    graph.addN((s, p, o, graph) for s, p, o in model.srdl)
    return graph.serialize(format="xml", encoding="utf-8"), model


# -- reading elements -----------------------------------------------------------------------

def _read_joint(element) -> Joint:
    name = _required(element, "name", "a <joint>")
    where = f"joint {name!r}"
    kind = _required(element, "type", where)
    if kind not in JOINT_TYPES:
        raise BadInput(f"{where} has type {kind!r}; URDF joint types are {', '.join(JOINT_TYPES)}",
                       code="bad_urdf")
    parent = element.find("parent")
    child = element.find("child")
    if parent is None or child is None:
        raise BadInput(f"{where} needs a <parent link=...> and a <child link=...>", code="bad_urdf")
    origin = _read_origin(element.find("origin"), where)
    axis = None
    if kind != "fixed":
        axis_element = element.find("axis")
        axis = _numbers(axis_element.get("xyz", "1 0 0") if axis_element is not None else "1 0 0",
                        3, f"{where} <axis xyz>")
        length = float(np.linalg.norm(axis))
        if kind in ("revolute", "continuous", "prismatic") and length < 1e-12:
            raise BadInput(f"{where} has a zero axis", code="bad_urdf")
        axis = axis / length if length else axis
    lower = upper = None
    limit = element.find("limit")
    if kind in ("revolute", "prismatic") and limit is not None:
        # URDF: lower and upper default to 0 when <limit> leaves them out.
        lower = _number(limit.get("lower", "0"), f"{where} <limit lower>")
        upper = _number(limit.get("upper", "0"), f"{where} <limit upper>")
        if lower > upper:
            raise BadInput(f"{where} has lower limit {lower} above its upper limit {upper}",
                           code="bad_urdf")
    joint = Joint(name, kind, _required(parent, "link", f"{where} <parent>"),
                  _required(child, "link", f"{where} <child>"), origin, axis, lower, upper)
    mimic = element.find("mimic")
    if mimic is not None:
        joint.mimic = _required(mimic, "joint", f"{where} <mimic>")
        joint.mimic_multiplier = _number(mimic.get("multiplier", "1"),
                                         f"{where} <mimic multiplier>")
        joint.mimic_offset = _number(mimic.get("offset", "0"), f"{where} <mimic offset>")
    return joint


def _read_shape(collision, where: str, source: Path | None, package_paths: Mapping[str, Path],
                unreadable: list[str]) -> Shape | None:
    geometry = collision.find("geometry")
    if geometry is None or len(geometry) == 0:
        raise BadInput(f"{where} has no <geometry>", code="bad_urdf")
    element = geometry[0]
    origin = _read_origin(collision.find("origin"), where)
    kind = element.tag
    if kind == "box":
        size = tuple(_numbers(_required(element, "size", f"{where} <box>"), 3, f"{where} <box size>"))
    elif kind == "cylinder":
        size = (_number(_required(element, "radius", f"{where} <cylinder>"), f"{where} radius"),
                _number(_required(element, "length", f"{where} <cylinder>"), f"{where} length"))
    elif kind == "sphere":
        size = (_number(_required(element, "radius", f"{where} <sphere>"), f"{where} radius"),)
    elif kind == "mesh":
        filename = _required(element, "filename", f"{where} <mesh>")
        scale = tuple(_numbers(element.get("scale", "1 1 1"), 3, f"{where} <mesh scale>"))
        shape = Shape("mesh", origin, scale, filename)
        path = find_mesh(filename, source, package_paths)
        extent = read_mesh_extent(path) if path is not None else None
        if extent is None:
            unreadable.append(filename)
        else:
            low, high = extent[0] * scale, extent[1] * scale
            shape.box_min, shape.box_max = np.minimum(low, high), np.maximum(low, high)
        return shape
    else:
        raise BadInput(f"{where} has unknown geometry <{kind}>", code="bad_urdf")
    shape = Shape(kind, origin, size)
    shape.box_min, shape.box_max = shape_box(kind, size)
    return shape


def _read_origin(element, where: str) -> np.ndarray:
    if element is None:
        return np.eye(4)
    xyz = _numbers(element.get("xyz", "0 0 0"), 3, f"{where} <origin xyz>")
    rpy = _numbers(element.get("rpy", "0 0 0"), 3, f"{where} <origin rpy>")
    return transform(xyz, rpy)


def _required(element, attribute: str, where: str) -> str:
    value = element.get(attribute)
    if value is None or not value.strip():
        raise BadInput(f"{where} needs a {attribute!r} attribute", code="bad_urdf")
    return value.strip()


def _numbers(text: str, count: int, where: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != count:
        raise BadInput(f"{where} needs {count} numbers, got {text!r}", code="bad_urdf")
    return np.array([_number(part, where) for part in parts])


def _format(value: float) -> str:
    return repr(float(value))


def _number(value: str, where: str) -> float:
    """Parse a finite number within :data:`~kb.robot.model.MAX_MAGNITUDE`; the error names ``where``."""
    try:
        number = float(value)
    except ValueError:
        raise BadInput(f"{where} is not a number: {value!r}", code="bad_urdf") from None
    if not math.isfinite(number):
        raise BadInput(f"{where} is not finite: {value!r}", code="bad_urdf")
    if abs(number) > MAX_MAGNITUDE:
        raise BadInput(f"{where} is {value!r}, beyond {MAX_MAGNITUDE:g} (1 km, or 1000 rad): no part "
                       "of a robot is that large", code="bad_urdf")
    return number



def _add_matrix(triples: list, subject: URIRef, matrix: np.ndarray) -> None:
    triples.append((subject, RDF.type, KNOWROB.RotationMatrix3D))
    for predicate, value in zip(MATRIX_ENTRIES, matrix.reshape(-1)):
        # Round away float noise (cos(pi/2) = 6e-17) so files read as their authors wrote them.
        triples.append((subject, predicate, double(round(float(value), 12) + 0.0)))


_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


def _local(name: str) -> str:
    """A URDF name as an IRI local name: unsafe characters percent-encoded (``${namespace}``)."""
    return _UNSAFE.sub(lambda match: urllib.parse.quote(match.group(0), safe=""), name) or "_"


# -- meshes -----------------------------------------------------------------------------

def find_mesh(filename: str, source: Path | None, package_paths: Mapping[str, Path]) -> Path | None:
    """The file a mesh reference names, or ``None``.

    ``package://NAME/REST`` resolves through ``package_paths[NAME]``, else by finding REST
    under the URDF's folder or one of its parents (a package's root is often the folder
    above ``urdf/``). ``file://`` and relative paths are tried beside the URDF. Without a
    ``source`` only ``package_paths`` are used.
    """
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://"):].partition("/")
        candidates = []
        if package in package_paths:
            candidates.append(Path(package_paths[package]) / rest)
        if source is not None:
            candidates.extend(folder / rest for folder in Path(source).resolve().parents)
    elif source is None:
        return None
    elif filename.startswith("file://"):
        candidates = [Path(urllib.parse.unquote(filename[len("file://"):]))]
    else:
        candidates = [Path(source).resolve().parent / filename]
    if any(part == ".." for part in Path(filename.split("://")[-1]).parts):
        return None
    return next((path for path in candidates if path.is_file()), None)


def read_mesh_extent(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The axis-aligned box of a mesh's vertices in its own frame: STL (binary or ASCII) or OBJ.

    ``None`` for other formats or an unreadable file.
    """
    try:
        data = path.read_bytes()
    except OSError:
        return None
    suffix = path.suffix.lower()
    vertices = None
    if suffix == ".stl":
        vertices = _stl_vertices(data)
    elif suffix == ".obj":
        rows = re.findall(rb"^v\s+(\S+)\s+(\S+)\s+(\S+)", data, flags=re.MULTILINE)
        vertices = np.array(rows, dtype=float) if rows else None
    if vertices is None or len(vertices) == 0 or not np.isfinite(vertices).all():
        return None
    return vertices.min(axis=0), vertices.max(axis=0)


def _stl_vertices(data: bytes) -> np.ndarray | None:
    if len(data) >= 84:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * count:
            # Binary STL: per triangle a normal, three vertices (float32) and 2 attribute bytes.
            record = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
            triangles = np.frombuffer(data, dtype=record, count=count, offset=84)
            return triangles["vertices"].reshape(-1, 3).astype(float)
    rows = re.findall(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)", data)
    try:
        return np.array(rows, dtype=float) if rows else None
    except ValueError:
        return None
