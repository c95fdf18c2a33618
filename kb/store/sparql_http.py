""":class:`~kb.store.base.GraphStore` over the SPARQL 1.1 Protocol: a store on a server.

``ROBOEARTH_STORE`` names the engine's query endpoint and ``ROBOEARTH_STORE_UPDATE`` its
update endpoint. Connections are kept alive in a small pool of the standard library's
``http.client`` connections (:class:`_Connections`): measured on a short SELECT against
Oxigraph server, a request costs 0.24 ms that way against 0.77 ms through urllib3's pool
(1.4 ms when urllib3 streams), and the per-request cost is what limits the service's
throughput. Public answers are read from the socket in chunks, counted and cut off at the
row limit or the deadline while the engine is still sending them. Under the production
server (``server.asgi``) public queries take a second client, on the event loop
(:meth:`SparqlHttpStore.answer_async`, :class:`_LoopConnections`: an asyncio protocol
that parses answers from the connection's buffer, the protocol's direct POST to Oxigraph
server, one timer per exchange): 0.16 ms of the service's CPU per short query there,
against 0.26 ms through ``http.client`` in a thread.

Every write the service makes is one update request, so one transaction of the engine:
the drops and inserts of a replaced graph, and the new *shared generation*, a triple in
the graph :data:`SERVICE_GRAPH` that every write replaces with a fresh random number in
the same request. Every process reads it before it trusts what it keeps (answers, for
example), so a write through any process makes every other process's copies stale at
once; the number is random, so two writers never make the same one.

Where the engines differ (this is the one place that says so):

===================  ==============================  =====================================
                     Oxigraph server (0.5)           Virtuoso 7.2 (Debian)
===================  ==============================  =====================================
union default graph  per query: ``union-default-     always: a query without a dataset
                     graph`` parameter, sent when    reads every graph, Virtuoso's own
                     the service wants the union     ``virtrdf#`` graph (its schema)
                                                     included; hidden from
                                                     :meth:`graph_names` and export
blank nodes          ``INSERT DATA`` keeps labels    no blank node in ``INSERT DATA`` and no
                     within one request, across      template of several graphs: one
                     graphs; answers give stable     ``INSERT {…} WHERE {}`` per graph, so a
                     internal ids                    blank node shared by two graphs of one
                                                     write becomes two; ids ``nodeID://b…``
literals             kept as written                 ``xsd:dateTime`` rewritten to ``Z``
                                                     (same value, other lexical form)
one update request   one transaction (repeatable     one commit at the end of the request;
                     read: readers never see half)   a request that fails half-way may
                                                     leave its first operations applied
query time limit     ``--timeout-s`` of the server   ``MaxQueryExecutionTime`` in
                     (the query is stopped; an       ``virtuoso.ini`` (the engine may
                     answer begun is 200 ending in   answer partially: the service's own
                     a line that says so, read as    deadline is the socket timeout)
                     a timeout: :func:`_whole`)
result formats       standard TSV, JSON, N-Triples   JSON with ``typed-literal``, ASK as a
                                                     row ``__ASK_RETVAL``; TSV not
                                                     standard, so answers come as JSON
size of one write    any                             the SPARQL compiler runs out of memory
                                                     (SP030) on a template of ~9,000
                                                     triples, and split in templates of
                                                     1,000 the request times out (SR171,
                                                     145 s): a KnowRob PR2 cannot be
                                                     registered
update endpoint      ``/update`` only takes updates  ``/sparql`` runs updates sent as a
                     (``/query`` refuses them)       query, and the service writes there as
                                                     the same user: a public query is first
                                                     parsed by Oxigraph on an empty store,
                                                     which evaluates an ASK or an aggregate
                                                     (a data-free runaway such as a VALUES
                                                     cross product then costs the service
                                                     process, unbounded)
===================  ==============================  =====================================

The engine is told by the ``Server`` header of its first answer.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import secrets
import socket
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from urllib.parse import urlencode, urlsplit

from rdflib import BNode, Literal, URIRef

from kb.errors import BadInput, QueryTimeout, RoboEarthError, StoreUnavailable
from kb.sparql.checks import (
    check_public_query,
    is_update,
    names_an_iri_in,
    refuse_update,
)
from kb.sparql.named import substituted
from kb.sparql.results import GRAPH, SOLUTIONS, Answer, Negotiated, not_acceptable_for
from kb.store.base import Binding, QueryResult, Rows, Term, Triple
from kb.store.oxigraph import (
    binding_text,
    check_iri,
    convert_answer,
    ntriples_text,
    parse_rdf,
    query_kind,
)

#: The graph of the service's own state: the shared generation. Not knowledge: it is left
#: out of :meth:`SparqlHttpStore.graph_names` and of exports.
SERVICE_GRAPH = "urn:roboearth:service"
_GENERATION = f"<{SERVICE_GRAPH}> <urn:roboearth:generation>"
#: A graph that never holds anything: the default graph of a query given named graphs only.
_EMPTY_GRAPH = "urn:roboearth:empty"
#: Graphs an engine keeps for itself, hidden from the graph list.
_ENGINE_GRAPHS = {"virtuoso": {"http://www.openlinksw.com/schemas/virtrdf#"}}
#: Virtuoso's built-in functions, callable from SPARQL by IRI: not for public queries.
_ENGINE_FUNCTIONS = ("bif:", "sql:")
#: What answers are asked in, by kind; Oxigraph server picks by the query's form from one
#: Accept header (its parser decides, not ours). Virtuoso answers a CONSTRUCT in JSON when
#: JSON is acceptable at all, so there the form is read first (Oxigraph's parser).
_ACCEPT_ROWS = {GRAPH: "application/n-triples", SOLUTIONS: "application/sparql-results+json"}
_ACCEPT_LINES = {GRAPH: "application/n-triples", SOLUTIONS: "text/tab-separated-values"}
_XSD_STRING = "http://www.w3.org/2001/XMLSchema#string"
_CHUNK = 64 * 1024
_FORM = "application/x-www-form-urlencoded"
#: How Oxigraph server ends an answer it has begun when its time limit stops the query.
_CANCELLED = b"The SPARQL operation has been cancelled"


class SparqlHttpStore:
    """:class:`GraphStore` on a SPARQL 1.1 server (Oxigraph server, Virtuoso).

    Parameters
    ----------
    query_url, update_url:
        The engine's query and update endpoints (``update_url`` defaults to ``query_url``).
    timeout:
        Seconds any one request may take (public queries use their own time limit).
    connections:
        Most idle connections kept open per endpoint (a thread that finds none idle opens
        one; connections past this number are closed once their answer is read).
    """

    def __init__(self, query_url: str, update_url: str | None = None, *, timeout: float = 60.0,
                 connections: int = 16) -> None:
        if not query_url.startswith(("http://", "https://")):
            raise BadInput(f"the store's query endpoint must be an http(s) URL, got {query_url!r}",
                           code="bad_setting")
        self.query_url = query_url
        self.update_url = update_url or query_url
        self.path = None  # not on this machine's disk: no query workers read it
        self._timeout = timeout
        self._pools = {url: _Connections(url, connections) for url in {self.query_url, self.update_url}}
        self._loop_pools = {self.query_url: _LoopConnections(self.query_url, connections)}
        self._engine: str | None = None
        self._engine_lock = threading.Lock()

    # -- the engine ---------------------------------------------------------------------

    @property
    def engine(self) -> str:
        """``oxigraph``, ``virtuoso`` or ``sparql`` (any other), from the ``Server`` header."""
        if self._engine is None:
            with self._engine_lock:
                if self._engine is None:
                    response = self._send(self.query_url, {"query": "ASK {}"}, "application/sparql-results+json")
                    server = (response.getheader("Server") or "").lower()
                    _read_all(response)
                    self._engine = next((name for name in ("oxigraph", "virtuoso") if name in server), "sparql")
        return self._engine

    @property
    def generation(self) -> int:
        """The shared generation: a random number every write through any process replaces."""
        rows = self._select(f"SELECT ?generation WHERE {{ GRAPH <{SERVICE_GRAPH}> {{ {_GENERATION} ?generation }} }}",
                            union=False)
        values = [int(row["generation"]) for row in rows if "generation" in row]
        return values[0] if len(values) == 1 else 0

    # -- writes: each one update request ------------------------------------------------

    def add_to_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        self._write([], {graph: list(triples)})

    def replace_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        self.replace_graphs({graph: triples})

    def replace_graphs(self, graphs: Mapping[str, Iterable[Triple]]) -> None:
        # Serialised before anything is sent: a failure while reading the triples changes nothing.
        graphs = {graph: list(triples) for graph, triples in graphs.items()}
        if graphs:
            self._write([f"DROP SILENT GRAPH {binding_text(URIRef(graph))}" for graph in graphs], graphs)

    def drop_graph(self, graph: str) -> None:
        self._write([f"DROP SILENT GRAPH {binding_text(URIRef(graph))}"], {})

    def update(self, text: str) -> None:
        self._post_update(text.rstrip().rstrip(";") + " ;\n" + self._new_generation())

    def _write(self, operations: list[str], inserts: Mapping[str, list[Triple]]) -> None:
        if self.engine == "virtuoso":
            # Virtuoso takes no blank node in INSERT DATA, fails on a template of several
            # graphs and refuses one label in two templates: one template per graph, its
            # blank nodes relabelled apart (a blank node is then one per graph).
            operations = operations + [
                f"INSERT {{\nGRAPH {binding_text(URIRef(graph))} {{\n{ntriples_text(_apart(triples, index))}}}\n}} WHERE {{}}"
                for index, (graph, triples) in enumerate(inserts.items()) if triples]
            self._post_update(" ;\n".join(operations + [self._new_generation()]))
            return
        blocks = [f"GRAPH {binding_text(URIRef(graph))} {{\n{ntriples_text(triples)}}}\n"
                  for graph, triples in inserts.items() if triples]
        if blocks:
            # One block, so a blank node shared by two graphs stays one node.
            operations = operations + ["INSERT DATA {\n" + "".join(blocks) + "}"]
        self._post_update(" ;\n".join(operations + [self._new_generation()]))

    @staticmethod
    def _new_generation() -> str:
        return (f"DELETE WHERE {{ GRAPH <{SERVICE_GRAPH}> {{ {_GENERATION} ?old }} }} ;\n"
                f"INSERT DATA {{ GRAPH <{SERVICE_GRAPH}> {{ {_GENERATION} {secrets.randbits(62) + 1} }} }}")

    def _post_update(self, text: str) -> None:
        # The update is the request's body ("update via POST directly", SPARQL 1.1 Protocol
        # 2.2.2): a map's write is ~20 KB of N-Triples that form encoding would escape
        # character by character (about 1.3 ms of the service's own time per write).
        _read_all(self._send(self.update_url, text.encode("utf-8"), "*/*", content_type="application/sparql-update"))

    # -- reads ----------------------------------------------------------------------------

    def query(self, text: str, bindings: Mapping[str, Binding] | None = None, *,
              union_default_graph: bool = True,
              default_graphs: Sequence[str] | None = None,
              named_graphs: Sequence[str] | None = None) -> QueryResult:
        """Run a query with ``bindings`` substituted for its variables, as Oxigraph's
        substitutions do (:func:`kb.sparql.checks.substituted`: each value is written by
        Oxigraph's term writer, so it stays a term). A ``VALUES`` row would mean the same,
        but Oxigraph server joins it after an ``OPTIONAL``: 0.8 s instead of a few ms for
        one environment among 10,000."""
        if bindings:
            text = substituted(text, {name: binding_text(value) for name, value in bindings.items()})
        fields = self._dataset(union_default_graph, default_graphs, named_graphs)
        response = self._send(self.query_url, {"query": text, **fields}, self._accept(text, _ACCEPT_ROWS))
        body = _whole(_read_all(response))
        try:
            if _media_type(response) == "application/n-triples":
                return parse_rdf(body, "ntriples")
            return _solutions_from_json(body)
        except (ValueError, BadInput):
            raise StoreUnavailable(f"the store at {self.query_url} broke off its answer") from None

    def _select(self, text: str, *, union: bool) -> Rows:
        result = self.query(text, union_default_graph=union)
        assert isinstance(result, Rows)
        return result

    def answer(self, text: str, *, formats: Negotiated, row_limit: int, time_limit: float,
               default_graphs: Sequence[str] | None = None,
               named_graphs: Sequence[str] | None = None, base_iri: str | None = None) -> Answer:
        """Run a public, read-only query on the engine and serialise its answer.

        The same checks and errors as :meth:`kb.store.oxigraph.OxigraphStore.answer`. The
        answer is read as the engine sends it, and the request abandoned (its connection
        closed) at ``row_limit`` rows or at ``time_limit`` seconds, whichever comes first;
        the engine's own time limit stops its work.
        """
        query = self._public_query(text, formats, row_limit, time_limit, default_graphs,
                                   named_graphs, base_iri)
        try:
            response = self._send(self.query_url, query.fields, query.accept, timeout=time_limit)
        except _EngineTimeout:
            raise QueryTimeout("the query ran past the time limit and was stopped") from None
        except BadInput as error:
            raise query.refused(error) from None
        media_type = _media_type(response)
        try:
            max_lines = query.line_limit(media_type)
        except BaseException:
            response.discard()
            raise
        try:
            body = _read_limited(response, max_lines, query.deadline)
        except _TooManyLines:
            raise query.too_many_rows() from None
        return query.answer(media_type, body)

    async def answer_async(self, text: str, *, formats: Negotiated, row_limit: int, time_limit: float,
                           default_graphs: Sequence[str] | None = None,
                           named_graphs: Sequence[str] | None = None,
                           base_iri: str | None = None) -> Answer:
        """:meth:`answer` for a coroutine of the server's event loop (``server.asgi``): the
        request goes over the loop's own keep-alive connections to the engine
        (:class:`_LoopConnections`), so a query in flight holds no thread."""
        if self._engine is None:  # told once, by a blocking request: not on the loop
            await asyncio.get_running_loop().run_in_executor(None, lambda: self.engine)
        query = self._public_query(text, formats, row_limit, time_limit, default_graphs,
                                   named_graphs, base_iri)
        if self.engine == "oxigraph":
            # The protocol's direct POST: the text as the body, the dataset in the URL (the
            # form's percent-encoding of a query text costs ~80 us of Python).
            fields = {name: value for name, value in query.fields.items() if name != "query"}
            body = query.fields["query"].encode("utf-8")
            request = (urlencode(fields, doseq=True), "application/sparql-query", body)
        else:
            request = ("", _FORM, urlencode(query.fields, doseq=True).encode("utf-8"))
        connection = None
        try:
            # One timer for the whole exchange (asyncio.timeout cancels this task at the
            # deadline): the request, the engine's first bytes and every chunk after.
            async with asyncio.timeout(max(0.0, query.deadline - time.monotonic())):
                status, media_type, connection = await self._loop_pools[self.query_url].post(
                    *request, query.accept)
                if status >= 400:
                    message = (await connection.read_limited(None))[:400].decode("utf-8", "replace").strip()
                    try:
                        _raise_refusal(self.query_url, status, message)
                    except BadInput as error:
                        raise query.refused(error) from None
                max_lines = query.line_limit(media_type)
                answer_body = await connection.read_limited(max_lines)
        except _TooManyLines:
            connection.discard()
            raise query.too_many_rows() from None
        except TimeoutError:
            if connection is not None:
                connection.discard()
            raise QueryTimeout("the query ran past the time limit and was stopped") from None
        except (OSError, _BadResponse) as error:
            if connection is not None:
                connection.discard()
            raise StoreUnavailable(f"the store at {self.query_url} failed: {error}") from None
        except BaseException:
            if connection is not None:
                connection.discard()
            raise
        connection.release()
        return query.answer(media_type, answer_body)

    def _public_query(self, text: str, formats: Negotiated, row_limit: int, time_limit: float,
                      default_graphs: Sequence[str] | None, named_graphs: Sequence[str] | None,
                      base_iri: str | None) -> _PublicQuery:
        """The request for a public query, after every check made before it is sent."""
        shape = check_public_query(text)
        if self.engine == "virtuoso":
            # Virtuoso's query endpoint runs an update sent as a query: the text must parse
            # as one SPARQL query (Oxigraph's parser, on an empty store: query_kind) and may
            # not call Virtuoso's own functions. (Oxigraph server's query endpoint parses
            # queries only, so there the engine's refusal is the check.)
            unknown_function = None
            try:
                query_kind(text, base_iri)
            except BadInput as error:
                if error.code == "sparql_syntax" and is_update(text):
                    raise refuse_update() from None
                if error.code != "query_failed":
                    raise
                unknown_function = error  # Oxigraph knows no bif: function either
            if names_an_iri_in(text, _ENGINE_FUNCTIONS):
                raise BadInput("the engine's own functions (bif:, sql:) are not allowed here",
                               code="builtin_refused")
            if unknown_function is not None:
                raise unknown_function
        for graph in (*(default_graphs or ()), *(named_graphs or ())):
            check_iri(graph)
        if named_graphs is not None and default_graphs is None:
            default_graphs = [_EMPTY_GRAPH]  # Protocol 2.1.4: named graphs only, empty default
        union = default_graphs is None and not shape.states_its_dataset
        fields = self._dataset(union, default_graphs, named_graphs)
        sent = f"BASE <{base_iri}>\n{text}" if base_iri is not None and self.engine == "oxigraph" else text
        deadline = time.monotonic() + time_limit
        # Line formats, so that rows are counted as they arrive (Virtuoso's TSV is not
        # standard: it answers solutions as JSON, counted after reading).
        accept = self._accept(sent, _ACCEPT_ROWS if self.engine == "virtuoso" else _ACCEPT_LINES, base_iri)
        return _PublicQuery(text, {"query": sent, **fields}, accept, deadline, formats, row_limit, base_iri)

    def graph_names(self) -> list[str]:
        hidden = _ENGINE_GRAPHS.get(self.engine, set()) | {SERVICE_GRAPH}
        rows = self._select("SELECT DISTINCT ?g WHERE { GRAPH ?g { ?s ?p ?o } }", union=False)
        return [str(row["g"]) for row in rows if isinstance(row.get("g"), URIRef) and str(row["g"]) not in hidden]

    def close(self) -> None:
        for pool in self._pools.values():
            pool.clear()
        for loop_pool in self._loop_pools.values():
            loop_pool.clear()

    # -- the protocol -------------------------------------------------------------------------

    def _accept(self, text: str, by_kind: Mapping[str, str], base_iri: str | None = None) -> str:
        """The Accept header for ``text``: both kinds for Oxigraph server (it answers by
        the form its parser reads), the one of its form elsewhere (:func:`query_kind`)."""
        if self.engine == "oxigraph":
            return f"{by_kind[SOLUTIONS]}, {by_kind[GRAPH]}"
        return by_kind[query_kind(text, base_iri)]

    def _dataset(self, union: bool, default_graphs, named_graphs) -> dict:
        fields: dict = {}
        if default_graphs is not None:
            fields["default-graph-uri"] = [str(g) for g in default_graphs]
        elif union and self.engine == "oxigraph":
            fields["union-default-graph"] = ""
        # (Virtuoso has no separate default graph: without a dataset it reads the union.)
        if named_graphs is not None:
            fields["named-graph-uri"] = [str(g) for g in named_graphs]
        return fields

    def _send(self, url: str, fields: dict | bytes, accept: str, *, timeout: float | None = None,
              content_type: str = _FORM) -> _Response:
        """POST ``fields`` (form-encoded) or a ready body of ``content_type`` to ``url``."""
        body = fields if isinstance(fields, bytes) else urlencode(fields, doseq=True).encode("utf-8")
        try:
            response = self._pools[url].post(body, accept, self._timeout if timeout is None else timeout,
                                             content_type)
        except socket.timeout:
            raise _EngineTimeout(f"the store at {url} did not answer in time") from None
        except (OSError, http.client.HTTPException) as error:
            raise StoreUnavailable(f"the store at {url} cannot be reached: {error}") from None
        if response.status >= 400:
            _raise_refusal(url, response.status, _read_all(response)[:400].decode("utf-8", "replace").strip())
        return response


def _raise_refusal(url: str, status: int, message: str) -> None:
    """Raise what an engine's answer of ``status`` (>= 400) with ``message`` means."""
    if status in (400, 406, 415) or "syntax" in message.lower() or "SP030" in message:
        raise BadInput(f"the store refused the request: {message}", code="sparql_syntax")
    if status in (408, 503, 504) or "timeout" in message.lower():
        raise QueryTimeout("the query ran past the time limit and was stopped")
    raise RoboEarthError(f"the store at {url} failed ({status}): {message}", code="store_failed")


@dataclass(frozen=True)
class _PublicQuery:
    """A public query as sent to the engine, and how its answer is read: the part of
    :meth:`SparqlHttpStore.answer` on either side of the request, shared by the thread's
    and the event loop's way of sending it."""

    text: str  #: as the caller gave it
    fields: dict
    accept: str
    deadline: float
    formats: Negotiated
    row_limit: int
    base_iri: str | None

    def refused(self, error: BadInput) -> BadInput:
        """The error for the engine's refusal ``error``: an update sent as a query is
        named as one, and a syntax error is told by Oxigraph's parser on the caller's own
        text (the engine saw a ``BASE`` line before it: its positions are a line off)."""
        if error.code != "sparql_syntax":
            return error
        if is_update(self.text):
            return refuse_update()
        try:
            query_kind(self.text, self.base_iri)
        except BadInput as own:
            return own
        return error

    def line_limit(self, media_type: str) -> int | None:
        """Most lines the answer may have in ``media_type`` (``None``: counted once
        decoded), or :class:`kb.errors.NotAcceptable` if the caller takes no format of its kind."""
        kind = GRAPH if media_type == "application/n-triples" else SOLUTIONS
        if self.formats.get(kind) is None:
            raise not_acceptable_for(kind)
        if media_type == "application/sparql-results+json":
            return None  # its lines are not rows
        # The first TSV line is the header; N-Triples has none.
        return self.row_limit + (media_type == "text/tab-separated-values")

    def too_many_rows(self) -> BadInput:
        return BadInput(f"the answer has more than {self.row_limit} rows; add a LIMIT to the query",
                        code="too_many_rows")

    def answer(self, media_type: str, body: bytes) -> Answer:
        """The caller's answer from the engine's ``body`` in ``media_type``."""
        body = _whole(body)
        if media_type == "application/n-triples":
            return convert_answer(body, GRAPH, self.formats[GRAPH])
        name = self.formats[SOLUTIONS]
        if media_type == "application/sparql-results+json":
            rows = _solutions_from_json(body)
            if isinstance(rows, bool):
                return convert_answer(None, SOLUTIONS, name, boolean=rows)
            if len(rows) > self.row_limit:
                raise self.too_many_rows()
            return convert_answer(_rows_as_tsv(rows), SOLUTIONS, name)
        if body.strip() in (b"true", b"false"):  # ASK in TSV: one word, no header
            return convert_answer(None, SOLUTIONS, name, boolean=body.strip() == b"true")
        return convert_answer(body, SOLUTIONS, name)


class _Response(http.client.HTTPResponse):
    """An answer that gives its connection back to the pool once read to the end."""

    pool: _Connections
    connection: http.client.HTTPConnection

    def release(self) -> None:
        """Back to the pool if the answer was read whole and the engine keeps the connection."""
        if self.isclosed() and not self.will_close:
            self.pool.give_back(self.connection)
        else:
            self.discard()

    def discard(self) -> None:
        """Close the connection (an answer abandoned half-read is never reused)."""
        self.close()
        self.connection.close()


class _Connections:
    """Keep-alive ``http.client`` connections to one endpoint, shared by threads.

    A connection is used by one request at a time: taken from the idle list (the most
    recently used first, whose socket is warm) or made, and given back once its answer was
    read. A request that fails on a reused connection before any answer came (the engine
    closed it while idle) is sent once more on a new one; every write the store sends is
    one idempotent request (drops, inserts, a new random generation), so a repeat is safe.
    """

    def __init__(self, url: str, size: int) -> None:
        parts = urlsplit(url)
        self._https = parts.scheme == "https"
        self._host, self._port = parts.hostname, parts.port
        self._path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self._size = size
        self._idle: list[http.client.HTTPConnection] = []
        self._lock = threading.Lock()

    def post(self, body: bytes, accept: str, timeout: float, content_type: str) -> _Response:
        headers = {"Content-Type": content_type, "Accept": accept}
        with self._lock:
            connection = self._idle.pop() if self._idle else None
        for fresh in ((False, True) if connection is not None else (True,)):
            if fresh:
                factory = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
                connection = factory(self._host, self._port, timeout=timeout)
            elif connection.sock is not None:
                connection.sock.settimeout(timeout)
            connection.response_class = _Response
            try:
                connection.request("POST", self._path, body, headers)
                response = connection.getresponse()
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                connection.close()
                if fresh:
                    raise
                continue
            except BaseException:
                connection.close()
                raise
            response.pool, response.connection = self, connection
            return response
        raise AssertionError("unreachable")

    def give_back(self, connection: http.client.HTTPConnection) -> None:
        with self._lock:
            if len(self._idle) < self._size:
                self._idle.append(connection)
                return
        connection.close()

    def clear(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for connection in idle:
            connection.close()


class _LoopConnections:
    """Keep-alive connections to one endpoint for coroutines of an event loop: HTTP/1.1
    as much of it as a SPARQL engine's answers need (a status line, headers, a body by
    ``Content-Length``, chunks or the connection's end), parsed from the connection's own
    buffer as the bytes arrive (:class:`_EngineConnection`, an asyncio protocol with no
    stream reader between: 6% fewer instructions per public query in the service than
    over asyncio streams, which read a line per header and per chunk size).

    Connections belong to the loop that opened them; one found idle from another loop
    (a test's earlier ``asyncio.run``) is closed instead of used. As :class:`_Connections`,
    a request that fails on a reused connection before any answer came is sent once more
    on a new one (public queries change nothing, so a repeat is safe).
    """

    def __init__(self, url: str, size: int) -> None:
        parts = urlsplit(url)
        self._ssl = parts.scheme == "https"
        self._host, self._port = parts.hostname, parts.port or (443 if self._ssl else 80)
        self._path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self._host_header = parts.netloc
        self._size = size
        self._idle: list[_EngineConnection] = []
        self._lock = threading.Lock()

    async def post(self, query_string: str, content_type: str, body: bytes,
                   accept: str) -> tuple[int, str, _EngineConnection]:
        """POST ``body`` (of ``content_type``) to the endpoint with ``query_string`` added
        to its URL; the answer's status, media type and the connection to read its body
        from (:meth:`_EngineConnection.read_limited`, then ``release`` or ``discard``).
        The caller bounds the time (``asyncio.timeout``).

        Raises
        ------
        OSError, _BadResponse
            The engine could not be reached, or answered with something other than HTTP/1.x.
        """
        path = self._path if not query_string else \
            f"{self._path}{'&' if '?' in self._path else '?'}{query_string}"
        request = (f"POST {path} HTTP/1.1\r\nHost: {self._host_header}\r\n"
                   f"Content-Type: {content_type}\r\nAccept: {accept}\r\n"
                   f"Content-Length: {len(body)}\r\n\r\n").encode("latin-1") + body
        loop = asyncio.get_running_loop()
        reused = self._take(loop)
        for connection in ((reused, None) if reused is not None else (None,)):
            fresh = connection is None
            if fresh:
                _, connection = await loop.create_connection(
                    lambda: _EngineConnection(self, loop), self._host, self._port, ssl=self._ssl or None)
            try:
                await connection.send(request)
                status, headers = await connection.read_head()
            except _ClosedBeforeAnswer:
                connection.discard()
                if fresh:
                    raise _BadResponse("the engine closed the connection before answering") from None
                continue  # it closed the idle connection: once more, on a new one
            except (ConnectionError, _BadResponse):
                connection.discard()
                if fresh:
                    raise
                continue
            except BaseException:
                connection.discard()
                raise
            media_type = headers.get("content-type", "").split(";")[0].strip().lower()
            return status, media_type, connection
        raise AssertionError("unreachable")

    def _take(self, loop: asyncio.AbstractEventLoop) -> _EngineConnection | None:
        with self._lock:
            while self._idle:
                connection = self._idle.pop()
                if connection.loop is loop and connection.usable():
                    return connection
                connection.discard()
        return None

    def give_back(self, connection: _EngineConnection) -> None:
        with self._lock:
            if len(self._idle) < self._size:
                self._idle.append(connection)
                return
        connection.discard()

    def clear(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for connection in idle:
            connection.discard()


class _ClosedBeforeAnswer(Exception):
    """The connection ended before the first byte of an answer (an idle connection the
    engine closed): the request may be sent once more."""


class _EngineConnection(asyncio.Protocol):
    """One connection of :class:`_LoopConnections`: what arrives is appended to one
    buffer, and the answer is parsed from it; a coroutine waiting for more is woken by
    the next bytes or the connection's end."""

    def __init__(self, pool: _LoopConnections, loop: asyncio.AbstractEventLoop) -> None:
        self.pool, self.loop = pool, loop
        self.transport: asyncio.Transport | None = None
        self._buffer = bytearray()
        self._ended = False  # the engine closed its side (or the connection is lost)
        self._waiter: asyncio.Future | None = None  # a coroutine waiting for bytes or the end
        self._can_write: asyncio.Future | None = None  # set while the transport is paused
        self._answered = False  # a byte of the current answer has arrived
        self._chunked = False
        self._left: int | None = None  # body bytes still to come, by Content-Length
        self._keep = False
        self._done = False

    # -- asyncio's side -------------------------------------------------------------------

    def connection_made(self, transport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self._buffer += data
        self._answered = True
        self._wake()

    def eof_received(self) -> bool:
        self._ended = True
        self._wake()
        return False  # close the transport

    def connection_lost(self, error) -> None:
        self._ended = True
        self._wake()
        if self._can_write is not None and not self._can_write.done():
            self._can_write.set_result(None)

    def pause_writing(self) -> None:
        self._can_write = self.loop.create_future()

    def resume_writing(self) -> None:
        if self._can_write is not None and not self._can_write.done():
            self._can_write.set_result(None)
        self._can_write = None

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    # -- the client's side ----------------------------------------------------------------

    def usable(self) -> bool:
        return not self._ended and self.transport is not None and not self.transport.is_closing()

    async def send(self, request: bytes) -> None:
        self._buffer.clear()
        self._answered = self._done = False
        self.transport.write(request)
        if self._can_write is not None:  # a large request: wait until the kernel took it
            await self._can_write
            if self._ended:
                raise ConnectionResetError("the engine closed the connection while the request was sent")

    async def _more(self) -> None:
        """Wait for more bytes; past the connection's end, :class:`_ClosedBeforeAnswer`
        if no byte of the answer came, else :class:`_BadResponse`."""
        if self._ended:
            if not self._answered:
                raise _ClosedBeforeAnswer()
            raise _BadResponse("the engine closed the connection inside an answer")
        await self._wait()

    async def read_head(self) -> tuple[int, dict[str, str]]:
        """The status and headers (lower-case names) of the answer (a ``100 Continue``
        skipped); its body is read next (:meth:`read_limited`)."""
        while True:
            end = self._buffer.find(b"\r\n\r\n")
            while end < 0:
                if len(self._buffer) > 65536:
                    raise _BadResponse("the answer's headers are over 64 KiB")
                await self._more()
                end = self._buffer.find(b"\r\n\r\n")
            head = bytes(self._buffer[:end])
            del self._buffer[:end + 4]
            status, headers = _parse_head(head)
            if status != 100:
                break
        self._chunked = "chunked" in headers.get("transfer-encoding", "").lower()
        length = headers.get("content-length")
        self._left = int(length) if length is not None and length.isdigit() and not self._chunked else None
        self._keep = headers.get("connection", "").lower() != "close" and (self._chunked or self._left is not None)
        return status, headers

    async def read_limited(self, max_lines: int | None) -> bytes:
        """The whole body; past ``max_lines`` lines (if given) :class:`_TooManyLines`
        (the caller then discards the connection)."""
        if self._chunked:
            body = await self._read_chunks(max_lines)
        else:
            counted, lines = 0, 0
            # By Content-Length, or to the connection's end; lines counted as they arrive.
            while len(self._buffer) < self._left if self._left is not None else not self._ended:
                if max_lines is not None:
                    lines += self._buffer.count(b"\n", counted)
                    counted = len(self._buffer)
                    if lines > max_lines:
                        raise _TooManyLines()
                if self._left is not None:
                    await self._more()
                else:
                    await self._wait()
            size = self._left if self._left is not None else len(self._buffer)
            body = bytes(self._buffer[:size])
            del self._buffer[:size]
            if max_lines is not None and body.count(b"\n") > max_lines:
                raise _TooManyLines()
        self._done = True
        return body

    async def _wait(self) -> None:
        """Until more bytes arrive or the connection ends."""
        self._waiter = self.loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    async def _read_chunks(self, max_lines: int | None) -> bytes:
        pieces, lines, position = [], 0, 0
        buffer = self._buffer
        while True:
            line_end = buffer.find(b"\r\n", position)
            while line_end < 0:
                await self._more()
                line_end = buffer.find(b"\r\n", position)
            size_line = bytes(buffer[position:line_end])
            try:
                size = int(size_line.split(b";")[0].strip(), 16)
            except ValueError:
                raise _BadResponse(f"a bad chunk size line: {size_line[:40]!r}") from None
            if size == 0:
                # Trailers (usually none), then the empty line that ends the answer.
                end = buffer.find(b"\r\n\r\n", line_end)
                while end < 0:
                    await self._more()
                    end = buffer.find(b"\r\n\r\n", line_end)
                del buffer[:end + 4]
                return b"".join(pieces)
            start = line_end + 2
            while len(buffer) < start + size + 2:
                await self._more()
            piece = bytes(buffer[start:start + size])
            lines += piece.count(b"\n")
            if max_lines is not None and lines > max_lines:
                raise _TooManyLines()
            pieces.append(piece)
            position = start + size + 2
            if position > _CHUNK:  # what was read is not kept twice
                del buffer[:position]
                position = 0

    def release(self) -> None:
        """Back to the pool if the answer was read whole and the engine keeps the connection."""
        if self._done and self._keep and self.usable():
            self.pool.give_back(self)
        else:
            self.discard()

    def discard(self) -> None:
        """Close the connection (an answer abandoned half-read is never reused)."""
        if self.transport is not None:
            _close_on_its_loop(self.loop, self.transport)


class _BadResponse(Exception):
    """The engine's answer is not HTTP/1.x as this client reads it."""


def _parse_head(head: bytes) -> tuple[int, dict[str, str]]:
    """The status and headers (lower-case names) of an HTTP/1.x answer's head (without
    its ending empty line)."""
    status_line, *lines = head.split(b"\r\n")
    parts = status_line.split(None, 2)
    if len(parts) < 2 or not parts[0].startswith(b"HTTP/1.") or not parts[1].isdigit():
        raise _BadResponse(f"not an HTTP/1.x status line: {status_line[:60]!r}")
    if len(lines) > 100:
        raise _BadResponse("more than 100 headers")
    headers: dict[str, str] = {}
    for line in lines:
        name, _, value = line.decode("latin-1").partition(":")
        headers[name.strip().lower()] = value.strip()
    return int(parts[1]), headers


def _close_on_its_loop(loop: asyncio.AbstractEventLoop, transport: asyncio.BaseTransport) -> None:
    """Close a loop connection from any thread: a transport is closed on its own loop
    (through the loop's thread-safe call from another thread: ``close`` at the server's
    shutdown runs in an executor thread). One whose loop has closed is left to be
    collected with it."""
    try:
        running = asyncio.get_running_loop()
    except RuntimeError:
        running = None
    if running is loop:
        transport.close()
        return
    try:
        loop.call_soon_threadsafe(transport.close)
    except RuntimeError:  # that loop is closed
        pass


class _EngineTimeout(RoboEarthError):
    """The engine did not answer within the request's timeout."""

    status = 503
    code = "store_timeout"


class _TooManyLines(Exception):
    pass


def _apart(triples: list[Triple], index: int) -> list[Triple]:
    """``triples`` with every blank node label suffixed by the graph's ``index``."""
    def relabel(term):
        return BNode(f"{term}g{index}") if isinstance(term, BNode) else term
    return [(relabel(s), p, relabel(o)) for s, p, o in triples]


def _whole(body: bytes) -> bytes:
    """``body``, unless the engine broke it off: Oxigraph server has sent 200 and the
    answer's head before its own time limit stops a query, and then ends the body with a
    line saying so (which no answer in any format ends with)."""
    if body.rstrip().endswith(_CANCELLED):
        raise QueryTimeout("the query ran past the time limit and was stopped")
    return body


def _media_type(response: _Response) -> str:
    return (response.getheader("Content-Type") or "").split(";")[0].strip().lower()


def _read_all(response: _Response) -> bytes:
    try:
        body = response.read()
    except BaseException:
        response.discard()
        raise
    response.release()
    return body


def _read_limited(response: _Response, max_lines: int | None, deadline: float) -> bytes:
    """The body, read chunk by chunk; past ``max_lines`` lines (if given) or ``deadline``
    the connection is closed (so the engine stops sending) and the query refused."""
    chunks, lines = [], 0
    try:
        while True:
            try:
                chunk = response.read1(_CHUNK)
            except socket.timeout:
                raise QueryTimeout("the query ran past the time limit and was stopped") from None
            if not chunk:
                break
            lines += chunk.count(b"\n")
            if max_lines is not None and lines > max_lines:
                raise _TooManyLines()
            if time.monotonic() > deadline:
                raise QueryTimeout("the query ran past the time limit and was stopped")
            chunks.append(chunk)
    except BaseException:
        response.discard()  # never handed back to the pool half-read
        raise
    response.release()
    return b"".join(chunks)


def _solutions_from_json(body: bytes) -> QueryResult:
    """SPARQL JSON results (with Virtuoso's ``typed-literal``) as rows or a boolean."""
    decoded = json.loads(body)
    if "boolean" in decoded:
        return bool(decoded["boolean"])
    variables = list(decoded.get("head", {}).get("vars", []))
    bindings = decoded.get("results", {}).get("bindings", [])
    if variables == ["__ASK_RETVAL"]:  # Virtuoso's ASK: one row, 1 or 0
        return any(binding.get("__ASK_RETVAL", {}).get("value") == "1" for binding in bindings)
    rows = Rows(variables)
    for binding in bindings:
        rows.rows.append({name: _term_from_json(value) for name, value in binding.items()})
    return rows


def _term_from_json(value: dict) -> Term:
    kind = value.get("type")
    if kind == "uri":
        return URIRef(value["value"])
    if kind == "bnode":
        return BNode(value["value"].removeprefix("nodeID://"))
    if "xml:lang" in value:
        return Literal(value["value"], lang=value["xml:lang"])
    datatype = value.get("datatype")
    if datatype is None or datatype == _XSD_STRING:
        return Literal(value["value"])
    return Literal(value["value"], datatype=URIRef(datatype))


def _rows_as_tsv(rows: Rows) -> bytes:
    """Rows as SPARQL TSV (lossless), the text :func:`convert_answer` reads."""
    lines = ["\t".join(f"?{name}" for name in rows.variables)]
    for row in rows:
        lines.append("\t".join(binding_text(row[name]) if name in row else "" for name in rows.variables))
    return ("\n".join(lines) + "\n").encode("utf-8")


__all__ = ["SERVICE_GRAPH", "SparqlHttpStore"]
