"""The RDF store: persistence, atomic replacement, injection-proof bindings, read-only queries."""

from __future__ import annotations

import json
import sys

import pytest
from rdflib import BNode, Literal, URIRef
from rdflib.namespace import RDFS, XSD

from kb.errors import BadInput, RoboEarthError
from kb.knowledge import KnowledgeBase
from kb.sparql.checks import is_update
from kb.store import OxigraphStore, Rows
from tests import engines
from tests.conftest import store_settings

G = "http://example.org/graphs/one"
S = URIRef("http://example.org/thing")


def labels(store, graph=G):
    rows = store.query("SELECT ?g ?label WHERE { GRAPH ?g { ?s ?p ?label } }", {"g": URIRef(graph)})
    return sorted(str(row["label"]) for row in rows)


def test_on_disk_store_keeps_its_graphs_when_reopened(tmp_path):
    store = OxigraphStore(tmp_path / "store")
    store.replace_graph(G, [(S, RDFS.label, Literal("kept"))])
    store.close()
    reopened = OxigraphStore(tmp_path / "store")
    assert reopened.graph_names() == [G]
    assert labels(reopened) == ["kept"]
    reopened.close()


def test_replace_graph_swaps_the_whole_graph(graph_store):
    store = graph_store
    store.replace_graph(G, [(S, RDFS.label, Literal("old")), (S, RDFS.comment, Literal("old too"))])
    store.replace_graph(G, [(S, RDFS.label, Literal("new"))])
    assert labels(store) == ["new"]


def test_failure_while_replacing_keeps_the_old_graph(graph_store):
    store = graph_store
    store.replace_graph(G, [(S, RDFS.label, Literal("old"))])

    def triples_that_fail_half_way():
        yield (S, RDFS.label, Literal("new"))
        raise RuntimeError("the producer died")

    with pytest.raises(RuntimeError):
        store.replace_graph(G, triples_that_fail_half_way())
    assert labels(store) == ["old"]


def test_a_failing_update_changes_nothing(graph_store, store_kind):
    store = graph_store
    store.replace_graph(G, [(S, RDFS.label, Literal("old"))])
    # pyoxigraph's own error embedded; a server's failure answer, named, over HTTP.
    failure = RuntimeError if store_kind == "embedded" else RoboEarthError
    with pytest.raises(failure) as caught:
        # The second operation fails (no such graph), so the first must not stick.
        store.update(f"DROP GRAPH <{G}> ; DROP GRAPH <http://example.org/absent>")
    assert type(caught.value) is failure
    # Each engine names the graph it refused (Virtuoso: one it never saw created).
    assert "does not exist" in str(caught.value) or "not been explicitly created" in str(caught.value)
    if store_kind != "embedded":
        assert caught.value.code == "store_failed"
    assert labels(store) == ["old"]


def test_terms_round_trip_through_the_store(graph_store):
    store = graph_store
    triples = [
        (S, RDFS.label, Literal("Küche", lang="de")),
        (S, URIRef("http://example.org/height"), Literal("0.303", datatype=XSD.double)),
        (S, URIRef("http://example.org/part"), BNode("b1")),
        (S, RDFS.comment, Literal('quote " and\nnewline')),
    ]
    store.replace_graph(G, triples)
    got = store.query("CONSTRUCT { ?s ?p ?o } WHERE { GRAPH ?g { ?s ?p ?o } }", {"g": URIRef(G)})
    objects = {str(p): o for _, p, o in got}
    assert objects[str(RDFS.label)] == Literal("Küche", lang="de")
    assert objects["http://example.org/height"] == Literal("0.303", datatype=XSD.double)
    assert objects[str(RDFS.comment)] == Literal('quote " and\nnewline')
    assert isinstance(objects["http://example.org/part"], BNode)


def test_drop_graph_removes_only_that_graph(graph_store):
    store = graph_store
    store.replace_graph(G, [(S, RDFS.label, Literal("a"))])
    store.replace_graph(G + "2", [(S, RDFS.label, Literal("b"))])
    store.drop_graph(G)
    store.drop_graph("http://example.org/never-there")
    assert store.graph_names() == [G + "2"]


HOSTILE = 'x" } ; DROP ALL ; #'


@pytest.mark.parametrize("value", [Literal(HOSTILE), HOSTILE])
def test_a_bound_literal_stays_an_inert_literal(graph_store, value):
    store = graph_store
    store.replace_graph(G, [(S, RDFS.label, Literal("safe"))])
    rows = store.query("SELECT ?s ?label WHERE { GRAPH ?g { ?s ?p ?label } }", {"label": value})
    assert len(rows) == 0
    store.add_to_graph(G, [(S, RDFS.comment, Literal(HOSTILE))])
    rows = store.query("SELECT ?s ?label WHERE { GRAPH ?g { ?s ?p ?label } }", {"label": value})
    assert [row["s"] for row in rows] == [S]
    assert store.graph_names() == [G]
    assert labels(store) == sorted(["safe", HOSTILE])


def test_a_hostile_iri_is_refused_not_pasted(graph_store):
    store = graph_store
    with pytest.raises(BadInput) as caught:
        store.query("SELECT * WHERE { ?s ?p ?o }", {"s": URIRef("http://x/> } ; DROP ALL ; #")})
    assert caught.value.code == "bad_iri"


@pytest.fixture(params=["in memory", "on disk", "oxigraph-server", "virtuoso"])
def public(request, tmp_path, engine_servers):
    """A knowledge base whose public queries run in-thread (in memory), in workers (on
    disk) or on a SPARQL server."""
    kind = "embedded" if request.param in ("in memory", "on disk") else request.param
    settings = store_settings(kind, engine_servers, tmp_path / "data", query_row_limit=20)
    knowledge_base = KnowledgeBase(settings, in_memory=request.param == "in memory")
    if kind != "embedded":
        engines.clear(knowledge_base.store)
    yield knowledge_base
    knowledge_base.close()


@pytest.mark.parametrize("text", [
    "INSERT DATA { GRAPH <http://example.org/g> { <http://a> <http://b> <http://c> } }",
    "DROP ALL",
    "PREFIX ex: <http://example.org/>\n# a comment\nDELETE WHERE { ?s ?p ?o }",
    "clear all",
    "LOAD <http://example.org/remote.ttl>",
])
def test_the_read_only_entry_point_refuses_updates(public, text):
    public.store.replace_graph(G, [(S, RDFS.label, Literal("kept"))])
    assert is_update(text)
    with pytest.raises(BadInput) as caught:
        public.public_query(text)
    assert caught.value.code == "update_refused"
    assert labels(public.store) == ["kept"]


def test_an_update_no_parser_reads_as_one_still_cannot_write(public):
    public.store.replace_graph(G, [(S, RDFS.label, Literal("kept"))])
    text = "SELECT * WHERE { ?s ?p ?o } ; DROP ALL"
    assert not is_update(text)
    with pytest.raises(BadInput) as caught:
        public.public_query(text)
    assert caught.value.code == "sparql_syntax"
    assert labels(public.store) == ["kept"]


@pytest.mark.parametrize("text", [
    "SELECT * WHERE { SERVICE <http://127.0.0.1:9/> { ?s ?p ?o } }",
    "SELECT * WHERE { OPTIONAL { \\u0053ERVICE <http://127.0.0.1:9/> { ?s ?p ?o } } }",
    "PREFIX ep: <http://127.0.0.1:9/>\nASK { FILTER EXISTS { SeRvIcE SILENT ep:x { ?s ?p ?o } } }",
])
def test_every_store_refuses_service_on_the_parse_tree(public, text):
    with pytest.raises(BadInput) as caught:
        public.public_query(text)
    assert caught.value.code == "service_refused"


def test_every_store_reads_a_query_s_own_dataset(public):
    public.store.replace_graph(G, [(S, RDFS.label, Literal("in g"))])
    public.store.replace_graph(G + "2", [(S, RDFS.label, Literal("in g2"))])
    rows = public.public_query(f"SELECT ?o FROM <{G}2> WHERE {{ ?s <{RDFS.label}> ?o }}")
    assert [str(row["o"]) for row in rows] == ["in g2"]
    triples = public.public_query(f"CONSTRUCT {{ ?s ?p ?o }} WHERE {{ GRAPH <{G}> {{ ?s ?p ?o }} }}")
    assert [str(o) for _, _, o in triples] == ["in g"]


@pytest.mark.parametrize("text", [
    'SELECT * WHERE { ?s ?p ?o FILTER(<bif:contains>(?o, "x")) }',
    'SELECT * WHERE { ?s ?p ?o FILTER(<b\\u0069f:contains>(?o, "x")) }',
    'PREFIX f: <SQL:>\nSELECT * WHERE { ?s ?p ?o FILTER(f:x(?o)) }',
])
def test_virtuoso_s_own_functions_are_refused_on_the_parse_tree(public, text):
    if public.store.__class__.__name__ != "SparqlHttpStore" or public.store.engine != "virtuoso":
        pytest.skip("Virtuoso's bif: and sql: functions exist on Virtuoso only")
    with pytest.raises(BadInput) as caught:
        public.public_query(text)
    assert caught.value.code == "builtin_refused"


def test_the_read_only_entry_point_enforces_the_row_limit(public):
    public.store.replace_graph(G, [(URIRef(f"http://example.org/s{i}"), RDFS.label, Literal(str(i)))
                                   for i in range(20)])
    # rdfs:label only: a server's union default graph also holds the shared generation.
    rows = public.public_query(f"SELECT ?s WHERE {{ ?s <{RDFS.label}> ?o }}")
    assert isinstance(rows, Rows) and len(rows) == 20
    public.store.add_to_graph(G, [(S, RDFS.label, Literal("one too many"))])
    with pytest.raises(BadInput) as caught:
        public.public_query(f"SELECT ?s WHERE {{ ?s <{RDFS.label}> ?o }}")
    assert caught.value.code == "too_many_rows"


_FORMAT_TYPES = {"json": "application/sparql-results+json", "xml": "application/sparql-results+xml",
                 "csv": "text/csv", "tsv": "text/tab-separated-values"}


def _rows_in(answer, name: str) -> int:
    if name == "json":
        return len(json.loads(answer.body)["results"]["bindings"])
    if name == "xml":
        return answer.body.count(b"<result>") + answer.body.count(b"<result/>")
    return answer.body.decode().count("\n") - 1  # CSV, TSV: the header, then a line a row


@pytest.mark.parametrize("name", _FORMAT_TYPES)
def test_the_row_limit_holds_in_every_format_for_the_shortest_and_longer_rows(public, name):
    # Solutions short enough are written in their format without counting rows: empty
    # ones are the fewest bytes a row can take, so one row over the limit must still be
    # refused, and as many as the limit answered, whichever way they are written.
    limit = public.settings.query_row_limit
    for value in ("UNDEF", '"' + "x" * 200 + '"'):
        for count in (0, 1, limit, limit + 1):
            text = f"SELECT ?x WHERE {{ VALUES ?x {{ {' '.join([value] * count)} }} }}"
            if count > limit:
                with pytest.raises(BadInput) as caught:
                    public.public_answer(text, accept=_FORMAT_TYPES[name])
                assert caught.value.code == "too_many_rows", (value, count)
            else:
                answer = public.public_answer(text, accept=_FORMAT_TYPES[name])
                assert answer.media_type == _FORMAT_TYPES[name]
                assert _rows_in(answer, name) == count, (value, count, answer.body[:300])


def test_the_default_graph_is_the_union_of_all_graphs(public):
    public.store.replace_graph(G, [(S, RDFS.label, Literal("a"))])
    public.store.replace_graph(G + "2", [(S, RDFS.label, Literal("b"))])
    rows = public.public_query(f"SELECT ?o WHERE {{ ?s <{RDFS.label}> ?o }}")
    assert sorted(str(row["o"]) for row in rows) == ["a", "b"]
    assert public.public_query("ASK { ?s ?p 'a' }") is True
    triples = public.public_query(f"CONSTRUCT WHERE {{ ?s <{RDFS.label}> ?o }}")
    assert sorted(str(o) for _, _, o in triples) == ["a", "b"]


def test_a_syntax_error_names_the_problem(public):
    with pytest.raises(BadInput) as caught:
        public.public_query("SELECT ?s WHERE { ?s ?p }")
    assert caught.value.code == "sparql_syntax"
    assert "error" in caught.value.message.lower()


def test_replace_graphs_swaps_several_graphs_at_once_and_keeps_shared_blank_nodes(graph_store, store_kind):
    store = graph_store
    if store_kind == "virtuoso":
        pytest.xfail("Virtuoso: a blank node shared by two graphs of one write becomes two "
                     "(kb/store/sparql_http.py's table)")
    shared = BNode("box")
    store.replace_graphs({G: [(S, RDFS.seeAlso, shared)], G + "2": [(shared, RDFS.label, Literal("box"))]})
    rows = store.query("SELECT ?label WHERE { GRAPH ?a { ?s ?p ?box } GRAPH ?b { ?box ?q ?label } }")
    assert [str(row["label"]) for row in rows] == ["box"]
    store.replace_graphs({G: [], G + "2": [(S, RDFS.label, Literal("new"))]})
    assert store.graph_names() == [G + "2"]


def test_substitution_for_a_server_binds_terms_not_text():
    from kb.sparql.named import substituted

    text = ('SELECT ?g (COUNT(?s) AS ?n) WHERE { GRAPH ?g { ?s ?p "?g" } # ?g\n } GROUP BY ?g')
    assert substituted(text, {"g": "<http://x/g>"}) == (
        'SELECT (<http://x/g> AS ?g) (COUNT(?s) AS ?n) WHERE { GRAPH <http://x/g> { ?s ?p "?g" } # ?g\n } '
        'GROUP BY (<http://x/g>)')
    assert substituted("SELECT ?a WHERE { ?a ?p ?o } ORDER BY ?a DESC(?a) LIMIT 2", {"a": "<x:a>"}) == (
        "SELECT (<x:a> AS ?a) WHERE { <x:a> ?p ?o } ORDER BY (<x:a>) DESC(<x:a>) LIMIT 2")
    with pytest.raises(ValueError):
        substituted("SELECT * WHERE { ?g ?p ?o }", {"g": "<http://x/g>"})
    with pytest.raises(ValueError):
        substituted("SELECT (1 AS ?g) WHERE { }", {"g": "<http://x/g>"})


#: Values for the parameters the service's own requests leave unbound in this test.
_FALLBACK_VALUES = {"kind": [Literal("navigation"), Literal("localization")], "maxHeight": [Literal(2.0)],
                    "minLayer": [Literal(0)], "maxLayer": [Literal(40)], "threshold": [Literal(0.5)],
                    "roomNumber": [Literal("3001")], "state": [Literal("pending"), Literal("done")],
                    "after": [Literal("")], "before": [Literal("~")],
                    "subscription": [URIRef("http://localhost:5000/kb/subscriptions/none")]}


def test_substitution_by_text_answers_as_oxigraph_substitutions_for_every_named_query(knowledge_base):
    """Every file in queries/, with its parameters bound to values the service really
    binds (recorded while it serves the demo's map request), answers the same through
    :func:`kb.sparql.named.substituted` (the remote store's binding) as through
    Oxigraph's own substitutions."""
    from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo
    from kb.service.requests import MapRequest, map_service
    from kb.sparql.named import substituted
    from kb.store.oxigraph import binding_text

    store = knowledge_base.store
    seen: dict[str, list] = {}
    original = store.query

    def recording(text, bindings=None, **options):
        for name, value in (bindings or {}).items():
            if value not in seen.setdefault(name, []):
                seen[name].append(value)
        return original(text, bindings, **options)

    store.query = recording
    seed_demo(knowledge_base)
    map_service(knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
    store.query = original
    for query in knowledge_base.queries.values():  # the lists: their answers are values too
        if not query.parameters and "SELECT" in query.text:
            for row in store.query(query.text):
                for name, value in row.items():
                    if value not in seen.setdefault(name, []):
                        seen[name].append(value)
    seen.setdefault("resource", seen.get("environment", []) + seen.get("map", []))

    def answers(result):
        if isinstance(result, Rows):
            return sorted(sorted((name, str(term)) for name, term in row.items()) for row in result)
        return sorted(map(str, result))

    compared = answered = 0
    for query in knowledge_base.queries.values():
        values = {name: (seen.get(name) or _FALLBACK_VALUES.get(name) or [])[:3] for name in query.parameters}
        assert all(values.values()), f"{query.name}: no value to bind for {values}"
        # Each value of each parameter once, the others at their first value.
        cases = [{name: options[0] for name, options in values.items()}]
        cases += [{**cases[0], name: value} for name, options in values.items() for value in options[1:]]
        for bindings in cases:
            expected = answers(store.query(query.text, bindings))
            text = substituted(query.text, {name: binding_text(value) for name, value in bindings.items()})
            assert answers(store.query(text)) == expected, (query.name, bindings, text)
            compared += 1
            answered += bool(expected)
    assert compared >= len(knowledge_base.queries)
    assert answered >= len(knowledge_base.queries) // 2, "too few named queries answer anything here"


@pytest.mark.parametrize("kind", ["oxigraph-server", "virtuoso"])
def test_a_runaway_query_on_a_server_ends_at_the_service_deadline(kind, engine_servers, tmp_path):
    import time

    from kb.errors import QueryTimeout

    hundred = " ".join(str(n) for n in range(100))
    # Data-free for Oxigraph (a VALUES cross product of 10^10 rows); on Virtuoso a join over
    # its own schema graph (2,500 triples cubed), since there the service parses a public
    # query on an empty store first, where a data-free runaway would run (the table in
    # kb/store/sparql_http.py).
    endless = ("SELECT (COUNT(*) AS ?c) WHERE { " + " ".join(f"VALUES ?{v} {{ {hundred} }}" for v in "vwxyz")
               + " }" if kind == "oxigraph-server"
               else "SELECT (COUNT(*) AS ?c) WHERE { ?a ?p ?o . ?b ?q ?r . ?c ?x ?y }")
    settings = store_settings(kind, engine_servers, tmp_path / "data", query_time_limit=1.0)
    knowledge_base = KnowledgeBase(settings)
    try:
        started = time.monotonic()
        with pytest.raises(QueryTimeout):
            knowledge_base.public_query(endless)
        assert time.monotonic() - started < 3
        assert knowledge_base.public_query("ASK { }") is True
    finally:
        knowledge_base.close()


def test_no_result_iterator_outlives_its_thread_in_a_traceback(tmp_path):
    """pyoxigraph's result iterators may only be dropped by the thread that made them: one
    kept by a traceback's frames (an exception held in a reference cycle) and collected
    later on another thread raised there, in whatever test ran then."""
    import gc
    import threading

    from kb.sparql.results import negotiate

    store = OxigraphStore(tmp_path / "store")
    store.replace_graph(G, [(URIRef(f"http://example.org/s{i}"), RDFS.label, Literal(str(i)))
                            for i in range(5)])
    kept = []

    def refused_in_a_thread():
        try:
            store.answer("SELECT ?s WHERE { ?s ?p ?o }", formats=negotiate(None, ()), row_limit=2,
                         time_limit=5)
        except BadInput as error:
            error.cycle = error  # keep it, and its traceback's frames, for the collector
            kept.append(error)

    gc.disable()
    try:
        worker = threading.Thread(target=refused_in_a_thread)
        worker.start()
        worker.join()
        assert kept and kept[0].code == "too_many_rows"
        kept.clear()
        unraisable = []
        previous, sys.unraisablehook = sys.unraisablehook, unraisable.append
        try:
            gc.collect()
        finally:
            sys.unraisablehook = previous
    finally:
        gc.enable()
        store.close()
    assert unraisable == []


def test_an_engine_that_never_answers_is_a_store_timeout():
    """A SPARQL server that takes the connection and says nothing: the store gives up at
    its timeout with a 503 that names the endpoint, never hangs the caller."""
    import socket

    from kb.store.sparql_http import SparqlHttpStore

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        url = f"http://127.0.0.1:{silent.getsockname()[1]}/sparql"
        store = SparqlHttpStore(url, timeout=0.5)
        try:
            with pytest.raises(RoboEarthError) as caught:
                store.update("INSERT DATA { <http://x/s> <http://x/p> <http://x/o> }")
        finally:
            store.close()
    assert caught.value.code == "store_timeout" and caught.value.status == 503
    assert url in caught.value.message


#: What Oxigraph server sends when its time limit stops a query it has begun answering.
_BROKEN_OFF = (b"HTTP/1.1 200 OK\r\nServer: Oxigraph/0.5\r\nContent-Type: %s\r\nContent-Length: %d\r\n\r\n")


def _scripted_answer(media_type: bytes, body: bytes) -> bytes:
    return _BROKEN_OFF % (media_type, len(body)) + body


@pytest.mark.parametrize("ending, code", [(b"The SPARQL operation has been cancelled", "query_timeout"),
                                          (b"", "store_unavailable")])
def test_an_answer_the_engine_broke_off_is_the_store_s_failure(ending, code):
    """Oxigraph server sends 200 and the answer's head before its time limit stops a query,
    then a line saying so: the service's own query fails as the store's fault (503), not
    as a caller's bad input or a parse error."""
    from kb.store.sparql_http import SparqlHttpStore
    from tests.test_store_loop_client import ScriptedEngine

    json = b"application/sparql-results+json"
    engine = ScriptedEngine([(_scripted_answer(json, b'{"head":{},"boolean":true}'), False),
                             (_scripted_answer(json, b'{"head":{"vars":["s"]},"results":{"bindings":[' + ending),
                              False)])
    store = SparqlHttpStore(engine.url)
    try:
        with pytest.raises(RoboEarthError) as caught:
            store.query("SELECT ?s WHERE { ?s ?p ?o }")
    finally:
        store.close()
        engine.close()
    assert caught.value.code == code and caught.value.status == 503


@pytest.mark.parametrize("media_type, head", [(b"text/tab-separated-values", b"?s\n<http://x/a>\n"),
                                              (b"application/n-triples", b"<http://x/a> <http://x/p> <http://x/b> .\n")])
def test_a_public_answer_the_engine_broke_off_is_a_timeout_not_a_row(media_type, head):
    """The public answer, whatever its format: the engine's line is never handed to the
    caller as a row (or as text the converter chokes on)."""
    from kb.sparql.results import negotiate
    from kb.store.sparql_http import SparqlHttpStore
    from tests.test_store_loop_client import ScriptedEngine

    engine = ScriptedEngine([
        (_scripted_answer(b"application/sparql-results+json", b'{"head":{},"boolean":true}'), False),
        (_scripted_answer(media_type, head + b"The SPARQL operation has been cancelled"), False)])
    store = SparqlHttpStore(engine.url)
    try:
        with pytest.raises(RoboEarthError) as caught:
            store.answer("SELECT ?s WHERE { ?s ?p ?o }", formats=negotiate("text/tab-separated-values, "
                                                                           "application/n-triples", ()),
                         row_limit=100, time_limit=10)
    finally:
        store.close()
        engine.close()
    assert caught.value.code == "query_timeout"
