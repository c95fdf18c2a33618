"""Standard SPARQL clients, unchanged, against a real `roboearth serve` on loopback.

SPARQLWrapper (GET and POST, JSON and XML, CONSTRUCT as Turtle and as RDF/XML) and
rdflib's SPARQLStore (its default XML requests) read environments, robots and maps
that were stored before the server started. Queries go through the query workers.
"""

from __future__ import annotations

import pytest
from rdflib import Graph, Literal, URIRef
from rdflib.namespace import RDFS
from rdflib.plugins.stores.sparqlstore import SPARQLStore
from SPARQLWrapper import GET, JSON, POST, POSTDIRECTLY, TURTLE, XML, SPARQLWrapper

from kb.knowledge import KnowledgeBase
from kb.settings import Settings
from kb.vocab import RE
from tests.live_server import running_server
from tests.sparql_data import ENVIRONMENTS, ROBOTS, seed

BASE = "http://localhost:5000/kb/"
PREFIXES = "PREFIX re: <http://www.roboearth.org/kb/mapservice#>\n" \
           "PREFIX rdfs: <http://www.w3.org/2000/01/rdf-schema#>\n"
ENVIRONMENT_LABELS = PREFIXES + "SELECT ?uid ?label WHERE { GRAPH ?g { ?e a re:Environment ; re:uid ?uid ; rdfs:label ?label } } ORDER BY ?uid"
ROBOT_UIDS = PREFIXES + "SELECT ?robot ?uid WHERE { ?robot a re:Robot ; re:uid ?uid } ORDER BY ?uid"
MAPS_OF_KITCHEN = PREFIXES + (
    "CONSTRUCT { ?map re:mapKind ?kind } WHERE { GRAPH ?map { ?map re:forEnvironment "
    f"<{BASE}environments/kitchen> ; re:mapKind ?kind }} }}")


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("clients")
    knowledge_base = KnowledgeBase(Settings.load({"data": str(root / "data")}, environ={}))
    try:
        seed(knowledge_base, maps=6)
    finally:
        knowledge_base.close()
    with running_server(root / "data", root / "serve.log",
                        environment={"ROBOEARTH_QUERY_WORKERS": "2"}) as server:
        yield server.url + "/sparql"


def _wrapper(endpoint, query, return_format, method=GET):
    client = SPARQLWrapper(endpoint)
    client.setQuery(query)
    client.setReturnFormat(return_format)
    if method == POSTDIRECTLY:
        client.setMethod(POST)
        client.setRequestMethod(POSTDIRECTLY)
    else:
        client.setMethod(method)
    return client.query()


@pytest.mark.parametrize("method", [GET, POST, POSTDIRECTLY])
def test_sparqlwrapper_select_as_json(endpoint, method):
    result = _wrapper(endpoint, ENVIRONMENT_LABELS, JSON, method)
    assert result.response.headers["Content-Type"].startswith("application/sparql-results+json")
    bindings = result.convert()["results"]["bindings"]
    assert [(row["uid"]["value"], row["label"]["value"]) for row in bindings] == sorted(ENVIRONMENTS.items())
    assert bindings[0]["label"]["xml:lang"] == "en"


@pytest.mark.parametrize("method", [GET, POST])
def test_sparqlwrapper_select_as_xml(endpoint, method):
    result = _wrapper(endpoint, ROBOT_UIDS, XML, method)
    assert result.response.headers["Content-Type"].startswith("application/sparql-results+xml")
    document = result.convert()
    uids = [node.firstChild.data for node in document.getElementsByTagName("literal")]
    assert uids == sorted(ROBOTS)
    robots = [node.firstChild.data for node in document.getElementsByTagName("uri")]
    assert robots == [f"{BASE}robots/{uid}" for uid in sorted(ROBOTS)]


def test_sparqlwrapper_ask(endpoint):
    result = _wrapper(endpoint, f"ASK {{ GRAPH <{BASE}robots/pr2> {{ ?s ?p ?o }} }}", JSON)
    assert result.convert()["boolean"] is True


@pytest.mark.parametrize("method", [GET, POST])
def test_sparqlwrapper_construct_as_turtle(endpoint, method):
    result = _wrapper(endpoint, MAPS_OF_KITCHEN, TURTLE, method)
    assert result.response.headers["Content-Type"].startswith("text/turtle")
    graph = Graph().parse(data=result.convert(), format="turtle")
    # Maps 0 and 3 of seed() are the kitchen's, both localization maps.
    assert {(str(s), str(o)) for s, _, o in graph} == {
        (f"{BASE}maps/map-00000", "localization"), (f"{BASE}maps/map-00003", "localization")}


# SPARQLWrapper parses RDF/XML into rdflib's ConjunctiveGraph, which rdflib 7 deprecates:
# the client's warning, not ours.
@pytest.mark.filterwarnings("ignore:ConjunctiveGraph is deprecated:DeprecationWarning")
def test_sparqlwrapper_construct_as_rdf_xml(endpoint):
    result = _wrapper(endpoint, MAPS_OF_KITCHEN, XML)
    assert result.response.headers["Content-Type"].startswith("application/rdf+xml")
    graph = result.convert()
    assert len(graph) == 2


def test_sparqlwrapper_sees_a_syntax_error_as_a_bad_request(endpoint):
    from SPARQLWrapper.SPARQLExceptions import QueryBadFormed

    with pytest.raises(QueryBadFormed):
        _wrapper(endpoint, "SELECT * WHERE {", JSON)


def test_rdflib_sparqlstore_select_and_construct(endpoint):
    graph = Graph(store=SPARQLStore(endpoint))
    rows = list(graph.query(ROBOT_UIDS))
    assert [str(row.uid) for row in rows] == sorted(ROBOTS)
    constructed = graph.query(MAPS_OF_KITCHEN).graph
    assert len(constructed) == 2
    labels = dict(graph.subject_objects(RDFS.label))
    assert str(labels[URIRef(f"{BASE}environments/lab")]) == ENVIRONMENTS["lab"]
    assert set(graph.objects(URIRef(f"{BASE}robots/amigo"), RE.uid)) == {Literal("amigo")}
