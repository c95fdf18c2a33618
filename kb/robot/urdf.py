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
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from defusedxml import DefusedXmlException
from defusedxml import ElementTree as SafeElementTree
from rdflib import Graph, Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS, XSD

from kb.errors import BadInput
from kb.robot.limits import (DescriptionLimits, check_chain_cost, check_counts, check_triple_count,
                             check_xml_depth, model_chain_edges)
from kb.robot.meshes import MeshUnreadable, distinct_vertices, read_mesh_vertices
from kb.robot.model import (JOINT_TYPES, Joint, Link, RobotModel, Shape, description_number, shape_box,
                            transform)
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
#: Gazebo sensor types that cast rays (``<gazebo reference=...><sensor type=...>``): scanners
#: when they sweep many samples over a wide angle, range sensors when they cast one or a few.
_RAY_SENSOR_TYPES = {"ray", "gpu_ray", "lidar", "gpu_lidar"}
#: Gazebo sensor types that measure one distance.
_RANGE_SENSOR_TYPES = {"sonar", "range"}
#: Gazebo sensor types of depth cameras (whose laser frames are virtual).
_DEPTH_SENSOR_TYPES = {"depth", "depth_camera", "rgbd_camera", "rgbd", "openni"}
#: A ray sensor with fewer horizontal samples than this, or over an angle narrower than
#: :data:`NARROW_ANGLE` radians, is a range sensor (Gazebo models sonars as ``ray`` sensors:
#: 1 to 10 samples over a few degrees; a planar scanner sweeps hundreds over 90 to 360 degrees).
MIN_SCANNER_SAMPLES = 10
NARROW_ANGLE = math.radians(30)
#: Mesh vertices kept per shape in the SRDL (``re:meshVertices``); beyond, only its box.
MAX_STORED_VERTICES = 2048
#: Finds a mesh reference's file (``package://...`` or a path), or ``None``.
MeshResolver = Callable[[str], Path | None]
# Stricter than kinematics.LASER_NAME on purpose: this one types a link as a laser scanner
# in the SRDL, where an IR "range" sensor or a laser's mount would be a false statement;
# that one only picks candidates for the base laser, which the other rules then narrow.
_LASER_NAME = re.compile(r"laser|lidar|hokuyo|sick|scan", re.IGNORECASE)


def read_urdf(data: bytes, *, source: Path | None = None,
              package_paths: Mapping[str, Path] | None = None,
              base_iri: str | None = None, meshes: MeshResolver | None = None,
              limits: DescriptionLimits | None = None) -> RobotModel:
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
    meshes:
        Finds mesh files instead of ``source`` and ``package_paths`` (an uploaded package's
        files, :func:`kb.robot.packages.PackageTree.find_mesh`).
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
    mesh_cache: dict[Path, np.ndarray] = {}  # one read per file: PR2 names its caster mesh 4 times
    if meshes is None and (source is not None or package_paths):
        def meshes(filename: str) -> Path | None:
            return find_mesh(filename, source, package_paths or {})

    links: dict[str, Link] = {}
    for element in root.findall("link"):
        link_name = _required(element, "name", "a <link>")
        if link_name in links:
            raise BadInput(f"two links are named {link_name!r}", code="bad_urdf")
        link = Link(link_name)
        for index, collision in enumerate(element.findall("collision")):
            shape = _read_shape(collision, f"collision {index} of link {link_name!r}", meshes,
                                unreadable, mesh_cache)
            if shape is not None:
                link.shapes.append(shape)
        links[link_name] = link

    # Typed as laser scanners: links named as one (not a mount, not an IR "range" sensor)
    # and links carrying a Gazebo scanner; Gazebo's sonars and depth cameras told apart.
    for link in links.values():
        if _LASER_NAME.search(link.name) and "mount" not in link.name.lower():
            link.is_laser = True
    for gazebo in root.findall("gazebo"):
        reference = gazebo.get("reference")
        if reference in links:
            for sensor in gazebo.iter("sensor"):
                _read_gazebo_sensor(sensor, links[reference])

    if unreadable:
        files = list(dict.fromkeys(unreadable))  # a mesh is often named by several links
        listed = "; ".join(files[:5]) + ("; ..." if len(files) > 5 else "")
        warnings.append(f"{len(unreadable)} collision mesh(es) could not be found or read ({listed}); "
                        "their extent is unknown and left out of the bounding box"
                        + ("" if meshes is not None else
                           " (no mesh was looked for: upload the description as a package ZIP with its "
                           "meshes, or give --package-path)"))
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
        if link.sensor is not None:
            add((subject, RDF.type, _SENSOR_CLASSES[link.sensor]))
            add((subject, RE.sensorEvidence, Literal(link.sensor_note)))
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
                if shape.points is not None and len(shape.points) <= MAX_STORED_VERTICES:
                    add((node, RE.meshVertices, Literal(" ".join(_format(v) for v in shape.points.reshape(-1)))))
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
                 base_iri: str | None = None, meshes: MeshResolver | None = None) -> tuple[bytes, RobotModel]:
    """Convert a URDF to SRDL RDF/XML (loadable by rdflib and pyoxigraph); also return the model."""
    model = read_urdf(data, source=source, package_paths=package_paths, base_iri=base_iri, meshes=meshes)
    return srdl_document(model), model


def srdl_document(model: RobotModel) -> bytes:
    """A robot model's SRDL as RDF/XML (loadable by rdflib and pyoxigraph)."""
    graph = Graph()
    for prefix, namespace in (("knowrob", KNOWROB), ("srdl2-comp", SRDL2_COMP), ("re", RE),
                              ("owl", OWL), ("xsd", XSD)):
        graph.bind(prefix, namespace)
    graph.addN((s, p, o, graph) for s, p, o in model.srdl)
    return graph.serialize(format="xml", encoding="utf-8")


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


def _read_shape(collision, where: str, meshes: MeshResolver | None,
                unreadable: list[str], mesh_cache: dict) -> Shape | None:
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
        path = meshes(filename) if meshes is not None else None
        if meshes is not None and path is None:
            unreadable.append(f"{filename} (not found)")
        elif path is not None:
            try:
                if path not in mesh_cache:
                    mesh_cache[path] = read_mesh_vertices(path)
                shape.points = distinct_vertices(mesh_cache[path] * np.asarray(scale))
            except MeshUnreadable as error:
                unreadable.append(f"{filename} ({error})")
            else:
                shape.box_min, shape.box_max = shape.points.min(axis=0), shape.points.max(axis=0)
        else:
            unreadable.append(filename)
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
    return description_number(value, where, "bad_urdf")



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
    """The axis-aligned box of a mesh's vertices in its own frame, metres
    (:func:`kb.robot.meshes.read_mesh_vertices`); ``None`` for an unreadable file."""
    try:
        vertices = read_mesh_vertices(Path(path))
    except MeshUnreadable:
        return None
    return vertices.min(axis=0), vertices.max(axis=0)


# -- Gazebo sensors ------------------------------------------------------------------------

_SENSOR_CLASSES = {"scanner": SRDL2_COMP.LaserScanner, "range": RE.RangeSensor,
                   "depth_camera": RE.DepthCamera}


def _read_gazebo_sensor(sensor, link: Link) -> None:
    """Tell what a ``<gazebo reference=LINK><sensor>`` is: a planar scanner, a range sensor
    (a sonar, or a ray sensor casting one or a few rays over a narrow angle, or one whose
    plugin publishes a ``sensor_msgs/Range``) or a depth camera; record it on the link."""
    kind = (sensor.get("type") or "").strip()
    name = sensor.get("name") or kind
    plugins = " ".join((plugin.get("filename") or "") for plugin in sensor.iter("plugin")).lower()
    if kind in _RANGE_SENSOR_TYPES or sensor.find("sonar") is not None:
        _set_sensor(link, "range", f"Gazebo {kind} sensor {name!r}")
    elif kind in _RAY_SENSOR_TYPES:
        samples, span = _horizontal_scan(sensor)
        swept = f"{samples} horizontal sample(s) over {math.degrees(span):.0f} degrees"
        if "range" in plugins or "sonar" in plugins:
            _set_sensor(link, "range", f"Gazebo {kind} sensor {name!r} with a range plugin ({swept})")
        elif samples < MIN_SCANNER_SAMPLES or span < NARROW_ANGLE:
            _set_sensor(link, "range", f"Gazebo {kind} sensor {name!r} with {swept}: a range sensor "
                                       f"(a scanner sweeps {MIN_SCANNER_SAMPLES} or more samples over "
                                       f"{math.degrees(NARROW_ANGLE):.0f} degrees or more)")
        else:
            _set_sensor(link, "scanner", f"Gazebo {kind} sensor {name!r} with {swept}")
            link.is_laser = True
    elif kind in _DEPTH_SENSOR_TYPES or (kind == "camera" and ("depth" in plugins or "openni" in plugins)):
        _set_sensor(link, "depth_camera", f"Gazebo {kind} sensor {name!r}")


def _set_sensor(link: Link, kind: str, note: str) -> None:
    # A link with a scanner and a sonar (rare) is a scanner: the stronger evidence wins.
    if link.sensor != "scanner":
        link.sensor, link.sensor_note = kind, note
    if kind == "range" and link.sensor == "range":
        link.is_laser = False  # a sonar named "..._scan" is still a sonar


def _horizontal_scan(sensor) -> tuple[int, float]:
    """The horizontal samples and angle (radians) a ray sensor sweeps (Gazebo's defaults: 1, 0)."""
    scan = sensor.find("ray/scan/horizontal")
    if scan is None:
        scan = sensor.find("lidar/scan/horizontal")
    if scan is None:
        return 1, 0.0
    try:
        samples = int(float((scan.findtext("samples") or "1").strip()))
        low = float((scan.findtext("min_angle") or "0").strip())
        high = float((scan.findtext("max_angle") or "0").strip())
    except ValueError:
        return 1, 0.0
    if not (math.isfinite(low) and math.isfinite(high)):
        return samples, 0.0
    return samples, abs(high - low)
