"""OWL 2 RL closure of a robot's SRDL with the service's SRDL axioms (``ontologies/srdl.ttl``).

The service uses the `reasonable` reasoner (Rust, ~0.15 s on the PR2); owlrl (pure Python,
~13 s with KnowRob's whole srdl2-comp.owl) stays available as the reference the tests
compare against. Either way only the useful new facts about the robot's own individuals
leave this module (:func:`useful_inferences`): owlrl's known faults (it reports
``"0.0"^^xsd:double`` as a datatype error and emits ``owl:sameAs`` triples with literal
subjects), reflexive ``owl:sameAs``, and trivial typings (``owl:Thing``,
``owl:NamedIndividual``) never reach the store, where every triple costs ~20 µs on disk.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache
from importlib import resources

from rdflib import BNode, Graph, Literal, URIRef
from rdflib.namespace import OWL, RDF, RDFS

from kb.robot.limits import DescriptionLimits, check_chain_cost
from kb.store import Triple, parse_rdf

REASONERS = ("reasonable", "owlrl")
SCHEMA_NAMESPACES = (str(OWL), str(RDFS), str(RDF))


@lru_cache(maxsize=1)
def srdl_axioms() -> tuple[Triple, ...]:
    """The triples of ``ontologies/srdl.ttl``."""
    text = resources.files("ontologies").joinpath("srdl.ttl").read_bytes()
    return tuple(parse_rdf(text, "turtle"))


def closure(triples: Iterable[Triple], *, reasoner: str = "reasonable",
            limits: DescriptionLimits | None = None) -> list[Triple]:
    """The new facts OWL 2 RL derives about the description's individuals with the SRDL axioms.

    Parameters
    ----------
    triples:
        The robot's SRDL (IRIs normalised).
    reasoner:
        ``reasonable`` (fast, the default) or ``owlrl`` (the reference).
    limits:
        The kinematic chain's bounds (:func:`kb.robot.limits.check_chain_cost`), checked
        before the reasoner starts; the settings' defaults if ``None``.

    Returns
    -------
    The inferred triples that are not already asserted, filtered by :func:`useful_inferences`.

    Raises
    ------
    PayloadTooLarge
        The chain is deeper, or its closure larger, than ``limits`` allow.
    """
    asserted = list(triples)
    check_chain_cost(asserted, limits or DescriptionLimits.from_settings())
    # The axioms say nothing about values (no datatype property has a domain, range or
    # restriction), so literal-valued triples can derive nothing useful: leaving them out
    # halves the reasoner's work and is where owlrl's literal faults come from.
    data = [t for t in asserted if not isinstance(t[2], Literal)] + list(srdl_axioms())
    if reasoner == "reasonable":
        import reasonable

        engine = reasonable.PyReasoner()
        engine.from_graph(data)
        inferred = engine.reason()
    elif reasoner == "owlrl":
        import owlrl

        graph = Graph()
        graph.addN((s, p, o, graph) for s, p, o in data)
        owlrl.DeductiveClosure(owlrl.OWLRL_Semantics).expand(graph)
        inferred = list(graph)
    else:
        raise ValueError(f"unknown reasoner {reasoner!r}; use one of {REASONERS}")
    return useful_inferences(inferred, asserted)


def useful_inferences(inferred: Iterable[Triple], asserted: list[Triple]) -> list[Triple]:
    """Keep the facts worth storing: new, about an individual of the description, not trivial.

    Dropped: anything asserted already; subjects that are not IRIs or blank nodes of the
    description's own individuals (so the axioms' own closure, owlrl's literal-subject
    sameAs and its datatype-error reports go); literal objects (the axioms derive no
    values, so a new literal is only a reasoner re-writing one, e.g. owlrl's ``0.0``);
    ``owl:sameAs``; typings into OWL/RDF(S) classes such as ``owl:Thing``; any schema
    predicate other than ``rdf:type``.
    """
    known = set(asserted)
    schema_terms = {s for s, p, o in asserted
                    if p == RDF.type and isinstance(o, URIRef) and str(o).startswith(SCHEMA_NAMESPACES)
                    and o not in (OWL.NamedIndividual, OWL.Thing)}
    individuals = {s for s, _, _ in asserted if isinstance(s, (URIRef, BNode))} - schema_terms
    # The reasoner makes a new object for every term of every triple: the asserted ones
    # stand in for them, so that the result holds each term once (and pickles small).
    terms = {term: term for triple in asserted for term in triple}
    one = terms.setdefault
    return [(one(s, s), one(p, p), one(o, o)) for s, p, o in set(inferred) - known
            if s in individuals and isinstance(o, (URIRef, BNode))
            and (p == RDF.type and not str(o).startswith(SCHEMA_NAMESPACES)
                 or not str(p).startswith(SCHEMA_NAMESPACES))]
