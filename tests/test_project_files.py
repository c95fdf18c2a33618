"""Every shipped ontology and query parses; every vocabulary term is documented."""

from __future__ import annotations

from importlib import resources

import pyoxigraph
import pytest
import rdflib
from rdflib.namespace import OWL, RDF, RDFS

from kb.sparql.named import load_named_queries
from kb.vocab import RE

ONTOLOGIES = sorted(p.name for p in resources.files("ontologies").iterdir() if p.name.endswith(".ttl"))
QUERIES = load_named_queries()


def test_there_are_ontologies_and_queries():
    assert "roboearth-service.ttl" in ONTOLOGIES
    assert QUERIES


@pytest.mark.parametrize("name", ONTOLOGIES)
def test_every_ontology_parses(name):
    text = resources.files("ontologies").joinpath(name).read_text(encoding="utf-8")
    graph = rdflib.Graph().parse(data=text, format="turtle")
    assert len(graph) > 0
    list(pyoxigraph.parse(text.encode(), format=pyoxigraph.RdfFormat.TURTLE))


@pytest.mark.parametrize("name", sorted(QUERIES))
def test_every_named_query_parses_and_describes_itself(name):
    query = QUERIES[name]
    assert query.description, f"{name}.rq needs a leading comment saying what it answers"
    result = pyoxigraph.Store().query(query.text)  # raises SyntaxError if it does not parse
    if not isinstance(result, pyoxigraph.QueryBoolean):
        list(result)
    for parameter in query.parameters:
        assert f"?{parameter}" in query.text or f"${parameter}" in query.text, (
            f"{name}.rq declares @param {parameter} but never uses ?{parameter}")


def test_every_term_of_our_vocabulary_has_a_label_and_a_comment():
    graph = rdflib.Graph()
    for name in ONTOLOGIES:
        graph.parse(data=resources.files("ontologies").joinpath(name).read_text(encoding="utf-8"),
                    format="turtle")
    kinds = (OWL.Class, OWL.ObjectProperty, OWL.DatatypeProperty, RDF.Property)
    terms = {s for kind in kinds for s in graph.subjects(RDF.type, kind) if str(s).startswith(str(RE))}
    assert terms
    undocumented = sorted(str(t) for t in terms
                          if graph.value(t, RDFS.label) is None or graph.value(t, RDFS.comment) is None)
    assert undocumented == []


def test_every_term_we_use_in_code_is_defined():
    graph = rdflib.Graph()
    for name in ONTOLOGIES:
        graph.parse(data=resources.files("ontologies").joinpath(name).read_text(encoding="utf-8"),
                    format="turtle")
    defined = {str(s) for s in graph.subjects(RDF.type, None)}
    used = set()
    for query in QUERIES.values():
        used.update(token for token in _re_terms(query.text))
    assert sorted(used - defined) == []


def _re_terms(text: str):
    import re

    for local in re.findall(r"\bre:([A-Za-z][A-Za-z0-9]*)", text):
        yield str(RE) + local
