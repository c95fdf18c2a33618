"""What an untrusted description may cost: the limits, and the checks made before the work.

Each cost of reading a description grows with something the upload decides, so each is
capped before the work that would pay it:

- XML nesting depth: RDF/XML parsers take time growing with the square of the depth (16,000
  nested ``rdf:Description`` take 6.7 s in pyoxigraph), so :func:`check_xml_depth` walks the
  document with expat's streaming parser, keeping only a counter, before any parser builds
  a tree, and refuses any entity declaration, so no entity is ever resolved;
- triples, links and joints: what the parsers and the robot model hold;
- the kinematic chain: the OWL 2 RL closure of the transitive chain properties
  (``srdl2-comp:successorInKinematicChain`` and its inverse) has one triple per pair of a
  node and a node below it, so it grows with links x chain depth (a 500-link chain: a million
  triples, 60 s, 2.5 GB). :func:`check_chain_cost` counts those pairs on the description's
  own edges, before the reasoner starts, and measures the deepest chain.

Every refusal is a :class:`~kb.errors.PayloadTooLarge` (413) whose message names the limit,
its value and its setting. The defaults are the settings' (:mod:`kb.settings`), set from the
real robots of KnowRob and ROS (see README).
"""

from __future__ import annotations

import xml.parsers.expat
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

from rdflib.namespace import OWL, RDFS

from kb.errors import BadInput, PayloadTooLarge
from kb.robot.model import RobotModel
from kb.settings import Settings
from kb.store import Triple
from kb.vocab import SRDL2_COMP

__all__ = ["DescriptionLimits", "check_xml_depth", "check_counts", "check_triple_count",
           "check_chain_cost", "chain_properties", "model_chain_edges"]


@dataclass(frozen=True)
class DescriptionLimits:
    """The limits of one description, as plain data (it travels to a child process)."""

    max_xml_depth: int
    max_triples: int
    max_links: int
    max_joints: int
    max_chain_depth: int
    max_chain_closure: int

    @classmethod
    def from_settings(cls, settings: Settings | None = None) -> DescriptionLimits:
        """The limits ``settings`` give (the defaults if ``None``)."""
        settings = settings if settings is not None else Settings.load(environ={})
        return cls(max_xml_depth=settings.description_max_xml_depth,
                   max_triples=settings.description_max_triples,
                   max_links=settings.description_max_links,
                   max_joints=settings.description_max_joints,
                   max_chain_depth=settings.description_max_chain_depth,
                   max_chain_closure=settings.description_max_chain_closure)


def _refuse(what: str, limit: int, setting: str, code: str) -> PayloadTooLarge:
    return PayloadTooLarge(f"{what}; the limit is {limit} (setting ROBOEARTH_{setting.upper()})",
                           code=code)


class _TooDeep(Exception):
    pass


def check_xml_depth(data: bytes, limits: DescriptionLimits, *, what: str = "the document",
                    malformed: str = "bad_rdf") -> None:
    """Refuse an XML document nested deeper than ``limits.max_xml_depth``, in one streaming pass.

    Nothing is built: expat calls back at each element start and end, which move one
    counter; the pass stops at the first element too deep. An entity declaration is
    refused where it is met, so expat never expands one, and external entities and the
    external DTD subset are never read (no handler fetches them).

    Raises
    ------
    PayloadTooLarge
        An element nested deeper than the limit (``xml_too_deep``).
    BadInput
        An entity declaration (``xml_entities_refused``); not well-formed XML (code
        ``malformed``; ``what`` names the document in the message).
    """
    parser = xml.parsers.expat.ParserCreate()
    parser.SetParamEntityParsing(xml.parsers.expat.XML_PARAM_ENTITY_PARSING_NEVER)
    depth = 0
    limit = limits.max_xml_depth

    def start(name, attributes) -> None:
        nonlocal depth
        depth += 1
        if depth > limit:
            raise _TooDeep

    def end(name) -> None:
        nonlocal depth
        depth -= 1

    def entity(name, *rest) -> None:
        raise BadInput(f"{what} declares the XML entity {name!r}; an upload may not declare "
                       "entities", code="xml_entities_refused")

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.EntityDeclHandler = entity
    parser.buffer_text = False
    try:
        parser.Parse(data, True)
    except _TooDeep:
        raise _refuse(f"{what} nests elements more than {limit} deep", limit,
                      "description_max_xml_depth", "xml_too_deep") from None
    except xml.parsers.expat.ExpatError as error:
        raise BadInput(f"{what} is not well-formed XML: {error}", code=malformed) from None


def check_counts(links: int, joints: int, limits: DescriptionLimits) -> None:
    """Refuse a robot with more links or joints than the limits allow (before its model is built)."""
    if links > limits.max_links:
        raise _refuse(f"the robot has {links} links", limits.max_links,
                      "description_max_links", "too_many_links")
    if joints > limits.max_joints:
        raise _refuse(f"the robot has {joints} joints", limits.max_joints,
                      "description_max_joints", "too_many_joints")


def check_triple_count(count: int, limits: DescriptionLimits) -> None:
    """Refuse a description of more than ``limits.max_triples`` triples."""
    if count > limits.max_triples:
        raise _refuse(f"the description has more than {limits.max_triples} triples",
                      limits.max_triples, "description_max_triples", "too_many_triples")


@lru_cache(maxsize=1)
def chain_properties() -> tuple[frozenset, frozenset]:
    """The properties that are steps of the transitive kinematic chain in ``ontologies/srdl.ttl``:
    (forward ones, whose subject comes first; backward ones, whose object comes first)."""
    from kb.robot.reasoning import srdl_axioms

    forward = {SRDL2_COMP.successorInKinematicChain}
    backward = {SRDL2_COMP.predecessorInKinematicChain}
    axioms = srdl_axioms()
    changed = True
    while changed:  # a handful of axioms: sub-properties and inverses until nothing is new
        changed = False
        for subject, predicate, obj in axioms:
            for found, other in ((forward, backward), (backward, forward)):
                if predicate == RDFS.subPropertyOf and obj in found and subject not in found:
                    found.add(subject)
                    changed = True
                if predicate == OWL.inverseOf and obj in found and subject not in other:
                    other.add(subject)
                    changed = True
                if predicate == OWL.inverseOf and subject in found and obj not in other:
                    other.add(obj)
                    changed = True
    return frozenset(forward), frozenset(backward)


def model_chain_edges(model: RobotModel) -> list[tuple]:
    """A robot model's kinematic chain as the steps :func:`check_chain_cost` counts
    (link ``succeedingJoint`` joint, joint ``succeedingLink`` link), before its SRDL exists."""
    edges = []
    for joint in model.joints.values():
        node = ("joint", joint.name)  # a URDF joint may share its name with a link
        edges.append((("link", joint.parent), SRDL2_COMP.succeedingJoint, node))
        edges.append((node, SRDL2_COMP.succeedingLink, ("link", joint.child)))
    return edges


def check_chain_cost(triples: Iterable[Triple], limits: DescriptionLimits) -> int:
    """Refuse a description whose kinematic chain would make the reasoner's closure too large.

    The chain's edges are the description's triples over :func:`chain_properties`; the
    closure of the two transitive properties holds one triple each way per pair of a node
    and a node it reaches, which is counted here by walking from every node, stopping as
    soon as the count passes the limit (so the walk costs at most the limit). The depth is
    the longest walk from a root, in joints (every second step).

    Returns the number of chain triples the closure will hold.

    Raises
    ------
    PayloadTooLarge
        A chain deeper than ``max_chain_depth`` joints (``chain_too_deep``), or a closure of
        more than ``max_chain_closure`` triples (``chain_closure_too_large``).
    """
    forward, backward = chain_properties()
    below: dict = defaultdict(set)
    for subject, predicate, obj in triples:
        if predicate in forward:
            below[subject].add(obj)
        elif predicate in backward:
            below[obj].add(subject)
    # The deepest chain, from the roots down (Kahn's order; nodes on a cycle are never
    # reached and are left to the closure count, for which a cycle is a clique).
    parents: dict = defaultdict(int)
    for children in below.values():
        for child in children:
            parents[child] += 1
    depth = {node: 0 for node in below if parents[node] == 0}
    frontier = list(depth)
    while frontier:
        node = frontier.pop()
        for child in below.get(node, ()):
            depth[child] = max(depth.get(child, 0), depth[node] + 1)
            parents[child] -= 1
            if parents[child] == 0:
                frontier.append(child)
    # Steps alternate link -> joint -> link (KnowRob's robot individual adds one step
    # before the root link), so a chain of n joints is 2n or 2n + 1 steps long.
    joints = max(depth.values(), default=0) // 2
    if joints > limits.max_chain_depth:
        raise _refuse(f"the robot's kinematic chain is {joints} joints deep", limits.max_chain_depth,
                      "description_max_chain_depth", "chain_too_deep")
    budget = limits.max_chain_closure // 2  # successor and predecessor triples
    pairs = 0
    for start in below:
        seen = set()
        stack = list(below[start])
        while stack:
            node = stack.pop()
            if node in seen:
                continue
            seen.add(node)
            pairs += 1
            if pairs > budget:
                raise _refuse("the closure of the robot's kinematic chain (links x chain depth) "
                              f"would hold more than {limits.max_chain_closure} triples",
                              limits.max_chain_closure, "description_max_chain_closure",
                              "chain_closure_too_large")
            stack.extend(below.get(node, ()))
    return 2 * pairs
