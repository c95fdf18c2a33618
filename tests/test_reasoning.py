"""The OWL 2 RL closure: reasonable agrees with owlrl, and only useful facts are kept."""

from __future__ import annotations

import owlrl
import pytest
from rdflib import BNode, Graph, Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS, XSD

from kb.robot.reasoning import closure, srdl_axioms, useful_inferences
from kb.robot.description import read_robot_description
from kb.robot.urdf import read_urdf
from kb.vocab import SRDL2_COMP
from tests.conftest import shared_file
from tests.robot_fixtures import MOBILE
from tests.test_srdl import srdl

#: The predicates and classes the service reads from the closure.
USED_PREDICATES = {SRDL2_COMP.successorInKinematicChain, SRDL2_COMP.predecessorInKinematicChain, RDF.type}


def _used(triples):
    return {t for t in triples if t[1] in USED_PREDICATES}


@pytest.mark.parametrize("description", ["mobile urdf", "tiny knowrob srdl", "turtlebot3 burger"])
def test_reasonable_and_owlrl_agree(description):
    if description == "mobile urdf":
        triples = read_urdf(MOBILE).srdl
    elif description == "tiny knowrob srdl":
        triples = read_robot_description(srdl(family="http://ias.cs.tum.edu/kb/")).srdl
    else:
        path = shared_file("urdf/turtlebot3_burger.urdf")
        triples = read_robot_description(path.read_bytes()).srdl
    fast = closure(triples)
    # The reference: owlrl over everything (literals included), with none of the
    # module's own filtering; of its closure, the new facts the service reads about the
    # description's own IRIs (chain links, and types outside OWL/RDF(S)).
    graph = Graph()
    graph.addN((s, p, o, graph) for s, p, o in list(triples) + list(srdl_axioms()))
    owlrl.DeductiveClosure(owlrl.OWLRL_Semantics).expand(graph)
    asserted = set(triples)
    own = {s for s, _, _ in triples if isinstance(s, URIRef)}
    reference = {(s, p, o) for s, p, o in graph - asserted if s in own and p in USED_PREDICATES
                 and not (p == RDF.type and str(o).startswith((str(OWL), str(RDFS), str(RDF))))}
    assert _used(fast) == reference
    # And owlrl, through the same filter as the service's reasoner, agrees on every fact.
    assert set(fast) == set(closure(triples, reasoner="owlrl"))
    # The walking the chain query relies on: the root reaches the laser through the closure.
    assert any(p == SRDL2_COMP.successorInKinematicChain for _, p, _ in fast)


def test_closure_walks_the_chain_and_types_the_joints():
    model = read_urdf(MOBILE)
    inferred = set(closure(model.srdl))
    root = URIRef(model.links["base_footprint"].iri)
    laser = URIRef(model.links["base_laser_link"].iri)
    joint = URIRef(model.joints["base_laser_joint"].iri)
    assert (root, SRDL2_COMP.successorInKinematicChain, laser) in inferred
    assert (laser, SRDL2_COMP.predecessorInKinematicChain, root) in inferred
    assert (joint, RDF.type, SRDL2_COMP.UrdfJoint) in inferred
    assert (laser, SRDL2_COMP.prededingJoint, joint) in inferred


def test_owlrl_faults_and_trivia_never_leave_the_module():
    individual = URIRef("http://example.org/r#m")
    zero = Literal("0.0", datatype=XSD.double)
    asserted = [(individual, URIRef("http://knowrob.org/kb/knowrob.owl#m00"), zero),
                (individual, RDF.type, OWL.NamedIndividual)]
    inferred = asserted + [
        (zero, OWL.sameAs, zero),                                  # literal subject
        (individual, OWL.sameAs, individual),                      # reflexive
        (individual, RDF.type, OWL.Thing),                         # trivial
        (individual, URIRef("http://knowrob.org/kb/knowrob.owl#m00"), Literal("0", datatype=XSD.double)),
        (BNode(), RDF.type, URIRef("http://www.daml.org/2002/03/agents/agent-ont#ErrorMessage")),
        (OWL.Thing, RDF.type, OWL.Class),                          # the schema's own closure
        (individual, RDF.type, SRDL2_COMP.UrdfJoint),              # the one useful fact
    ]
    assert useful_inferences(inferred, asserted) == [(individual, RDF.type, SRDL2_COMP.UrdfJoint)]


def test_unknown_reasoner_is_refused():
    with pytest.raises(ValueError):
        closure([], reasoner="pellet")
