"""Standard SPARQL clients, unchanged, against a real `roboearth serve` on loopback.

SPARQLWrapper (GET and POST, JSON and XML, CONSTRUCT as Turtle and as RDF/XML) and
rdflib's SPARQLStore (its default XML requests) read environments, robots and maps the
service itself stored: uploaded through the API, and made by a map request, before the
queries. Queries go through the query workers.
"""

from __future__ import annotations

import json
import urllib.request

import pytest
from rdflib import Graph, Literal, URIRef
from rdflib.namespace import RDFS
from rdflib.plugins.stores.sparqlstore import SPARQLStore
from SPARQLWrapper import GET, JSON, POST, POSTDIRECTLY, TURTLE, XML, SPARQLWrapper

from kb.service.demo import demo_octomap_bytes
from kb.tokens import TokenRegistry
from kb.vocab import RE
from tests.live_server import running_server
from tests.robots_for_tests import mobile_robot_urdf
from tests.service_client import multipart

BASE = "http://localhost:5000/kb/"
ENVIRONMENTS = {"kitchen": "TUM kitchen", "lab": "Robot lab", "hospital-ward": "Hospital ward 3"}
ROBOTS = {"rover": mobile_robot_urdf("rover", 0.25, 1.0), "tall": mobile_robot_urdf("tall", 0.4, 1.8)}
PREFIXES = "PREFIX re: <http://www.roboearth.org/kb/mapservice#>\n" \
           "PREFIX rdfs: <http://www.w3.org/2000/01/rdf-schema#>\n"
ENVIRONMENT_LABELS = PREFIXES + "SELECT ?uid ?label WHERE { GRAPH ?g { ?e a re:Environment ; re:uid ?uid ; rdfs:label ?label } } ORDER BY ?uid"
ROBOT_UIDS = PREFIXES + "SELECT ?robot ?uid WHERE { ?robot a re:Robot ; re:uid ?uid } ORDER BY ?uid"
MAPS_OF_KITCHEN = PREFIXES + (
    "CONSTRUCT { ?map re:mapKind ?kind } WHERE { GRAPH ?map { ?map re:forEnvironment "
    f"<{BASE}environments/kitchen> ; re:mapKind ?kind }} }}")


def _send(url: str, body: bytes, content_type: str, token: str | None = None) -> dict:
    headers = {"Content-Type": content_type, **({"Authorization": f"Bearer {token}"} if token else {})}
    with urllib.request.urlopen(urllib.request.Request(url, data=body, headers=headers), timeout=60) as response:
        return json.loads(response.read())


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """The server, and the kitchen's maps as the map request answered them: (url, {iri: kind})."""
    root = tmp_path_factory.mktemp("clients")
    token = TokenRegistry(root / "data").create("clients")
    with running_server(root / "data", root / "serve.log",
                        environment={"ROBOEARTH_QUERY_WORKERS": "2"}) as server:
        for uid, label in ENVIRONMENTS.items():
            _send(server.url + "/api/environments",
                  *multipart({"uid": uid, "label": label}, {"octomap": (f"{uid}.bt", demo_octomap_bytes())}), token)
        for uid, description in ROBOTS.items():
            _send(server.url + "/api/robots", *multipart({"uid": uid}, {"description": (f"{uid}.urdf", description)}),
                  token)
        answer = _send(server.url + "/api/map-requests", json.dumps({"environment": "kitchen", "robot": "rover"}).encode(),
                       "application/json")
        yield server.url, {entry["iri"]: entry["kind"] for entry in answer["maps"]}


@pytest.fixture(scope="module")
def endpoint(stored):
    return stored[0] + "/sparql"


@pytest.fixture(scope="module")
def kitchen_maps(stored):
    assert sorted(stored[1].values()) == ["localization", "navigation", "octomap"]
    return stored[1]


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
    assert bindings[0]["label"]["type"] == "literal"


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
    result = _wrapper(endpoint, f"ASK {{ GRAPH <{BASE}robots/tall/inferred> {{ ?s ?p ?o }} }}", JSON)
    assert result.convert()["boolean"] is True
    result = _wrapper(endpoint, f"ASK {{ GRAPH <{BASE}robots/nobody> {{ ?s ?p ?o }} }}", JSON)
    assert result.convert()["boolean"] is False


@pytest.mark.parametrize("method", [GET, POST])
def test_sparqlwrapper_construct_as_turtle(endpoint, kitchen_maps, method):
    result = _wrapper(endpoint, MAPS_OF_KITCHEN, TURTLE, method)
    assert result.response.headers["Content-Type"].startswith("text/turtle")
    graph = Graph().parse(data=result.convert(), format="turtle")
    # The kitchen's OctoMap revision and the two maps its map request made.
    assert {str(s): str(o) for s, _, o in graph} == kitchen_maps


# SPARQLWrapper parses RDF/XML into rdflib's ConjunctiveGraph, which rdflib 7 deprecates:
# the client's warning, not ours.
@pytest.mark.filterwarnings("ignore:ConjunctiveGraph is deprecated:DeprecationWarning")
def test_sparqlwrapper_construct_as_rdf_xml(endpoint, kitchen_maps):
    result = _wrapper(endpoint, MAPS_OF_KITCHEN, XML)
    assert result.response.headers["Content-Type"].startswith("application/rdf+xml")
    graph = result.convert()
    assert {str(s): str(o) for s, _, o in graph} == kitchen_maps


def test_sparqlwrapper_sees_a_syntax_error_as_a_bad_request(endpoint):
    from SPARQLWrapper.SPARQLExceptions import QueryBadFormed

    with pytest.raises(QueryBadFormed):
        _wrapper(endpoint, "SELECT * WHERE {", JSON)


def test_rdflib_sparqlstore_select_and_construct(endpoint, kitchen_maps):
    graph = Graph(store=SPARQLStore(endpoint))
    rows = list(graph.query(ROBOT_UIDS))
    assert [str(row.uid) for row in rows] == sorted(ROBOTS)
    constructed = graph.query(MAPS_OF_KITCHEN).graph
    assert {str(s): str(o) for s, _, o in constructed} == kitchen_maps
    labels = dict(graph.subject_objects(RDFS.label))
    assert str(labels[URIRef(f"{BASE}environments/lab")]) == ENVIRONMENTS["lab"]
    assert set(graph.objects(URIRef(f"{BASE}robots/tall"), RE.uid)) == {Literal("tall")}
