"""SRDL validation for ontology authors: what is wrong or suspicious in a robot description.

:func:`validate_description` reads a URDF or an SRDL file (RDF/XML or Turtle) as the service
would and reports every problem it finds, not only the first, as :class:`Finding` s. An
*error* means the description is wrong or inconsistent (the service may refuse it or
misread it); a *warning* means it is suspicious but usable. A URDF is validated through the
SRDL :func:`kb.robot.urdf.read_urdf` makes of it, which is what ``urdf2srdl`` writes.

The checks, by ``Finding.check`` (and how each is made):

- ``shacl`` (pyshacl, ``ontologies/srdl-shapes.ttl``): each joint has one parent link, one
  child link and one URDF name; each pose matrix has its sixteen entries as numbers; the
  robot names its root link; each link has a URDF name (a warning).
- ``missing-link``, ``single-parent``, ``single-root``, ``cycle`` (a SPARQL query reads the
  joint/link edges, :func:`kb.robot.model.tree_problems` walks them): the joints make one
  tree.
- ``root-link`` (SPARQL): the link the robot names is the tree's root; a description
  without a robot individual gets a warning.
- ``rigid-transform`` (numpy, all matrices at once): every matrix is a rigid transform to
  1e-6, an orthonormal rotation with determinant +1 and last row 0 0 0 1.
- ``relative-to`` (SPARQL): each joint's matrix is ``knowrob:relativeTo`` the matrix of its
  parent link's joint, as in KnowRob's Proprioception chains.
- ``joint-pose`` (the robot model): a joint without a pose, below which nothing can be placed.
- ``base-laser`` (:mod:`kb.robot.kinematics`, warning): no base laser the service can find and
  place, or several at different heights.
- ``unknown-extent`` (the robot model, warning): collision geometry (a mesh not found or
  not readable) the bounding box must leave out.
- ``below-floor`` (:mod:`kb.robot.kinematics`, warning): collision geometry more than 2 cm below
  the root link's frame at all joints 0; the service takes that frame as the floor.
- ``functional-property`` (SPARQL over the validation axioms): a functional property with
  two different values; OWL calls that inconsistent, so it is an error.
- ``inferred-type`` (the OWL 2 RL closure, then SPARQL, warning): an individual the
  reasoner puts into a class disjoint with one it has, because of a domain or range; the
  finding names the triple that causes it.
- ``reading`` (the SRDL or URDF reader): what the reader noticed (meshes of unknown extent,
  build placeholders) as warnings, or why it cannot build the robot as an error.

The reasoning uses ``ontologies/srdl.ttl`` and ``ontologies/srdl-validation.ttl`` (KnowRob's
domains, ranges and functional properties, and the disjointness of links, joints, robots and
matrices), with the `reasonable` OWL 2 RL reasoner of :mod:`kb.robot.reasoning`. The checks are
SPARQL queries over an in-memory :class:`~kb.store.OxigraphStore`, the reasoner, pyshacl or
numpy; Python only makes one filtering pass to hand pyshacl and the reasoner the triples
they need, and loops over findings, joints or matrices, never over triples.

Untrusted input: the same readers and limits as uploads (no DTD entity but plain internal
ones, no external reference, the upload size limit, the nesting, triple, link, joint and
chain limits of :mod:`kb.robot.limits`, the chain's checked before any check whose cost grows
with it); nothing but an unreadable file or a limit raises.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from importlib import resources

import numpy as np
from rdflib import Graph, Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS

from kb.robot import kinematics
from kb.errors import BadInput
from kb.robot.limits import DescriptionLimits, check_chain_cost
from kb.robot.reasoning import SCHEMA_NAMESPACES, closure, srdl_axioms
from kb.robot.model import Joint, Link, RobotModel, tree_problems
from kb.robot.description import (checked_description, description_format, document_base_iri,
                                  read_robot_description)
from kb.robot.packages import PackageLimits, is_zip
from kb.robot.srdl import model_from_srdl, parse_srdl
from kb.store import OxigraphStore, Triple, parse_rdf
from kb.robot.urdf import parse_urdf_document, read_urdf
from kb.robot.xacro_expansion import is_xacro
from kb.vocab import KNOWROB, MATRIX_ENTRIES, RE, SRDL2_COMP

__all__ = ["Finding", "Report", "validate_description", "SEVERITIES", "TOLERANCE", "FLOOR_MARGIN"]

SEVERITIES = ("error", "warning")
#: How far (absolute, per entry) a matrix may be from a rigid transform.
TOLERANCE = 1e-6
#: Geometry lower than this below the root link's frame (m) is reported.
FLOOR_MARGIN = 0.02

# Graphs of the in-memory store one validation uses.
_DESCRIPTION = "urn:roboearth:validate:description"
_AXIOMS = "urn:roboearth:validate:axioms"
_ASSUMED = "urn:roboearth:validate:assumed"
_INFERRED = "urn:roboearth:validate:inferred"

_SH = "http://www.w3.org/ns/shacl#"
_PREFIXES = """
PREFIX rdf: <http://www.w3.org/1999/02/22-rdf-syntax-ns#>
PREFIX rdfs: <http://www.w3.org/2000/01/rdf-schema#>
PREFIX owl: <http://www.w3.org/2002/07/owl#>
PREFIX srdl2-comp: <http://knowrob.org/kb/srdl2-comp.owl#>
PREFIX knowrob: <http://knowrob.org/kb/knowrob.owl#>
"""


@dataclass(frozen=True)
class Finding:
    """One problem of a description.

    ``severity`` is ``error`` or ``warning``; ``check`` a short stable id (see the module
    docstring); ``individual`` the IRI (or URDF name) of the individual concerned;
    ``property`` the IRI of the property concerned (``""`` if none); ``message`` what is
    wrong and what to change.
    """

    severity: str
    check: str
    individual: str
    property: str
    message: str

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Report:
    """The findings of one file, errors first."""

    file: str
    findings: list[Finding] = field(default_factory=list)
    #: Every link the base laser choice considered: ``{"link", "height", "taken", "reason"}``.
    laser_candidates: list[dict] = field(default_factory=list)

    @property
    def errors(self) -> int:
        return sum(finding.severity == "error" for finding in self.findings)

    @property
    def warnings(self) -> int:
        return sum(finding.severity == "warning" for finding in self.findings)

    def to_json(self) -> dict:
        """``{"file", "errors", "warnings", "findings": [...], "laser_candidates": [...]}``."""
        return {"file": self.file, "errors": self.errors, "warnings": self.warnings,
                "findings": [finding.to_json() for finding in self.findings],
                "laser_candidates": list(self.laser_candidates)}


def validate_description(data: bytes, filename: str | None = None, *,
                         max_bytes: int | None = None, top_file: str | None = None,
                         xacro_arguments: Mapping[str, str] | None = None,
                         limits: PackageLimits | None = None,
                         description_limits: DescriptionLimits | None = None) -> Report:
    """Validate a robot description: URDF, xacro (by its name), a ZIP of description
    packages (its top file ``top_file``), or SRDL as RDF/XML or Turtle (found from the content).

    Parameters
    ----------
    data:
        The file's bytes (untrusted).
    filename:
        Its name, for the report and for the base IRI of a document without one.
    max_bytes:
        Largest accepted file (default: the ``max_upload_bytes`` setting's default).
    top_file, xacro_arguments, limits:
        For a ZIP, as :func:`~kb.robot.description.read_robot_description` takes them.
    description_limits:
        What else it may cost (:mod:`kb.robot.limits`; the settings' defaults if ``None``).

    Raises
    ------
    BadInput
        Only when ``data`` cannot be read as RDF or URDF at all: not XML or Turtle, not
        well-formed, unsafe XML entities, a ZIP or xacro refused. Everything else is a finding.
    PayloadTooLarge
        ``data`` is larger than ``max_bytes``, or passes one of ``description_limits``.
    """
    data = checked_description(data, max_bytes)
    bounds = description_limits or DescriptionLimits.from_settings()
    name = filename or "description"
    if is_zip(data) or is_xacro(filename):
        # Expanded and unpacked as the service would; what refuses the package is unreadable.
        try:
            model = read_robot_description(data, filename, max_bytes=max_bytes, top_file=top_file,
                                           xacro_arguments=xacro_arguments, limits=limits,
                                           description_limits=bounds)
        except BadInput as error:
            if error.code != "bad_urdf" and error.code != "bad_robot":
                raise
            return Report(name, _urdf_findings(error))
        findings, model = _check(model.srdl, model.warnings, model, bounds)
    elif description_format(data) == "urdf":
        parse_urdf_document(data, bounds)
        try:
            model = read_urdf(data, limits=bounds)
        except BadInput as error:
            return Report(name, _urdf_findings(error))
        findings, model = _check(model.srdl, model.warnings, model, bounds)
    else:
        triples, warnings = parse_srdl(data, description_format(data),
                                       base_iri=document_base_iri(filename, "robot"), max_bytes=len(data),
                                       limits=bounds)
        findings, model = _check(triples, warnings, None, bounds)
    order = {severity: index for index, severity in enumerate(SEVERITIES)}
    findings.sort(key=lambda f: (order[f.severity], f.check, f.individual, f.property))
    return Report(name, findings, _laser_candidates(model))


def _laser_candidates(model: RobotModel | None) -> list[dict]:
    """Every link the base laser choice considers, taken or left, with why."""
    if model is None:
        return []
    try:
        return [candidate.to_json() for candidate in kinematics.choose_base_laser(model, {}).candidates]
    except BadInput as error:
        details = error.details if isinstance(error.details, dict) else {}
        return list(details.get("considered", []))


# -- the checks ------------------------------------------------------------------------------

def _check(triples: list[Triple], reading_warnings: list[str], model: RobotModel | None,
           limits: DescriptionLimits) -> tuple[list[Finding], RobotModel | None]:
    check_chain_cost(triples, limits)  # before any check whose cost grows with the chain
    store = OxigraphStore(None)
    try:
        store.add_to_graph(_DESCRIPTION, triples)
        store.add_to_graph(_AXIOMS, list(srdl_axioms()) + list(validation_axioms()))
        findings = _shacl(triples)
        structure = _structure(store)
        findings += structure.findings
        findings += _rigid_transforms(store)
        findings += _relative_to(store)
        robot = model.robot_iri if model is not None else (structure.robots[0] if structure.robots else "")
        if model is None and structure.sound:
            try:
                model = model_from_srdl(triples, warnings=reading_warnings, limits=limits)
            except BadInput as error:
                findings.append(Finding("error", "reading", robot, "",
                                        f"the service cannot read this robot: {error.message}"))
        if model is not None:
            findings += _kinematics(model)
            # The unknown-extent check names each such link; the reader's words on the same
            # meshes would only repeat it.
            findings += [Finding("warning", "reading", model.robot_iri, "", warning)
                         for warning in model.warnings if not ("mesh" in warning and "extent" in warning)]
        else:
            findings += [Finding("warning", "reading", robot, "", warning) for warning in reading_warnings]
        findings += _reasoning(store, triples, structure.robots, limits)
    finally:
        store.close()
    return findings, model


@lru_cache(maxsize=1)
def validation_axioms() -> tuple[Triple, ...]:
    """The triples of ``ontologies/srdl-validation.ttl``."""
    return tuple(parse_rdf(resources.files("ontologies").joinpath("srdl-validation.ttl").read_bytes(),
                           "turtle"))


@lru_cache(maxsize=1)
def _shapes_graph() -> Graph:
    graph = Graph()
    graph.parse(data=resources.files("ontologies").joinpath("srdl-shapes.ttl").read_bytes(),
                format="turtle")
    return graph


@lru_cache(maxsize=1)
def _shape_paths() -> frozenset:
    """Every property a shape of ``srdl-shapes.ttl`` follows, forwards or backwards."""
    shapes = _shapes_graph()
    paths = set(shapes.objects(None, URIRef(_SH + "path"))) | set(shapes.objects(None, URIRef(_SH + "inversePath")))
    return frozenset(path for path in paths if isinstance(path, URIRef))


# What a SHACL result found, by constraint component; {path} is the property, {value} the value.
_FOUND = {"MinCountConstraintComponent": "has no {path}",
          "MaxCountConstraintComponent": "has more than one {path}",
          "PatternConstraintComponent": "has {path} {value!r}, which is not a number",
          "NodeKindConstraintComponent": "has {path} {value!r}, of the wrong kind (an IRI or a literal)",
          "ClassConstraintComponent": "has {path} {value}, which is not of the class required"}
_FOUND_INVERSE = {"MinCountConstraintComponent": "is the object of no {path} triple",
                  "MaxCountConstraintComponent": "is the object of more than one {path} triple (inverse path)"}


def _shacl(triples: list[Triple]) -> list[Finding]:
    import pyshacl

    shapes = _shapes_graph()
    # Only what the shapes look at goes into pyshacl's data graph (its cost grows with the
    # graph), and the targets' subclasses must be visible: a FixedUrdfJoint is a UrdfJoint.
    wanted = _shape_paths() | {RDF.type}
    data = Graph()
    data.addN((s, p, o, data) for s, p, o in triples if p in wanted)
    data.addN((s, p, o, data) for s, p, o in srdl_axioms() if p == RDFS.subClassOf)
    conforms, results, _ = pyshacl.validate(data, shacl_graph=shapes, inference="none",
                                            advanced=False, allow_warnings=True, inplace=True)
    if conforms:
        return []
    findings = []
    sh = {name: URIRef(_SH + name) for name in ("result", "focusNode", "resultPath", "inversePath",
                                                "resultSeverity", "sourceConstraintComponent",
                                                "value", "resultMessage")}
    # A handful of results: walking them beats rdflib's SPARQL engine, slow to start.
    for result in results.objects(None, sh["result"]):
        focus = str(results.value(result, sh["focusNode"]))
        path = results.value(result, sh["resultPath"])
        inverse = results.value(path, sh["inversePath"]) if path is not None else None
        prop = str(inverse if inverse is not None else path) if path is not None else ""
        component = str(results.value(result, sh["sourceConstraintComponent"])).removeprefix(_SH)
        templates = _FOUND_INVERSE if inverse is not None else _FOUND
        found = templates.get(component, "does not conform for {path}").format(
            path=_short(prop), value=str(results.value(result, sh["value"])))
        message = f"{_short(focus)} {found}: {results.value(result, sh['resultMessage'])}"
        severity = "error" if results.value(result, sh["resultSeverity"]) == URIRef(_SH + "Violation") else "warning"
        findings.append(Finding(severity, "shacl", focus, prop, message))
    return findings


@dataclass
class _Structure:
    findings: list[Finding]
    #: The joints' edges make one tree (no SHACL-level joint problem, no tree problem).
    sound: bool
    #: Robot individuals: subjects of succeedingLink that are neither joints nor links.
    robots: list[str]


_EDGES = _PREFIXES + """
SELECT ?node ?parent ?child WHERE {
  {
    SELECT DISTINCT ?node WHERE {
      { ?node a/rdfs:subClassOf* srdl2-comp:UrdfJoint } UNION { ?link srdl2-comp:succeedingJoint ?node }
    }
  }
  OPTIONAL { ?parent srdl2-comp:succeedingJoint ?node }
  OPTIONAL { ?node srdl2-comp:succeedingLink ?child }
}
"""
_LINKS = _PREFIXES + """
SELECT DISTINCT ?link WHERE {
  { ?link a/rdfs:subClassOf* srdl2-comp:UrdfLink } UNION { ?link srdl2-comp:succeedingJoint ?joint }
  UNION { ?joint srdl2-comp:succeedingLink ?link . ?parent srdl2-comp:succeedingJoint ?joint }
}
"""
_ROBOTS = _PREFIXES + """
SELECT ?robot ?root WHERE {
  ?robot srdl2-comp:succeedingLink ?root .
  FILTER NOT EXISTS { ?robot a/rdfs:subClassOf* srdl2-comp:UrdfJoint }
  FILTER NOT EXISTS { ?anything srdl2-comp:succeedingJoint ?robot }
  FILTER NOT EXISTS { ?robot a/rdfs:subClassOf* srdl2-comp:UrdfLink }
  FILTER NOT EXISTS { ?robot srdl2-comp:succeedingJoint ?joint }
}
ORDER BY ?robot
"""
_TREE_CHECKS = {"missing-link": "missing-link", "two-parents": "single-parent", "self-loop": "cycle",
                "no-root": "cycle", "several-roots": "single-root", "cycle": "cycle"}
_TREE_ADVICE = {
    "missing-link": "add the link, or point the joint at one the robot has",
    "two-parents": "a link hangs on one joint; remove the extra srdl2-comp:succeedingLink, or "
                   "give the second joint a link of its own",
    "self-loop": "point the joint's srdl2-comp:succeedingLink at the link it moves",
    "no-root": "the root link (a footprint on the floor, e.g. base_footprint) must not be the "
               "srdl2-comp:succeedingLink of any joint; remove the joint that closes the loop",
    "several-roots": "join every link but the root to the tree with a joint "
                     "(<parent link> srdl2-comp:succeedingJoint <joint> ; <joint> srdl2-comp:succeedingLink <link>), "
                     "or remove the loose links",
    "cycle": "remove the joint that closes the loop, so that every link is reached from the root",
}


def _structure(store: OxigraphStore) -> _Structure:
    findings: list[Finding] = []
    parents: dict[str, set] = {}
    children: dict[str, set] = {}
    for row in store.query(_EDGES):
        node = str(row["node"])
        parents.setdefault(node, set())
        children.setdefault(node, set())
        if "parent" in row:
            parents[node].add(str(row["parent"]))
        if "child" in row:
            children[node].add(str(row["child"]))
    links = {str(row["link"]): Link(str(row["link"]), iri=str(row["link"])) for row in store.query(_LINKS)}
    # Joints SHACL already faults (no or two parents or children) stay out of the tree walk.
    joints = {node: Joint(node, "fixed", next(iter(parents[node])), next(iter(children[node])), None, iri=node)
              for node in parents if len(parents[node]) == 1 and len(children[node]) == 1}
    sound = len(joints) == len(parents)
    robots: list[str] = []
    robot_roots: dict[str, list[str]] = {}
    for row in store.query(_ROBOTS):
        robot = str(row["robot"])
        if robot not in robots:
            robots.append(robot)
        robot_roots.setdefault(robot, []).append(str(row["root"]))
    if not links:
        findings.append(Finding("error", "reading", robots[0] if robots else "", str(RDF.type),
                                "the description has no srdl2-comp:UrdfLink and no URDF joint: it is "
                                "not an SRDL robot description; describe the robot's links and joints"))
        return _Structure(findings, False, robots)
    root, problems = tree_problems(links, joints)
    named_roots = {link for named in robot_roots.values() for link in named}
    for problem in problems:
        if problem.kind in ("missing-link", "two-parents", "self-loop"):
            individual = problem.joints[-1]
        else:  # the loose root rather than the one the robot names
            individual = next((link for link in problem.links if link not in named_roots), problem.links[0])
        prop = str(SRDL2_COMP.succeedingLink) if problem.joints else ""
        findings.append(Finding("error", _TREE_CHECKS[problem.kind], individual, prop,
                                f"{problem.message}: {_TREE_ADVICE[problem.kind]}"))
    sound = sound and not problems
    if root is not None:
        for robot, named in robot_roots.items():
            for link in named:
                if link != root:
                    findings.append(Finding(
                        "error", "root-link", robot, str(SRDL2_COMP.succeedingLink),
                        f"the robot names {_short(link)} as its root link (srdl2-comp:succeedingLink), "
                        f"but the joint tree's root is {_short(root)}; name {_short(root)} instead"))
    if not robots and not store.query(_PREFIXES + "ASK { ?robot a/rdfs:subClassOf* knowrob:Robot }"):
        findings.append(Finding(
            "warning", "root-link", root or "", str(SRDL2_COMP.succeedingLink),
            "the description names no robot individual; add one that names the root link: "
            "<robot> a knowrob:Robot ; srdl2-comp:succeedingLink <root link> (the service "
            "uses the root link's IRI meanwhile)"))
    return _Structure(findings, sound, robots)


# One row per matrix (not per entry): the store hands back few terms, numpy does the rest.
_MATRICES = _PREFIXES + """
SELECT ?matrix (GROUP_CONCAT(CONCAT(STR(?entry), " ", STR(?value)); separator="\\n") AS ?entries) WHERE {
  ?matrix a knowrob:RotationMatrix3D ; ?entry ?value .
  VALUES ?entry { %s }
}
GROUP BY ?matrix
ORDER BY ?matrix
""" % " ".join(f"<{entry}>" for entry in MATRIX_ENTRIES)
_ENTRY_INDEX = {str(entry): index for index, entry in enumerate(MATRIX_ENTRIES)}


def _rigid_transforms(store: OxigraphStore) -> list[Finding]:
    rows = store.query(_MATRICES)
    names = [str(row["matrix"]) for row in rows]
    values = np.full((len(names), 16), np.nan)
    counts = np.zeros((len(names), 16), dtype=int)
    for position, row in enumerate(rows):
        for line in str(row["entries"]).split("\n"):
            entry, _, text = line.partition(" ")
            if entry not in _ENTRY_INDEX:
                # A value with a line break in it: not a number, and SHACL says so.
                counts[position] = 0
                break
            counts[position, _ENTRY_INDEX[entry]] += 1
            values[position, _ENTRY_INDEX[entry]] = _number(Literal(text))
    # Incomplete, non-numeric or twice-given matrices are faulted by SHACL and the
    # functional-property check; the numbers of the rest are checked all at once.
    complete = np.isfinite(values).all(axis=1) & (counts == 1).all(axis=1)
    matrices = values[complete].reshape(-1, 4, 4)
    complete_names = [name for name, ok in zip(names, complete) if ok]
    findings = []
    if not len(matrices):
        return findings
    rotations = matrices[:, :3, :3]
    # The nearest rotation (polar decomposition): how far each entry is from rigid.
    u, _, vt = np.linalg.svd(rotations)
    nearest = u @ vt
    deviation = np.abs(rotations - nearest).reshape(-1, 9).max(axis=1)
    orthonormality = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).reshape(-1, 9).max(axis=1)
    determinant = np.linalg.det(rotations)
    last_row = np.abs(matrices[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = (orthonormality > TOLERANCE) | (determinant < 0) | (last_row > TOLERANCE)
    for position in np.flatnonzero(bad):
        name, matrix = complete_names[position], matrices[position]
        if last_row[position] > TOLERANCE:
            column = int(np.argmax(np.abs(matrix[3] - np.array([0.0, 0.0, 0.0, 1.0]))))
            entry = MATRIX_ENTRIES[12 + column]
            findings.append(Finding(
                "error", "rigid-transform", name, str(entry),
                f"matrix {_short(name)} has last row {_row(matrix[3])}; a rigid transform's is "
                f"0 0 0 1: set {entry.split('#')[-1]} to {1.0 if column == 3 else 0.0}"))
        if determinant[position] < 0:
            findings.append(Finding(
                "error", "rigid-transform", name, "",
                f"the rotation of matrix {_short(name)} has determinant {determinant[position]:.6g}: "
                "it is a reflection, which no joint can make; mirror geometry belongs in the "
                "mesh, the pose must be a rotation (determinant +1)"))
        elif orthonormality[position] > TOLERANCE:
            worst = int(np.argmax(np.abs(rotations[position] - nearest[position])))
            entry = MATRIX_ENTRIES[4 * (worst // 3) + worst % 3]
            findings.append(Finding(
                "error", "rigid-transform", name, str(entry),
                f"the rotation of matrix {_short(name)} is not orthonormal (R·Rᵀ differs from "
                f"the identity by up to {orthonormality[position]:.3g}): it scales or shears. "
                f"The nearest rotation has {entry.split('#')[-1]} = "
                f"{nearest[position].reshape(-1)[worst]:.6g}, not {rotations[position].reshape(-1)[worst]:.6g} "
                f"(off by {deviation[position]:.3g}); write the pose as a rotation and a translation, "
                "and put scale into the mesh"))
    return findings


_RELATIVE_TO = _PREFIXES + """
SELECT ?joint ?matrix ?given ?parentJoint ?expected WHERE {
  ?parentLink srdl2-comp:succeedingJoint ?joint .
  { ?event knowrob:objectActedOn ?joint ; knowrob:eventOccursAt ?matrix }
  UNION { ?joint knowrob:orientation ?matrix }
  OPTIONAL { ?matrix knowrob:relativeTo ?given }
  OPTIONAL {
    ?parentJoint srdl2-comp:succeedingLink ?parentLink .
    ?grandparentLink srdl2-comp:succeedingJoint ?parentJoint .
    OPTIONAL {
      { ?parentEvent knowrob:objectActedOn ?parentJoint ; knowrob:eventOccursAt ?expected }
      UNION { ?parentJoint knowrob:orientation ?expected }
    }
  }
  FILTER (!BOUND(?given) || !BOUND(?expected) || ?given != ?expected)
}
ORDER BY ?joint
"""


def _relative_to(store: OxigraphStore) -> list[Finding]:
    findings = []
    prop = str(KNOWROB.relativeTo)
    for row in store.query(_RELATIVE_TO):
        joint, matrix = _short(str(row["joint"])), str(row["matrix"])
        given, expected = row.get("given"), row.get("expected")
        if "parentJoint" not in row:
            if given is not None:
                findings.append(Finding(
                    "warning", "relative-to", matrix, prop,
                    f"matrix {_short(matrix)} of joint {joint} is relativeTo {_short(str(given))}, but the "
                    "joint hangs on the root link, so the service reads it in the root link's frame; "
                    "remove the relativeTo, or check that the two frames agree"))
        elif expected is None:
            continue  # the parent joint has no pose: the kinematic checks report it
        elif given is None:
            findings.append(Finding(
                "warning", "relative-to", matrix, prop,
                f"matrix {_short(matrix)} of joint {joint} says nothing of its frame; the service reads "
                f"it in its parent link's frame, which is that of joint {_short(str(row['parentJoint']))}: "
                f"add knowrob:relativeTo {_short(str(expected))}"))
        else:
            findings.append(Finding(
                "error", "relative-to", matrix, prop,
                f"matrix {_short(matrix)} of joint {joint} is relativeTo {_short(str(given))}, but the joint "
                f"tree puts the joint after {_short(str(row['parentJoint']))}, whose matrix is "
                f"{_short(str(expected))}: make it relativeTo {_short(str(expected))}, or fix the tree"))
    return findings


def _kinematics(model: RobotModel) -> list[Finding]:
    findings = []
    try:
        choice = kinematics.choose_base_laser(model, {})
        findings += [Finding("warning", "base-laser", model.robot_iri, "", warning)
                     for warning in choice.warnings]
    except BadInput as error:
        advice = {"no_base_laser": "; type the base laser's link srdl2-comp:LaserScanner (or a subclass) "
                                   "on a fixed part of the body, or every map request must name the laser",
                  "ambiguous_laser": "; every map request must name one, or type only the base laser "
                                     "srdl2-comp:LaserScanner"}.get(error.code, "")
        # A joint without a pose on the laser's chain is the joint-pose error below.
        findings.append(Finding("warning", "base-laser", model.robot_iri, "", error.message + advice))
    poses, missing = kinematics.link_poses(model, {})
    for name in missing:
        joint = model.joints[name]
        findings.append(Finding(
            "error", "joint-pose", joint.iri or name, str(KNOWROB.eventOccursAt),
            f"joint {name!r} has no pose (no knowrob:orientation matrix and no Proprioception event), "
            f"so nothing below it can be placed; give it a knowrob:RotationMatrix3D"))
    for name, link in model.links.items():
        unknown = [shape for shape in link.shapes if shape.box_min is None]
        if unknown:
            files = ", ".join(sorted({shape.mesh or shape.kind for shape in unknown}))
            prop = RE.collisionShape if unknown[0].iri else SRDL2_COMP.mesh_filename
            findings.append(Finding(
                "warning", "unknown-extent", link.iri or name, str(prop),
                f"link {name!r} has collision geometry of unknown extent ({files}): it is left out "
                "of the robot's bounding box, so maps may miss it. Give the shape its box "
                "(re:minX ... re:maxZ, which urdf2srdl writes when it can read the mesh) or a "
                "primitive (srdl2-comp:box_size, cylinder_radius and cylinder_length)"))
    extents = kinematics.link_extents(model, poses)
    for name, extent in sorted(extents.items(), key=lambda item: item[1][0, 2]):
        lowest = float(extent[0, 2])
        if lowest < -FLOOR_MARGIN:
            link = model.links[name]
            # urdf2srdl's shapes hang on re:collisionShape; KnowRob's files size the link itself.
            kinds = {shape.kind for shape in link.shapes if shape.box_min is not None}
            prop = RE.collisionShape if any(shape.iri for shape in link.shapes) else \
                {"cylinder": SRDL2_COMP.cylinder_length}.get(next(iter(kinds), ""), SRDL2_COMP.box_size)
            findings.append(Finding(
                "warning", "below-floor", link.iri or name, str(prop),
                f"the collision geometry of link {name!r} reaches z = {lowest:.3f} m, "
                f"{-lowest:.3f} m below the root link {model.root!r}, with all joints at 0. The service "
                "measures heights from the root link's frame as the floor; make the root a link on "
                "the floor (REP-120's base_footprint) or expect laser heights to be off by as much"))
    return findings


_FUNCTIONAL = _PREFIXES + """
SELECT ?individual ?property ?first ?second WHERE {
  GRAPH <%s> { ?property a owl:FunctionalProperty }
  GRAPH <%s> { ?individual ?property ?first, ?second }
  FILTER (STR(?first) < STR(?second))
}
ORDER BY ?individual ?property
""" % (_AXIOMS, _DESCRIPTION)
_INFERRED_TYPE = _PREFIXES + """
SELECT DISTINCT ?individual ?class ?other ?subject ?predicate ?object ?axiom ?how WHERE {
  GRAPH <%s> { ?set a owl:AllDisjointClasses ; owl:members ?list .
               ?list rdf:rest*/rdf:first ?class . ?list rdf:rest*/rdf:first ?other . }
  FILTER (?class != ?other)
  GRAPH <%s> { ?individual a ?class }
  ?individual a ?other .
  FILTER NOT EXISTS { GRAPH <%s> { ?individual a ?class } }
  {
    GRAPH <%s> { ?individual ?predicate ?object }
    ?predicate rdfs:subPropertyOf* ?axiom . ?axiom rdfs:domain/rdfs:subClassOf* ?class .
    BIND(?individual AS ?subject) BIND("domain" AS ?how)
  } UNION {
    GRAPH <%s> { ?subject ?predicate ?individual }
    ?predicate rdfs:subPropertyOf* ?axiom . ?axiom rdfs:range/rdfs:subClassOf* ?class .
    BIND(?individual AS ?object) BIND("range" AS ?how)
  }
}
ORDER BY ?individual ?class ?predicate ?object
""" % (_AXIOMS, _INFERRED, _DESCRIPTION, _DESCRIPTION, _DESCRIPTION)


def _reasoning(store: OxigraphStore, triples: list[Triple], robots: Iterable[str],
               limits: DescriptionLimits) -> list[Finding]:
    findings = []
    for row in store.query(_FUNCTIONAL):
        first, second = row["first"], row["second"]
        if _number(first) == _number(second) and math.isfinite(_number(first)):
            continue  # one number written twice ("1.0" and "1"): the same value
        individual, prop = str(row["individual"]), str(row["property"])
        findings.append(Finding(
            "error", "functional-property", individual, prop,
            f"{_short(individual)} has two values for {_short(prop)}, {_show(first)} and {_show(second)}, "
            f"but {_short(prop)} is functional (one value each): OWL calls this inconsistent, and "
            "a reasoner that loads KnowRob's ontology stops there. Keep the right value and remove the other"))
    # The service reads the individual that names the root link as the robot (kb.robot.srdl), so
    # for the reasoner it is a knowrob:Robot whatever class the file gives it.
    assumed = [(URIRef(robot), RDF.type, KNOWROB.Robot) for robot in robots]
    store.add_to_graph(_ASSUMED, assumed)
    # Only triples some axiom speaks of can lead to a new class; values such as the matrix
    # entries (a third of a description) would only slow the reasoner down.
    reasoned = _axiom_predicates()
    relevant = [triple for triple in triples
                if triple[1] in reasoned or str(triple[1]).startswith(SCHEMA_NAMESPACES)]
    inferred = closure(relevant + list(validation_axioms()) + assumed, limits=limits)
    # Only the inferred classes are queried; the rest of the closure need not be stored.
    store.add_to_graph(_INFERRED, [triple for triple in inferred if triple[1] == RDF.type])
    seen = set()
    for row in store.query(_INFERRED_TYPE):
        individual, cls, other = str(row["individual"]), str(row["class"]), str(row["other"])
        key = (individual, cls, str(row["predicate"]))
        if key in seen:
            continue
        seen.add(key)
        cause = f"{_short(str(row['subject']))} {_short(str(row['predicate']))} {_short(str(row['object']))}"
        findings.append(Finding(
            "warning", "inferred-type", individual, str(row["predicate"]),
            f"a reasoner infers that {_short(individual)} is a {_short(cls)}, which it cannot be since it "
            f"is a {_short(other)} (the two are disjoint), because of the triple {cause}: "
            f"{_short(str(row['axiom']))} has the {row['how']} {_short(cls)} in KnowRob's srdl2-comp.owl. "
            + ("KnowRob's robots name their root link this way and the service reads it so, but a "
               "reasoner loading srdl2-comp.owl will take the robot for a joint; expect that, or "
               "leave this triple out if no KnowRob tool needs it"
               if other == str(KNOWROB.Robot) else
               f"Use a property meant for a {_short(other)}, or correct the individual's type")))
    return findings


# -- helpers ---------------------------------------------------------------------------------



@lru_cache(maxsize=1)
def _axiom_predicates() -> frozenset:
    """The properties the SRDL and validation axioms say something about."""
    return frozenset(s for s, p, o in list(srdl_axioms()) + list(validation_axioms())
                     if p in (RDFS.domain, RDFS.range, RDFS.subPropertyOf, OWL.inverseOf)
                     or o in (OWL.TransitiveProperty, OWL.SymmetricProperty))


def _urdf_findings(error: BadInput) -> list[Finding]:
    """A URDF's structural errors as findings: every tree problem, or the reader's one error."""
    details = error.details if isinstance(error.details, dict) else {}
    findings = []
    for problem in details.get("problems") or [details]:
        kind = problem.get("problem")
        check = _TREE_CHECKS.get(kind, "reading")
        individual = (problem.get("joints") or problem.get("links") or [""])[-1] \
            if kind in ("missing-link", "two-parents", "self-loop") else (problem.get("links") or [""])[0]
        advice = f": {_TREE_ADVICE[kind]}" if kind in _TREE_ADVICE else ""
        message = problem.get("message", error.message)
        findings.append(Finding("error", check, individual, "",
                                f"the URDF cannot be read as a robot: {message}{advice}"))
    return findings


def _number(value) -> float:
    """The number a literal writes, NaN if it is not one (the datatype is ignored, as kb.robot.srdl does)."""
    if not isinstance(value, Literal):
        return math.nan
    try:
        return float(str(value))
    except ValueError:
        return math.nan


_NAMESPACES = {"http://knowrob.org/kb/srdl2-comp.owl#": "srdl2-comp:",
               "http://knowrob.org/kb/knowrob.owl#": "knowrob:",
               "http://www.w3.org/2000/01/rdf-schema#": "rdfs:",
               "http://www.w3.org/1999/02/22-rdf-syntax-ns#": "rdf:"}


def _short(iri: str) -> str:
    """A readable name for a message: a known prefix, or the IRI's local name in <...>."""
    for namespace, prefix in _NAMESPACES.items():
        if iri.startswith(namespace):
            return prefix + iri[len(namespace):]
    local = iri.rsplit("#", 1)[-1] if "#" in iri else iri.rsplit("/", 1)[-1]
    return local or iri


def _show(value) -> str:
    return repr(str(value)) if isinstance(value, Literal) else _short(str(value))


def _row(values: np.ndarray) -> str:
    return " ".join(f"{value:g}" for value in values)
