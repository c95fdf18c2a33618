"""Robots in the knowledge base: read a description, derive its laser and box, register it.

A robot's description is read by :mod:`kb.robot.description`. :func:`register_robot` stores, under the robot's record IRI
``knowledge_base.iri("robots", uid)``:

- ``<robot IRI>``: the SRDL as uploaded after IRI normalisation (a URDF is converted to
  SRDL first), plus ``<robot IRI> a re:Robot ; re:uid ; re:describes <individual> ; rdfs:label``;
- ``<robot IRI>/inferred``: the OWL 2 RL closure (:mod:`kb.robot.reasoning`) and the derived
  facts: ``re:baseLaser``, ``re:laserHeight``, ``re:rootLink``, ``re:boundingBox``, with
  PROV-O provenance. Heights are metres above the root link's frame, all joints at 0.

Both graphs are written in one transaction, after everything has been computed, so a
bad input stores nothing and a robot is never seen without its inferences.
:func:`derive_robot_facts` regenerates the inferences from a stored description.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS

import kb
from kb.errors import Conflict, NotFound
from kb.identifiers import check_uid
from kb.knowledge import KnowledgeBase
from kb.literals import double, now_literal
from kb.robot.description import LaserInfo, RobotInfo, robot_info
from kb.robot.kinematics import LaserCandidate
from kb.robot.model import RobotModel
from kb.robot.reasoning import closure
from kb.robot.srdl import model_from_srdl
from kb.service.descriptions import description_limits, reason_robot
from kb.vocab import RE

__all__ = ["register_robot", "load_robot_model", "derive_robot_facts", "kinematic_chain",
           "inferred_graph", "stored_robot_info", "robot_notes", "robot_exists", "list_robots",
           "robot_record"]


def inferred_graph(record: str) -> str:
    """The IRI of the graph holding a robot's inferences and derived facts."""
    return f"{record}/inferred"


# -- the knowledge base ---------------------------------------------------------------------

def register_robot(knowledge_base: KnowledgeBase, uid: str, data: bytes, filename: str | None = None,
                   *, laser: str | None = None, replace: bool = False, top_file: str | None = None,
                   xacro_arguments: Mapping[str, str] | None = None,
                   same_layer: Callable[[float, float], bool] | None = None) -> RobotInfo:
    """Read, reason over and store a robot description under ``uid``.

    ``data`` is a URDF, a xacro, an SRDL or a ZIP of description packages whose top file is
    ``top_file`` (capped by the ``package_max_*`` settings); ``xacro_arguments`` are a xacro's
    ``name:=value`` arguments. ``laser`` names the base laser where the description has
    several candidates; ``same_layer`` (from the environment a request names) lets
    candidates in one voxel layer stand for each other; ``replace`` allows replacing a
    robot stored under ``uid`` before. The reading's warnings and every laser candidate
    considered are stored with the inferences.

    Raises
    ------
    PayloadTooLarge
        The description exceeds the ``max_upload_bytes`` setting or one of the
        ``description_*`` limits (:mod:`kb.service.descriptions`).
    ServiceBusy
        Every process reading descriptions was busy for the whole time limit.
    BadInput
        Anything :func:`read_robot_description` or :func:`robot_info` refuses; nothing is stored.
    Conflict
        A robot is registered under ``uid`` and ``replace`` is false.
    """
    check_uid(uid)
    record = knowledge_base.iri("robots", uid)
    # Read (a package unpacked, a xacro expanded), checked against the limits and reasoned
    # over in a bounded child process.
    reasoned = reason_robot(knowledge_base, data, filename, laser=laser, top_file=top_file,
                            xacro_arguments=xacro_arguments, same_layer=same_layer)
    model, info = reasoned.model, reasoned.info
    description = model.srdl + _record_triples(record, uid, model)
    inferred = reasoned.inferred + _derived_triples(record, model, info)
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
    return model_from_srdl([triple for triple in triples if triple[0] != record],
                           limits=description_limits(knowledge_base))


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
    warnings, candidates = robot_notes(knowledge_base, uid)
    return RobotInfo(str(row["individual"]), LaserInfo(name, str(row["laser"]), float(row["laserHeight"])),
                     tuple(float(row[k]) for k in ("minX", "minY", "minZ")),
                     tuple(float(row[k]) for k in ("maxX", "maxY", "maxZ")), warnings, candidates)


def robot_notes(knowledge_base: KnowledgeBase, uid: str) -> tuple[list[str], tuple[LaserCandidate, ...]]:
    """What reading a registered robot's description noted: its warnings and every laser
    candidate considered (named query ``robot-notes``)."""
    warnings: list[str] = []
    candidates: list[LaserCandidate] = []
    for row in knowledge_base.run("robot-notes", robot=URIRef(knowledge_base.iri("robots", uid))):
        if "warning" in row:
            warnings.append(str(row["warning"]))
        else:
            candidates.append(LaserCandidate(str(row["candidateName"]),
                                             float(row["height"]) if "height" in row else None,
                                             bool(row["taken"].toPython()), str(row["reason"])))
    return warnings, tuple(candidates)


def derive_robot_facts(knowledge_base: KnowledgeBase, uid: str, *, laser: str | None = None) -> RobotInfo:
    """Regenerate a registered robot's inferred graph from its stored description."""
    record = knowledge_base.iri("robots", uid)
    model = load_robot_model(knowledge_base, uid)
    info = robot_info(model, laser=laser)
    knowledge_base.store.replace_graph(inferred_graph(record),
                                       closure(model.srdl, limits=description_limits(knowledge_base))
                                       + _derived_triples(record, model, info))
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
    for warning in info.warnings:
        triples.append((subject, RE.warning, Literal(warning)))
    for index, candidate in enumerate(info.laser_candidates):
        node = URIRef(f"{record}#laser-candidate-{index}")
        triples += [(subject, RE.laserCandidate, node), (node, RDF.type, RE.LaserCandidate),
                    (node, RE.candidateLink, URIRef(model.links[candidate.link].iri)),
                    (node, RE.candidateName, Literal(candidate.link)),
                    (node, RE.taken, Literal(candidate.taken)), (node, RE.reason, Literal(candidate.reason))]
        if candidate.height is not None:
            triples.append((node, RE.candidateHeight, double(candidate.height)))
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
    from kb.service.maps import read_map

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
    warnings = info.warnings + [warning for warning in model.warnings if warning not in info.warnings]
    return {"uid": uid, "iri": knowledge_base.iri("robots", uid), "label": str(listed.rows[0].get("label", uid)),
            **info.to_json(), **info.notes_json(), "chain": chain, "warnings": warnings, "maps": maps}
