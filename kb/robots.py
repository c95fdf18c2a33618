"""Robots in the knowledge base: read a description, derive its laser and box, register it.

A robot describes itself once, as URDF or SRDL (RDF/XML or Turtle, recognised from the
content). :func:`register_robot` stores, under the robot's record IRI
``knowledge_base.iri("robots", uid)``:

- ``<robot IRI>``: the SRDL as uploaded after IRI normalisation (a URDF is converted to
  SRDL first), plus ``<robot IRI> a re:Robot ; re:uid ; re:describes <individual> ; rdfs:label``;
- ``<robot IRI>/inferred``: the OWL 2 RL closure (:mod:`kb.reasoning`) and the derived
  facts: ``re:baseLaser``, ``re:laserHeight``, ``re:rootLink``, ``re:boundingBox``, with
  PROV-O provenance. Heights are metres above the root link's frame, all joints at 0.

Both graphs are written in one transaction, after everything has been computed, so a
bad input stores nothing and a robot is never seen without its inferences.
:func:`derive_robot_facts` regenerates the inferences from a stored description.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS

import kb
from kb import kinematics
from kb.errors import BadInput, Conflict, NotFound, PayloadTooLarge
from kb.identifiers import check_uid
from kb.knowledge import KnowledgeBase
from kb.reasoning import closure
from kb.robot_model import RobotModel
from kb.settings import Settings
from kb.srdl import model_from_srdl, parse_srdl
from kb.urdf import read_urdf
from kb.literals import double, now_literal
from kb.vocab import RE

__all__ = ["LaserInfo", "RobotInfo", "RobotModel", "description_format", "read_robot_description",
           "robot_info", "register_robot", "load_robot_model", "derive_robot_facts",
           "kinematic_chain", "inferred_graph", "stored_robot_info", "robot_exists", "list_robots",
           "robot_record"]


@dataclass(frozen=True)
class LaserInfo:
    """The base laser: its URDF link name, its IRI in the robot's SRDL, its height (m)."""

    link: str
    iri: str
    height: float


@dataclass(frozen=True)
class RobotInfo:
    """What the service derives from a robot's description at one joint state.

    ``bounding_box_min``/``max`` are in the root link's frame, metres.
    """

    robot: str
    laser: LaserInfo
    bounding_box_min: tuple[float, float, float]
    bounding_box_max: tuple[float, float, float]
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """DESIGN.md's ``robot-info --json`` object."""
        return {"robot": self.robot,
                "laser": {"link": self.laser.link, "iri": self.laser.iri, "height": self.laser.height},
                "bounding_box": {"min": list(self.bounding_box_min), "max": list(self.bounding_box_max)}}


def inferred_graph(record: str) -> str:
    """The IRI of the graph holding a robot's inferences and derived facts."""
    return f"{record}/inferred"


# -- reading ------------------------------------------------------------------------------

_XML_PROLOGUE = re.compile(rb"<\?.*?\?>|<!--.*?-->|<!DOCTYPE[^\[>]*(?:\[.*?\])?\s*>|\s+", re.DOTALL)
_FIRST_ELEMENT = re.compile(rb"<([A-Za-z_][\w:.-]*)")
#: Turtle that starts with a full IRI (``<http://…> a …``): no XML name holds "://" or "urn:".
_TURTLE_IRI_FIRST = re.compile(rb"<(?:[A-Za-z][A-Za-z0-9+.-]*://|urn:)[^<>\s]*>")


def description_format(data: bytes) -> str:
    """``urdf``, ``xml`` (RDF/XML) or ``turtle``, from the content (KnowRob ships ``.owl.in``)."""
    head = data[:1 << 20].lstrip(b"\xef\xbb\xbf").lstrip()
    if not head.startswith(b"<") or _TURTLE_IRI_FIRST.match(head):
        return "turtle"
    position = 0
    while True:
        match = _XML_PROLOGUE.match(head, position)
        if not match or match.end() == position:
            break
        position = match.end()
    element = _FIRST_ELEMENT.match(head, position)
    if element is None:
        raise BadInput("the description is neither XML with a root element nor Turtle",
                       code="bad_description")
    name = element.group(1).decode("ascii")
    if name == "robot":
        return "urdf"
    if name.split(":")[-1] == "RDF" or b"http://www.w3.org/1999/02/22-rdf-syntax-ns#" in head:
        return "xml"
    raise BadInput(f"an XML document with root element <{name}> is neither a URDF (<robot>) "
                   "nor RDF/XML (<rdf:RDF>)", code="bad_description")


def checked_description(data: bytes, max_bytes: int | None) -> bytes:
    """An uploaded description's bytes, checked at the door.

    Raises
    ------
    BadInput
        ``data`` is not bytes.
    PayloadTooLarge
        It is larger than ``max_bytes`` (default: the ``max_upload_bytes`` setting's default).
    """
    limit = max_bytes if max_bytes is not None else Settings.load(environ={}).max_upload_bytes
    if not isinstance(data, (bytes, bytearray)):
        raise BadInput("the description must be bytes", code="bad_description")
    if len(data) > limit:
        raise PayloadTooLarge(f"the description has {len(data)} bytes; the limit is {limit}")
    return bytes(data)


def document_base_iri(filename: str | None, default_stem: str) -> str:
    """KnowRob's base for a document that has none: ``http://knowrob.org/kb/STEM.owl``,
    STEM from the file's name (never the service's own base, which uploads may not use)."""
    name = (filename or "").replace("\\", "/").rsplit("/", 1)[-1]
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", name.split(".")[0])
    return f"http://knowrob.org/kb/{stem or default_stem}.owl"


def read_robot_description(data: bytes, filename: str | None = None, *, base_iri: str | None = None,
                           source: Path | None = None,
                           package_paths: Mapping[str, Path] | None = None,
                           max_bytes: int | None = None) -> RobotModel:
    """Read a URDF or an SRDL (RDF/XML or Turtle) into a validated robot model with its SRDL.

    Parameters
    ----------
    data:
        The description's bytes (untrusted).
    filename:
        Its name, if any: only used to name the SRDL base IRI when the document has none.
    base_iri:
        For a URDF: the namespace of its SRDL individuals; for an SRDL: the base of its
        relative IRIs.
    source, package_paths:
        Where a URDF was read from and ``package://`` folders, to find mesh files
        (command line only; an upload never touches the file system).
    max_bytes:
        Largest accepted description (default: the ``max_upload_bytes`` setting's default).

    Raises
    ------
    PayloadTooLarge
        ``data`` is larger than ``max_bytes``.
    BadInput
        It cannot be read, declares unsafe XML entities, or is not one valid robot.
    """
    data = checked_description(data, max_bytes)
    kind = description_format(data)
    if kind == "urdf":
        return read_urdf(data, source=source, package_paths=package_paths, base_iri=base_iri)
    triples, warnings = parse_srdl(data, kind, base_iri=base_iri or document_base_iri(filename, "robot"),
                                   max_bytes=len(data))
    return model_from_srdl(triples, warnings=warnings)


def robot_info(model: RobotModel, *, laser: str | None = None,
               joint_positions: Mapping[str, float] | None = None) -> RobotInfo:
    """The base laser and the bounding box of ``model`` at ``joint_positions`` (others at 0).

    Parameters
    ----------
    laser:
        The laser's link name or IRI; chosen by :func:`kb.kinematics.choose_base_laser` if omitted.
    joint_positions:
        Joint name -> position (radians or metres).

    Raises
    ------
    BadInput
        No base laser, ambiguous candidates (with their heights), an unknown laser or
        joint, a position outside the joint's limits, a joint without a pose on the chain.
    """
    positions = kinematics.joint_positions(model, joint_positions)
    warnings = list(model.warnings)
    if laser is not None:
        link = kinematics.find_link(model, str(laser))
        height = float(kinematics.link_pose(model, link, positions)[2, 3])
    else:
        choice = kinematics.choose_base_laser(model, positions)
        link, height = choice.link, choice.height
        warnings.extend(choice.warnings)
    box = kinematics.bounding_box(model, positions)
    if box.unknown:
        warnings.append(f"{len(box.unknown)} link(s) have collision geometry of unknown extent "
                        f"({', '.join(box.unknown[:5])}{', ...' if len(box.unknown) > 5 else ''}); "
                        "the bounding box counts only their frames")
    return RobotInfo(model.robot_iri, LaserInfo(link, model.links[link].iri or "", round(height, 9)),
                     tuple(round(v, 9) for v in box.minimum), tuple(round(v, 9) for v in box.maximum),
                     warnings)


# -- the knowledge base ---------------------------------------------------------------------

def register_robot(knowledge_base: KnowledgeBase, uid: str, data: bytes, filename: str | None = None,
                   *, laser: str | None = None, replace: bool = False) -> RobotInfo:
    """Read, reason over and store a robot description under ``uid``.

    ``laser`` names the base laser where the description has several candidates;
    ``replace`` allows replacing a robot stored under ``uid`` before.

    Raises
    ------
    PayloadTooLarge
        The description exceeds the ``max_upload_bytes`` setting.
    BadInput
        Anything :func:`read_robot_description` or :func:`robot_info` refuses; nothing is stored.
    Conflict
        A robot is registered under ``uid`` and ``replace`` is false.
    """
    check_uid(uid)
    record = knowledge_base.iri("robots", uid)
    model = read_robot_description(data, filename, max_bytes=knowledge_base.settings.max_upload_bytes)
    model.srdl, dropped = knowledge_base.without_claims_on_own_iris(model.srdl)
    if dropped:
        model.warnings.append(f"{dropped} triple(s) about the service's own IRIs "
                              f"({knowledge_base.settings.base_iri}...) were left out of the description")
    info = robot_info(model, laser=laser)
    description = model.srdl + _record_triples(record, uid, model)
    inferred = closure(model.srdl) + _derived_triples(record, model, info)
    with knowledge_base.writing:
        if not replace and robot_exists(knowledge_base, uid):
            raise Conflict(f"a robot is registered under {uid!r} already; choose another uid",
                           code="robot_exists")
        # One transaction: a robot is never seen without its inferences, nor with old ones.
        knowledge_base.store.replace_graphs({record: description, inferred_graph(record): inferred})
    return info


def load_robot_model(knowledge_base: KnowledgeBase, uid: str) -> RobotModel:
    """Rebuild a registered robot's model from its stored description graph.

    Raises
    ------
    NotFound
        No robot is registered under ``uid``.
    """
    record = URIRef(knowledge_base.iri("robots", uid))
    triples = knowledge_base.run("graph", graph=record)
    if not triples:
        raise NotFound(f"no robot is registered under {uid!r}")
    return model_from_srdl([triple for triple in triples if triple[0] != record])


def stored_robot_info(knowledge_base: KnowledgeBase, uid: str) -> RobotInfo:
    """A registered robot's derived facts (all joints at 0), read from the store: no parsing,
    no reasoning; for requests without joint positions.

    Raises
    ------
    NotFound
        No robot is registered under ``uid`` (or its inferred graph is missing).
    """
    record = URIRef(knowledge_base.iri("robots", uid))
    rows = knowledge_base.run("robot-facts", robot=record)
    if not len(rows):
        raise NotFound(f"no robot is registered under {uid!r}")
    row = rows.rows[0]
    name = str(row.get("laserName", "")) or re.split(r"[#/]", str(row["laser"]))[-1]
    return RobotInfo(str(row["individual"]), LaserInfo(name, str(row["laser"]), float(row["laserHeight"])),
                     tuple(float(row[k]) for k in ("minX", "minY", "minZ")),
                     tuple(float(row[k]) for k in ("maxX", "maxY", "maxZ")), [])


def derive_robot_facts(knowledge_base: KnowledgeBase, uid: str, *, laser: str | None = None) -> RobotInfo:
    """Regenerate a registered robot's inferred graph from its stored description."""
    record = knowledge_base.iri("robots", uid)
    model = load_robot_model(knowledge_base, uid)
    info = robot_info(model, laser=laser)
    knowledge_base.store.replace_graph(inferred_graph(record),
                                       closure(model.srdl) + _derived_triples(record, model, info))
    return info


def kinematic_chain(knowledge_base: KnowledgeBase, uid: str) -> list[dict]:
    """The joints from a registered robot's root link to its base laser, root first.

    Runs the named query ``kinematic-chain`` over the robot's inferred graph: the
    reasoner's transitive closure of ``srdl2-comp:successorInKinematicChain`` does the walking.
    Each row has ``joint`` (IRI), ``jointName``, ``child`` (IRI) and ``depth``.
    """
    record = URIRef(knowledge_base.iri("robots", uid))
    rows = knowledge_base.run("kinematic-chain", robot=record)
    return [{key: (int(value) if key == "depth" else str(value)) for key, value in row.items()
             if key != "robot"} for row in rows]


def _record_triples(record: str, uid: str, model: RobotModel) -> list:
    subject = URIRef(record)
    return [(subject, RDF.type, RE.Robot),
            (subject, RE.uid, Literal(uid)),
            (subject, RDFS.label, Literal(model.name)),
            (subject, RE.describes, URIRef(model.robot_iri))]


def _derived_triples(record: str, model: RobotModel, info: RobotInfo) -> list:
    software = f"roboearth {kb.__version__}"
    subject = URIRef(record)
    graph = URIRef(inferred_graph(record))
    box = URIRef(f"{record}#bounding-box")
    activity = URIRef(f"{record}#derivation")
    now = now_literal()
    triples = [
        (subject, RE.baseLaser, URIRef(info.laser.iri)),
        (subject, RE.laserHeight, double(info.laser.height)),
        (subject, RE.rootLink, URIRef(model.links[model.root].iri)),
        (subject, RE.boundingBox, box),
        (subject, RE.derivedBy, activity),
        (box, RDF.type, RE.BoundingBox),
        (box, PROV.wasDerivedFrom, subject),
        (box, PROV.wasGeneratedBy, activity),
        (graph, RDF.type, PROV.Entity),
        (graph, PROV.wasDerivedFrom, subject),
        (graph, PROV.wasGeneratedBy, activity),
        (activity, RDF.type, PROV.Activity),
        (activity, PROV.used, subject),
        (activity, PROV.endedAtTime, now),
        (activity, RDFS.label, Literal(f"OWL 2 RL closure with ontologies/srdl.ttl and laser pose and "
                                       f"bounding box at all joints 0, by {software}")),
    ]
    for axis, low, high in zip("XYZ", info.bounding_box_min, info.bounding_box_max):
        triples.append((box, RE["min" + axis], double(low)))
        triples.append((box, RE["max" + axis], double(high)))
    return triples



# -- reading robots back (one data function for the API and the pages) -----------------

def robot_exists(knowledge_base: KnowledgeBase, uid: str) -> bool:
    return len(knowledge_base.run("robots", robot=URIRef(knowledge_base.iri("robots", uid)))) > 0


def list_robots(knowledge_base: KnowledgeBase) -> list[dict]:
    """Every registered robot: uid, IRI, label and base laser height (metres), by uid."""
    return [{"uid": str(row["uid"]), "iri": str(row["robot"]), "label": str(row.get("label", row["uid"])),
             "laser_height": float(row["laserHeight"]) if "laserHeight" in row else None}
            for row in knowledge_base.run("robots")]


def robot_record(knowledge_base: KnowledgeBase, uid: str) -> dict:
    """Everything a robot page or ``GET /api/robots/{uid}`` shows: the derived base laser and
    bounding box, the kinematic chain from the root to the laser with each joint's
    transform (parent link frame to child link frame, 4x4), and the maps served.

    Raises
    ------
    NotFound
        No robot is registered under ``uid``.
    """
    from kb.maps import read_map

    check_uid(uid, "robot uid")
    listed = knowledge_base.run("robots", robot=URIRef(knowledge_base.iri("robots", uid)))
    if not len(listed):
        raise NotFound(f"no robot is registered under {uid!r}")
    info = stored_robot_info(knowledge_base, uid)
    model = load_robot_model(knowledge_base, uid)
    chain = []
    for step in kinematic_chain(knowledge_base, uid):
        joint = model.joints.get(step["jointName"])
        chain.append({"joint": step["jointName"], "iri": step["joint"],
                      "type": joint.type if joint else "",
                      "parent": joint.parent if joint else "", "child": joint.child if joint else "",
                      "transform": joint.origin.tolist() if joint is not None and joint.origin is not None else None})
    served = (knowledge_base.uid_of(str(row["map"]), "maps")
              for row in knowledge_base.run("robot-maps", robot=URIRef(knowledge_base.iri("robots", uid))))
    maps = [read_map(knowledge_base, map_id).to_json(knowledge_base) for map_id in served if map_id is not None]
    return {"uid": uid, "iri": knowledge_base.iri("robots", uid), "label": str(listed.rows[0].get("label", uid)),
            **info.to_json(), "chain": chain, "warnings": list(model.warnings), "maps": maps}
