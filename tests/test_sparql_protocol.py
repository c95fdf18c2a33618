"""The SPARQL 1.1 Protocol at /sparql: the W3C test manifest's cases, negotiation, refusals.

The cases of ``sparql/sparql11/protocol/manifest.ttl`` (w3c/rdf-tests) are transcribed
below, request by request, with the status and result format the manifest expects. They
run three times: on the in-memory store (queries in the request thread), on the on-disk
store, where queries go through the worker processes of :mod:`kb.sparql.workers`, and
through the production server's ASGI application (``server.asgi``, whose /sparql answers
on its event loop), driven through a2wsgi's ASGI-to-WSGI adapter by the same test client:
on the on-disk store, and on Oxigraph server (the engine answers over the loop's own
connections, :class:`kb.store.sparql_http._LoopConnections`).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from urllib.parse import quote

import pytest
from rdflib import RDF, Graph, Literal, URIRef

from kb.errors import NotAcceptable
from kb.knowledge import KnowledgeBase
from kb.sparql.results import negotiate
from kb.settings import Settings
from server.app import create_app

KASEI = "http://kasei.us/2009/09/sparql/data/"
FOAF_DOCUMENT = URIRef("http://xmlns.com/foaf/0.1/Document")
BASE = "http://localhost:5000/kb/"

BOOLEAN_TYPES = {"application/sparql-results+json", "application/sparql-results+xml"}
TABULAR_TYPES = BOOLEAN_TYPES | {"text/csv", "text/tab-separated-values"}
RDF_TYPES = {"text/turtle", "application/n-triples", "application/rdf+xml", "application/ld+json"}


def seed(knowledge_base: KnowledgeBase) -> None:
    """The manifest's data (each kasei.us graph says it is a foaf:Document) and a few
    graphs named the way the service names its resources."""
    for number in range(4):
        graph = f"{KASEI}data{number}.rdf"
        knowledge_base.store.add_to_graph(graph, [(URIRef(graph), RDF.type, FOAF_DOCUMENT)])
    label = URIRef("http://www.w3.org/2000/01/rdf-schema#label")
    environment = f"{BASE}environments/kitchen"
    knowledge_base.store.add_to_graph(environment, [
        (URIRef(environment), RDF.type, URIRef("http://knowrob.org/kb/knowrob.owl#SemanticEnvironmentMap")),
        (URIRef(environment), label, Literal("Kitchen, TUM", lang="en")),
    ])
    robot = f"{BASE}robots/pr2"
    knowledge_base.store.add_to_graph(robot, [
        (URIRef(robot), RDF.type, URIRef("http://knowrob.org/kb/srdl2-comp.owl#Robot")),
        (URIRef(robot), label, Literal("PR2 \"tab\there\"\nand a newline")),
    ])


@pytest.fixture(scope="module", params=["in_thread", "workers", "asgi", "asgi-remote"])
def mode(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def knowledge_base(mode, tmp_path_factory, engine_servers):
    data = tmp_path_factory.mktemp("protocol") / "data"
    settings = Settings.load({"data": str(data), "query_workers": 2, "query_row_limit": 50}, environ={})
    if mode == "asgi-remote":
        from kb.store.sparql_http import SparqlHttpStore
        from tests import engines

        engine = engine_servers("oxigraph-server")
        store = SparqlHttpStore(engine.query_url, engine.update_url)
        engines.clear(store)
        base = KnowledgeBase(settings, store=store)
    else:
        base = KnowledgeBase(settings, in_memory=mode == "in_thread")
    seed(base)
    yield base
    if mode == "asgi-remote":
        engines.clear(base.store)
    base.close()


@pytest.fixture(scope="module")
def client(mode, knowledge_base):
    config = {"KNOWLEDGE_BASE": knowledge_base, "TESTING": True}
    if mode.startswith("asgi"):
        from a2wsgi import ASGIMiddleware
        from werkzeug.test import Client

        from server.asgi import create_asgi_app

        app = ASGIMiddleware(create_asgi_app(config))
        return Client(app, create_app(config).response_class)
    return create_app(config).test_client()


def _store_contents(knowledge_base) -> tuple:
    rows = knowledge_base.store.query("SELECT ?g ?s ?p ?o WHERE { GRAPH ?g { ?s ?p ?o } }")
    return tuple(sorted(tuple(sorted(row.items())) for row in rows))


def _boolean(response) -> bool:
    if response.mimetype == "application/sparql-results+json":
        return response.get_json()["boolean"]
    root = ET.fromstring(response.data)
    return root.find("{http://www.w3.org/2005/sparql-results#}boolean").text == "true"


def _q(iri: str) -> str:
    return quote(iri, safe="")


DATA0 = _q(f"{KASEI}data0.rdf")
DATA1 = _q(f"{KASEI}data1.rdf")
DATA2 = _q(f"{KASEI}data2.rdf")
DATA3 = _q(f"{KASEI}data3.rdf")
ASK_DEFAULT_1_2 = (f"ASK {{ <{KASEI}data1.rdf> a ?type . <{KASEI}data2.rdf> a ?type . }}")
ASK_NAMED_1_2 = (f"ASK {{ GRAPH ?g1 {{ <{KASEI}data1.rdf> a ?type }} "
                 f"GRAPH ?g2 {{ <{KASEI}data2.rdf> a ?type }} }}")
ASK_FULL = (f"ASK {{\n  <{KASEI}data3.rdf> a ?type\n  GRAPH ?g1 {{ <{KASEI}data1.rdf> a ?type }}\n"
            f"  GRAPH ?g2 {{ <{KASEI}data2.rdf> a ?type }}\n}}")
ASK_MULTIPLE = (f"ASK FROM <{KASEI}data3.rdf> {{ GRAPH ?g1 {{ <{KASEI}data1.rdf> a ?type }} "
                f"GRAPH ?g2 {{ <{KASEI}data2.rdf> a ?type }} }}")

FORM = "application/x-www-form-urlencoded"
DIRECT = "application/sparql-query"
UPDATE = "application/sparql-update"

# name, method, path (as in the manifest), content type, body, status class, format, boolean
QUERY_CASES = [
    ("query_post_form", "POST", f"/sparql/?default-graph-uri={DATA0}", FORM,
     "query=ASK%20%7B%7D", 2, "boolean", True),
    ("query_dataset_default_graphs_get", "GET",
     f"/sparql/?query={_q(ASK_DEFAULT_1_2)}&default-graph-uri={DATA1}&default-graph-uri={DATA2}",
     None, None, 2, "boolean", True),
    ("query_dataset_default_graphs_post", "POST",
     f"/sparql/?default-graph-uri={DATA1}&default-graph-uri={DATA2}", DIRECT,
     ASK_DEFAULT_1_2, 2, "boolean", True),
    ("query_dataset_named_graphs_post", "POST",
     f"/sparql/?named-graph-uri={DATA1}&named-graph-uri={DATA2}", DIRECT,
     ASK_NAMED_1_2, 2, "boolean", True),
    ("query_dataset_named_graphs_get", "GET",
     f"/sparql/?query={_q(ASK_NAMED_1_2)}&named-graph-uri={DATA1}&named-graph-uri={DATA2}",
     None, None, 2, "boolean", True),
    ("query_dataset_full", "POST",
     f"/sparql/?default-graph-uri={DATA3}&named-graph-uri={DATA1}&named-graph-uri={DATA2}", DIRECT,
     ASK_FULL, 2, "boolean", True),
    # The manifest encodes the '&' between its two named-graph-uri values as %26, so the
    # request names ONE graph whose IRI contains "&named-graph-uri=": by Protocol 2.1.4
    # the protocol's dataset (that one empty graph) replaces the query's FROM and the
    # answer is false, although the manifest says true. We check status and format.
    ("query_multiple_dataset", "POST",
     f"/sparql/?named-graph-uri={DATA1}%26named-graph-uri%3D{DATA2}", DIRECT,
     ASK_MULTIPLE, 2, "boolean", None),
    ("query_get", "GET", f"/sparql/?query=ASK%20%7B%7D&default-graph-uri={DATA0}",
     None, None, 2, "boolean", True),
    ("query_content_type_select", "POST", f"/sparql/?default-graph-uri={DATA0}", DIRECT,
     "SELECT (1 AS ?value) {}", 2, "tabular", None),
    ("query_content_type_ask", "POST", f"/sparql/?default-graph-uri={DATA0}", DIRECT,
     "ASK {}", 2, "boolean", None),
    ("query_content_type_describe", "POST", f"/sparql/?default-graph-uri={DATA0}", DIRECT,
     "DESCRIBE <http://example.org/>", 2, "RDF", None),
    ("query_content_type_construct", "POST", f"/sparql/?default-graph-uri={DATA0}", DIRECT,
     "CONSTRUCT { <s> <p> 1 } WHERE {}", 2, "RDF", None),
    ("query_post_direct", "POST", "/sparql/", DIRECT, "ASK {}", 2, "boolean", True),
    ("bad_query_method", "PUT", f"/sparql/?query=ASK%20%7B%7D&default-graph-uri={DATA0}", FORM,
     "", 4, None, None),
    ("bad_multiple_queries", "GET", "/sparql/?query=ASK%20%7B%7D&query=SELECT%20%2A%20%7B%7D",
     None, None, 4, None, None),
    ("bad_query_wrong_media_type", "POST", "/sparql/", "text/plain", "ASK {}", 4, None, None),
    ("bad_query_missing_form_type", "POST", "/sparql/", None, "query=ASK%20%7B%7D", 4, None, None),
    ("bad_query_missing_direct_type", "POST", "/sparql/", None, "ASK {}", 4, None, None),
    ("bad_query_non_utf8", "POST", "/sparql/", "application/sparql-query; charset=UTF-16",
     "ASK {}".encode("utf-16"), 4, None, None),
    ("bad_query_syntax", "GET", "/sparql/?query=ASK%20%7B", None, None, 4, None, None),
]


@pytest.mark.parametrize("case", QUERY_CASES, ids=[case[0] for case in QUERY_CASES])
def test_the_manifest_query_cases(client, case):
    name, method, path, content_type, body, status_class, result_format, expected = case
    headers = {"Content-Type": content_type} if content_type else {}
    response = client.open(path, method=method, data=body, headers=headers)
    assert response.status_code // 100 == status_class, (name, response.status_code, response.data)
    if status_class == 4:
        error = response.get_json()["error"]
        assert error["code"] and error["message"]
        return
    allowed = {"boolean": BOOLEAN_TYPES, "tabular": TABULAR_TYPES, "RDF": RDF_TYPES}[result_format]
    assert response.mimetype in allowed
    if expected is not None:
        assert _boolean(response) is expected


def test_query_multiple_dataset_uses_the_protocol_dataset_over_from(client):
    response = client.post(f"/sparql/?named-graph-uri={DATA1}%26named-graph-uri%3D{DATA2}",
                           data=ASK_MULTIPLE, headers={"Content-Type": DIRECT})
    assert _boolean(response) is False
    # Given properly, the same two graphs make it true; without any, its own FROM counts.
    proper = client.post(f"/sparql?named-graph-uri={DATA1}&named-graph-uri={DATA2}",
                         data=ASK_MULTIPLE, headers={"Content-Type": DIRECT})
    assert _boolean(proper) is True
    only_from = client.post("/sparql", data=f"ASK FROM <{KASEI}data3.rdf> {{ <{KASEI}data1.rdf> ?p ?o }}",
                            headers={"Content-Type": DIRECT})
    assert _boolean(only_from) is False


def test_the_syntax_error_carries_the_parsers_message(client):
    response = client.get("/sparql?query=ASK%20%7B")
    assert response.status_code == 400
    error = response.get_json()["error"]
    assert error["code"] == "sparql_syntax"
    assert "error at 1:" in error["message"]


def test_a_wrong_method_is_405_and_a_wrong_body_type_415(client):
    response = client.put("/sparql?query=ASK%20%7B%7D")
    assert response.status_code == 405
    assert set(response.headers["Allow"].split(", ")) >= {"GET", "POST"}
    assert client.post("/sparql", data="ASK {}", headers={"Content-Type": "text/plain"}).status_code == 415
    assert client.post("/sparql", data="ASK {}").status_code == 415


# name, method, path, content type, body, follow-up ASK that the update would make true
UPDATE_CASES = [
    ("update_dataset_default_graph", "POST", f"/sparql/?using-graph-uri={DATA1}", UPDATE,
     "PREFIX foaf: <http://xmlns.com/foaf/0.1/>\nCLEAR ALL ;\nINSERT DATA { GRAPH <http://example.org/g> "
     "{ <http://example.org/s> a foaf:Document } }",
     "ASK { GRAPH <http://example.org/protocol-update-dataset-test/> { ?s ?p ?o } }"),
    ("update_dataset_default_graphs", "POST",
     f"/sparql/?using-graph-uri={DATA1}&using-graph-uri={DATA2}", UPDATE,
     "PREFIX dc: <http://purl.org/dc/terms/>\nDROP ALL ;\nINSERT { GRAPH "
     "<http://example.org/protocol-update-dataset-graphs-test/> { ?s a dc:BibliographicResource } }"
     " WHERE { ?s a <http://xmlns.com/foaf/0.1/Document> }",
     "ASK { GRAPH <http://example.org/protocol-update-dataset-graphs-test/> { ?s ?p ?o } }"),
    ("update_dataset_named_graphs", "POST",
     f"/sparql/?using-named-graph-uri={DATA1}&using-named-graph-uri={DATA2}", UPDATE,
     "DROP ALL ;\nINSERT { GRAPH <http://example.org/protocol-update-dataset-named-graphs-test/> "
     "{ ?s a <http://purl.org/dc/terms/BibliographicResource> } } WHERE { GRAPH ?g { ?s a "
     "<http://xmlns.com/foaf/0.1/Document> } }",
     "ASK { GRAPH <http://example.org/protocol-update-dataset-named-graphs-test/> { ?s ?p ?o } }"),
    ("update_dataset_full", "POST",
     f"/sparql/?using-graph-uri={DATA1}&using-named-graph-uri={DATA2}", UPDATE,
     "DROP ALL ;\nINSERT { GRAPH <http://example.org/protocol-update-dataset-full-test/> "
     "{ ?s <http://example.org/in> \"default\" } } WHERE { ?s a <http://xmlns.com/foaf/0.1/Document> }",
     "ASK { GRAPH <http://example.org/protocol-update-dataset-full-test/> { ?s ?p ?o } }"),
    ("update_post_form", "POST", "/sparql/", FORM, "update=CLEAR+ALL", f"ASK {{ <{KASEI}data1.rdf> ?p ?o }}"),
    ("update_post_direct", "POST", "/sparql/", UPDATE, "CLEAR ALL", f"ASK {{ <{KASEI}data1.rdf> ?p ?o }}"),
    ("update_base_uri", "POST", "/sparql/", UPDATE,
     "CLEAR GRAPH <http://example.org/protocol-base-test/> ;\nINSERT DATA { GRAPH "
     "<http://example.org/protocol-base-test/> { <http://example.org/s> <http://example.org/p> <test> } }",
     "ASK { GRAPH <http://example.org/protocol-base-test/> { ?s ?p ?o } }"),
    ("bad_update_get", "GET", "/sparql/?update=CLEAR%20ALL", None, None, None),
    ("bad_multiple_updates", "POST", "/sparql/", FORM, "update=CLEAR%20NAMED&update=CLEAR%20DEFAULT", None),
    ("bad_update_wrong_media_type", "POST", "/sparql/", "text/plain", "CLEAR NAMED", None),
    ("bad_update_missing_form_type", "POST", "/sparql/", None, "update=CLEAR%20NAMED", None),
    ("bad_update_non_utf8", "POST", "/sparql/", "application/sparql-update; charset=UTF-16",
     "CLEAR NAMED".encode("utf-16"), None),
    ("bad_update_syntax", "POST", "/sparql/", FORM, "update=CLEAR%20XYZ", None),
    ("bad_update_dataset_conflict", "POST", "/sparql/?using-named-graph-uri=http%3A%2F%2Fexample%2Fpeople",
     UPDATE, "PREFIX foaf: <http://xmlns.com/foaf/0.1/>\nWITH <http://example/addresses>\n"
     "DELETE { ?person foaf:givenName 'Bill' }\nINSERT { ?person foaf:givenName 'William' }\n"
     "WHERE { ?person foaf:givenName 'Bill' }", None),
]


@pytest.mark.parametrize("case", UPDATE_CASES, ids=[case[0] for case in UPDATE_CASES])
def test_the_manifest_update_cases_are_refused_and_change_nothing(client, knowledge_base, case):
    name, method, path, content_type, body, follow_up = case
    before = _store_contents(knowledge_base)
    headers = {"Content-Type": content_type} if content_type else {}
    response = client.open(path, method=method, data=body, headers=headers)
    assert response.status_code // 100 == 4, (name, response.status_code)
    error = response.get_json()["error"]
    # Refused as an update wherever the request says it is one; a body of unknown type is 415.
    untyped_post = method == "POST" and content_type in ("text/plain", None)
    assert error["code"] == ("unsupported_media_type" if untyped_post else "update_refused"), (name, error)
    assert _store_contents(knowledge_base) == before
    if follow_up is not None:
        check = client.post("/sparql/", data=follow_up, headers={"Content-Type": DIRECT})
        assert check.status_code == 200
        # What the update would have made true (or, for CLEAR ALL, false) is unchanged.
        assert _boolean(check) is ("data1.rdf" in follow_up)


@pytest.mark.parametrize("text", [
    "INSERT DATA { GRAPH <http://e/g> { <http://e/s> <http://e/p> 1 } }",
    "PREFIX e: <http://e/>\n# a comment\nDELETE WHERE { ?s ?p ?o }",
    "DROP ALL",
    "LOAD <http://example.org/data.ttl>",
])
def test_an_update_as_query_is_refused(client, knowledge_base, text):
    before = _store_contents(knowledge_base)
    for response in (client.get(f"/sparql?query={_q(text)}"),
                     client.post("/sparql", data={"query": text}),
                     client.post("/sparql", data=text, headers={"Content-Type": DIRECT})):
        assert response.status_code == 400
        assert response.get_json()["error"]["code"] in ("update_refused", "sparql_syntax")
    assert _store_contents(knowledge_base) == before


def test_service_is_refused(client):
    text = "SELECT * WHERE { SERVICE <http://127.0.0.1:1/sparql> { ?s ?p ?o } }"
    response = client.get(f"/sparql?query={_q(text)}")
    assert response.status_code == 400
    assert response.get_json()["error"]["code"] == "service_refused"


# -- the dataset ---------------------------------------------------------------------------

def _select(client, text, **params):
    query = "&".join(f"{key.replace('_', '-')}={_q(value)}" for key, values in params.items()
                     for value in values)
    response = client.get(f"/sparql?query={_q(text)}&{query}",
                          headers={"Accept": "application/sparql-results+json"})
    assert response.status_code == 200, response.data
    return response.get_json()["results"]["bindings"]


def test_without_a_dataset_the_default_graph_is_the_union_and_graph_reaches_each(client):
    rows = _select(client, "SELECT ?s WHERE { ?s a ?type }")
    assert {row["s"]["value"] for row in rows} >= {f"{KASEI}data1.rdf", f"{BASE}robots/pr2"}
    rows = _select(client, "SELECT ?g WHERE { GRAPH ?g { ?s a ?type } }")
    assert {row["g"]["value"] for row in rows} == {
        f"{KASEI}data{n}.rdf" for n in range(4)} | {f"{BASE}environments/kitchen", f"{BASE}robots/pr2"}


def test_the_protocol_dataset_limits_what_the_query_sees(client):
    rows = _select(client, "SELECT ?s WHERE { ?s a ?type }", default_graph_uri=[f"{BASE}robots/pr2"])
    assert [row["s"]["value"] for row in rows] == [f"{BASE}robots/pr2"]
    rows = _select(client, "SELECT ?g WHERE { GRAPH ?g { ?s ?p ?o } }",
                   named_graph_uri=[f"{BASE}environments/kitchen"])
    assert {row["g"]["value"] for row in rows} == {f"{BASE}environments/kitchen"}


def test_a_bad_graph_iri_is_400(client):
    response = client.get("/sparql?query=ASK%20%7B%7D&default-graph-uri=not%20an%20iri")
    assert response.status_code == 400
    assert response.get_json()["error"]["code"] == "bad_iri"


# -- content negotiation ----------------------------------------------------------------

SELECT_ROBOT = f"SELECT ?label WHERE {{ <{BASE}robots/pr2> <http://www.w3.org/2000/01/rdf-schema#label> ?label }}"
CONSTRUCT_ROBOT = f"CONSTRUCT WHERE {{ <{BASE}robots/pr2> ?p ?o }}"


@pytest.mark.parametrize("accept, expected", [
    ("application/sparql-results+json", "application/sparql-results+json"),
    ("application/sparql-results+xml", "application/sparql-results+xml"),
    ("text/csv", "text/csv"),
    ("text/tab-separated-values", "text/tab-separated-values"),
    ("*/*", "application/sparql-results+json"),
    (None, "application/sparql-results+json"),
    ("text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8", "application/sparql-results+xml"),
    ("application/sparql-results+json,application/json,text/javascript,application/javascript",
     "application/sparql-results+json"),
    ("text/csv;q=0.5, application/sparql-results+xml", "application/sparql-results+xml"),
    ("text/*", "text/csv"),
])
def test_select_results_by_accept(client, accept, expected):
    headers = {"Accept": accept} if accept else {}
    # By POST: a browser's GET is sent to the query page instead (tested below).
    response = client.post("/sparql", data={"query": SELECT_ROBOT}, headers=headers)
    assert response.status_code == 200
    assert response.mimetype == expected
    assert "Accept" in response.headers["Vary"]
    assert "tab" in response.get_data(as_text=True)


@pytest.mark.parametrize("accept, expected", [
    ("text/turtle", "text/turtle"),
    ("application/n-triples", "application/n-triples"),
    ("application/rdf+xml", "application/rdf+xml"),
    ("application/ld+json", "application/ld+json"),
    ("*/*", "text/turtle"),
    ("application/turtle,text/turtle", "text/turtle"),
])
def test_construct_results_by_accept(client, accept, expected):
    response = client.get(f"/sparql?query={_q(CONSTRUCT_ROBOT)}", headers={"Accept": accept})
    assert response.status_code == 200
    assert response.mimetype == expected
    if expected == "application/ld+json":  # rdflib's JSON-LD parser warns (ConjunctiveGraph)
        (node,) = json.loads(response.data)
        assert node["@id"] == f"{BASE}robots/pr2" and len(node) == 3
        return
    parsed = Graph().parse(data=response.data, format={"text/turtle": "turtle", "application/n-triples": "nt",
                                                        "application/rdf+xml": "xml"}[expected])
    assert len(parsed) == 2


def test_select_results_carry_the_terms_exactly(client):
    response = client.get(f"/sparql?query={_q(SELECT_ROBOT)}", headers={"Accept": "application/sparql-results+xml"})
    root = ET.fromstring(response.data)
    literal = root.find(".//{http://www.w3.org/2005/sparql-results#}literal")
    assert literal.text == "PR2 \"tab\there\"\nand a newline"
    labels = 'SELECT ?l WHERE { ?e <http://www.w3.org/2000/01/rdf-schema#label> ?l FILTER(lang(?l) = "en") }'
    environment = client.get(f"/sparql?query={_q(labels)}")
    (row,) = environment.get_json()["results"]["bindings"]
    assert row["l"] == {"type": "literal", "value": "Kitchen, TUM", "xml:lang": "en"}


def test_406_when_nothing_fits(client):
    response = client.get(f"/sparql?query={_q(SELECT_ROBOT)}", headers={"Accept": "image/png"})
    assert response.status_code == 406
    assert response.get_json()["error"]["code"] == "not_acceptable"
    # A graph type for a SELECT: acceptable for some query, not for this one.
    response = client.get(f"/sparql?query={_q(SELECT_ROBOT)}", headers={"Accept": "text/turtle"})
    assert response.status_code == 406
    response = client.get(f"/sparql?query={_q(CONSTRUCT_ROBOT)}", headers={"Accept": "text/csv"})
    assert response.status_code == 406


def test_format_parameters_are_honoured_or_ignored_never_an_error(client):
    response = client.get(f"/sparql?query={_q(SELECT_ROBOT)}&format=csv&output=csv&results=csv")
    assert response.mimetype == "text/csv"
    response = client.get(f"/sparql?query={_q(SELECT_ROBOT)}&format=nonsense&output=xml&results=42&foo=bar")
    assert response.status_code == 200
    assert response.mimetype == "application/sparql-results+xml"
    response = client.post("/sparql", data={"query": CONSTRUCT_ROBOT, "format": "json"})
    assert response.mimetype == "application/ld+json"


def test_the_endpoint_is_at_sparql_without_a_slash(client):
    assert client.get("/sparql?query=ASK%20%7B%7D").status_code == 200
    assert client.post("/sparql", data={"query": "ASK {}"}).status_code == 200


def test_missing_and_empty_queries_are_400(client):
    assert client.get("/sparql").get_json()["error"]["code"] == "missing_query"
    assert client.get("/sparql?query=").get_json()["error"]["code"] == "empty_query"
    assert client.post("/sparql?query=ASK%20%7B%7D", data="ASK {}",
                       headers={"Content-Type": DIRECT}).status_code == 400


def test_a_get_query_string_is_read_as_werkzeug_reads_it(client):
    # The production server reads a SPARQL client's GET without werkzeug's request (its
    # own reading of the query string, werkzeug's where that one does not apply): the
    # same answers and refusals on every path.
    def code(query_string: bytes) -> str:
        return client.get("/sparql?" + query_string.decode("latin-1")).get_json()["error"]["code"]

    assert code(b"query=ASK%20%7B%7D&query=ASK%20%7B%7D") == "multiple_queries"
    assert code(b"update=INSERT%20DATA%20%7B%7D&query=ASK%20%7B%7D") == "update_refused"
    # Escapes that do not spell UTF-8 are werkzeug's to read: a replacement character.
    assert code(b"query=ASK%20%7B%7D%ff") == "sparql_syntax"
    assert code(b"Query=ASK%20%7B%7D") == "missing_query"    # names are case-sensitive
    # A % that escapes nothing stays a %, as werkzeug reads it: here inside a string.
    response = client.get("/sparql?query=ASK%20%7B%20FILTER(%22a%%22%20!=%20%22%22)%20%7D")
    assert response.status_code == 200 and _boolean(response) is True
    plus = client.get("/sparql?query=ASK+%7B%7D&format=json")  # + is a space
    assert plus.status_code == 200 and plus.mimetype == "application/sparql-results+json"


def test_the_row_limit_refuses_a_bigger_answer(client):
    text = "SELECT ?n WHERE { VALUES ?n { " + " ".join(str(n) for n in range(51)) + " } }"
    response = client.get(f"/sparql?query={_q(text)}")
    assert response.status_code == 400
    assert response.get_json()["error"]["code"] == "too_many_rows"
    exactly = "SELECT ?n WHERE { VALUES ?n { " + " ".join(str(n) for n in range(50)) + " } }"
    assert len(client.get(f"/sparql?query={_q(exactly)}").get_json()["results"]["bindings"]) == 50
    construct = ("CONSTRUCT { ?n <http://e/p> 1 } WHERE { VALUES ?n { "
                 + " ".join(f"<http://e/{n}>" for n in range(51)) + " } }")
    assert client.get(f"/sparql?query={_q(construct)}").get_json()["error"]["code"] == "too_many_rows"


def test_a_query_sees_writes_made_before_it(client, knowledge_base):
    graph = f"{BASE}maps/fresh"
    try:
        knowledge_base.store.add_to_graph(graph, [(URIRef(graph), RDF.type, URIRef("http://e/Map"))])
        assert _boolean(client.get(f"/sparql?query={_q(f'ASK {{ <{graph}> a ?t }}')}")) is True
        knowledge_base.store.drop_graph(graph)
        assert _boolean(client.get(f"/sparql?query={_q(f'ASK {{ <{graph}> a ?t }}')}")) is False
    finally:
        knowledge_base.store.drop_graph(graph)


# -- negotiation, without HTTP -------------------------------------------------------------

def test_negotiate_picks_per_kind_and_refuses_only_when_nothing_fits():
    assert negotiate("text/turtle") == {"solutions": None, "graph": "turtle"}
    assert negotiate("application/xml") == {"solutions": "xml", "graph": "rdfxml"}
    assert negotiate("application/sparql-results+json;q=0, */*;q=0.1")["solutions"] == "xml"
    with pytest.raises(NotAcceptable) as raised:
        negotiate("image/png, text/html")
    assert raised.value.status == 406 and raised.value.code == "not_acceptable"


@pytest.mark.parametrize("text, service, dataset", [
    ("SELECT * WHERE { SERVICE <http://x/> { ?s ?p ?o } }", True, False),
    ("select * { service silent ?endpoint { } }", True, False),
    # An escaped '#' or quote in a prefixed name is neither a comment nor a string.
    (r"PREFIX ex: <http://e/> SELECT * { OPTIONAL { ?s ex:p\# ?o } SERVICE <http://127.0.0.1:1/> { ?a ?b ?c } }",
     True, False),
    (r"PREFIX ex: <http://e/> SELECT * { ?s ex:a\' ?o . SERVICE <http://127.0.0.1:1/> { ?a ?b ?c } } # '",
     True, False),
    ('SELECT * WHERE { ?s <http://x/SERVICE#FROM> "SERVICE FROM" } # SERVICE FROM', False, False),
    ("SELECT * WHERE { ?s ?p '''a\nSERVICE\nb''' }", False, False),
    ("SELECT * FROM <http://g/1> WHERE { ?s ?p ?o }", False, True),
    ("ASK FROM NAMED <http://g/1> { GRAPH ?g { ?s ?p ?o } }", False, True),
])
def test_keywords_are_found_in_the_syntax_only(text, service, dataset):
    from kb.sparql.checks import check_public_query

    if service:
        with pytest.raises(Exception) as raised:
            check_public_query(text)
        # rdflib cannot read ``ex:p\#`` (a valid local name): refused all the same.
        assert raised.value.code in ("service_refused", "sparql_syntax")
    else:
        assert check_public_query(text).states_its_dataset is dataset


def test_a_browser_opening_a_query_url_gets_the_query_page(client):
    browser = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8"
    response = client.get("/sparql", query_string={"query": "ASK {}"}, headers={"Accept": browser})
    assert response.status_code == 303
    assert response.headers["Location"].startswith("/query?query=ASK")
    page = client.get(response.headers["Location"])
    assert page.status_code == 200 and b"yes" in page.data
    # Clients that ask for anything, or name a format, get the answer itself.
    assert client.get("/sparql", query_string={"query": "ASK {}"}, headers={"Accept": "*/*"}).status_code == 200
    named = client.get("/sparql", query_string={"query": "ASK {}", "format": "json"}, headers={"Accept": browser})
    assert named.status_code == 200 and named.mimetype == "application/sparql-results+json"
