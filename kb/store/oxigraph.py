""":class:`~kb.store.base.GraphStore` over pyoxigraph, on disk or in memory.

No code outside this module touches pyoxigraph terms; :func:`parse_rdf` and
:func:`decode_answer` use its parsers for the rest of ``kb/``.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import pyoxigraph as ox
from rdflib import BNode, Literal, URIRef

from kb.errors import BadInput, QueryTimeout, StoreUnavailable
from kb.sparql.checks import check_public_query, is_update, refuse_update
from kb.sparql.results import BY_NAME, GRAPH, SOLUTIONS, Answer, Negotiated, not_acceptable_for
from kb.store.base import Binding, QueryResult, Rows, Term, Triple

_XSD_STRING = "http://www.w3.org/2001/XMLSchema#string"


class OxigraphStore:
    """:class:`GraphStore` over a pyoxigraph ``Store``, on disk or in memory.

    Parameters
    ----------
    path:
        Directory of the on-disk store (created if needed), or ``None`` for a store
        in memory. pyoxigraph's on-disk store admits one writing process.
    read_only:
        Open the on-disk store at ``path`` for reading only, beside the process that
        writes it (the endpoint's query workers do). Such a handle is a snapshot: it sees
        the commits made before it was opened, so a reader calls :meth:`reopen` when
        :attr:`generation` of the writer has moved.
    """

    def __init__(self, path: str | Path | None = None, *, read_only: bool = False) -> None:
        self.path = None if path is None else Path(path)
        self.read_only = read_only
        self._writes = itertools.count(1)
        self._generation = 0
        self._flushed_generation = -1  # -1: the log may hold a previous process's writes
        self._flush_lock = threading.Lock()
        if self.path is None:
            if read_only:
                raise ValueError("a read-only store needs the path of an on-disk store")
            self._store = ox.Store()
        elif read_only:
            self._store = self._open_read_only()
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            try:
                self._store = ox.Store(str(self.path))
            except OSError as error:
                raise StoreUnavailable(f"cannot open the store in {self.path}: {error}") from None

    def _open_read_only(self):
        # The writer may delete a table file (compaction) between the moment a reader
        # reads the list of files and the moment it opens them: RocksDB then reports
        # "Corruption ... No such file". The next attempt reads the new list.
        for attempt in range(20):
            try:
                return ox.Store.read_only(str(self.path))
            except (OSError, RuntimeError) as error:
                failure = error
                time.sleep(0.01 * (attempt + 1))
        raise StoreUnavailable(f"cannot open the store in {self.path} for reading: {failure}")

    def reopen(self) -> None:
        """Open a read-only handle again, so that it sees every commit made until now."""
        if not self.read_only:
            raise ValueError("only a read-only store is reopened")
        self._store = self._open_read_only()

    @property
    def generation(self) -> int:
        """A number that changes after every write through this object (0 before any).

        pyoxigraph admits one writing process, so in the server this counts every commit;
        query workers compare it with the one their read-only snapshot was opened at.
        """
        return self._generation

    def generation_for_readers(self) -> int:
        """Make every write so far cheap for a read-only handle to see; return :attr:`generation`.

        A read-only handle replays the write-ahead log when it opens, which takes seconds
        after a large import (4.6 s for 200,000 triples here) and milliseconds after a
        flush. So the first query after a write flushes the writer's buffers, once per
        generation, instead of every worker replaying them.
        """
        generation = self._generation
        if self.path is not None and not self.read_only and self._flushed_generation != generation:
            with self._flush_lock:
                if self._flushed_generation != generation:
                    self._store.flush()
                    self._flushed_generation = generation
        return generation

    def _wrote(self) -> None:
        # next() of an itertools.count is atomic under the GIL: concurrent writers
        # never hand out the same generation.
        self._generation = next(self._writes)

    # -- writes ---------------------------------------------------------------------

    def add_to_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        target = _named_node(graph)
        quads = [ox.Quad(*_triple_to_ox(triple), target) for triple in triples]
        try:
            self._store.extend(quads)
        finally:
            self._wrote()

    def replace_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        self.replace_graphs({graph: triples})

    def replace_graphs(self, graphs: Mapping[str, Iterable[Triple]]) -> None:
        # Everything is converted and serialised before the store is touched, so a
        # failure while reading the triples changes nothing. The drops and inserts
        # then run as one SPARQL Update, which Oxigraph applies in one transaction.
        drops, blocks = [], []
        for graph, triples in graphs.items():
            target = _named_node(graph)
            data = ntriples_text(triples)
            drops.append(f"DROP SILENT GRAPH {target} ;\n")
            blocks.append(f"GRAPH {target} {{\n{data}}}\n")
        if drops:
            # One INSERT DATA block, so a blank node shared by two graphs stays one node.
            try:
                self._store.update("".join(drops) + "INSERT DATA {\n" + "".join(blocks) + "}")
            finally:
                self._wrote()

    def drop_graph(self, graph: str) -> None:
        target = _named_node(graph)
        try:
            self._store.update(f"DROP SILENT GRAPH {target}")
        finally:
            self._wrote()

    def update(self, text: str) -> None:
        try:
            self._store.update(text)
        except SyntaxError as error:
            raise BadInput(f"SPARQL Update syntax error: {error}", code="sparql_syntax") from None
        finally:
            self._wrote()

    # -- reads ----------------------------------------------------------------------

    def query(self, text: str, bindings: Mapping[str, Binding] | None = None, *,
              union_default_graph: bool = True,
              default_graphs: Sequence[str] | None = None,
              named_graphs: Sequence[str] | None = None) -> QueryResult:
        result = self._execute(text, bindings, union_default_graph, default_graphs, named_graphs)
        try:
            return _collect(result)
        finally:
            del result  # see _collect

    def answer(self, text: str, *, formats: Negotiated, row_limit: int, time_limit: float,
               default_graphs: Sequence[str] | None = None,
               named_graphs: Sequence[str] | None = None, base_iri: str | None = None) -> Answer:
        """Run a public, read-only query and serialise its answer with Oxigraph's writers.

        ``formats`` names the format for each kind of answer (see :func:`kb.sparql.results.negotiate`);
        relative IRIs in the query are resolved against ``base_iri``.
        With no dataset given, the default graph is the union of all graphs; a given
        ``default_graphs`` / ``named_graphs`` replaces the query's own ``FROM`` clauses.

        The row limit is enforced inside the Rust serialiser: solutions are written as
        TSV, and triples as N-Triples, whose every row is one line, to a buffer that counts
        lines and stops the evaluation once there are too many; any other format is then
        converted from that (lossless) text by Oxigraph's parser and writer. The time check
        runs on every buffer write, so it too is cooperative: an aggregate that computes for
        a minute before its first row is not stopped here (the query workers do that).

        Raises
        ------
        BadInput
            What :func:`kb.sparql.checks.check_public_query` refuses (an update, SERVICE),
            a syntax error (``sparql_syntax``, with the parser's message), an invalid graph
            IRI (``bad_iri``), more than ``row_limit`` rows or triples (``too_many_rows``),
            or an answer that cannot be written in the format asked for (``query_failed``).
        StoreUnavailable
            The store failed while evaluating (a vanished table file under a read-only
            snapshot, an I/O error): 503, the caller did nothing wrong.
        NotAcceptable
            ``formats`` has no format for the kind of answer the query gives.
        QueryTimeout
            The answer was not written within ``time_limit`` seconds.
        """
        shape = check_public_query(text)
        if named_graphs is not None and default_graphs is None:
            # SPARQL 1.1 Protocol 2.1.4: a dataset given by the protocol is all there is;
            # with named graphs only, the default graph is empty.
            default_graphs = []
        deadline = time.monotonic() + time_limit
        # Without a dataset from the protocol or the query, the default graph is the union
        # of all graphs; a query's own FROM clauses are honoured when the protocol gives none.
        union = default_graphs is not None or not shape.states_its_dataset
        try:
            result = self._execute(text, None, union, default_graphs, named_graphs, base_iri)
        except BadInput as error:
            if error.code == "sparql_syntax" and is_update(text):
                raise refuse_update() from None
            raise
        except (OSError, RuntimeError) as error:
            raise _store_fault(error) from None
        try:
            return self._serialise(result, formats, row_limit, deadline)
        finally:
            del result  # see _collect

    def _serialise(self, result, formats: Negotiated, row_limit: int, deadline: float) -> Answer:
        try:
            kind = GRAPH if isinstance(result, ox.QueryTriples) else SOLUTIONS
            name = formats.get(kind)
            if name is None:
                raise not_acceptable_for(kind)
            try:
                if isinstance(result, ox.QueryBoolean):
                    return convert_answer(None, kind, name, boolean=bool(result))
                # The first TSV line is the header; N-Triples has none.
                lines = _LineLimitedBuffer(row_limit + (kind == SOLUTIONS), deadline)
                result.serialize(output=lines, format=ox.QueryResultsFormat.TSV if kind == SOLUTIONS
                                 else ox.RdfFormat.N_TRIPLES)
            except _TooManyLines:
                raise BadInput(f"the answer has more than {row_limit} rows; add a LIMIT to the query",
                               code="too_many_rows") from None
            except _PastDeadline:
                raise QueryTimeout("the query ran past the time limit and was stopped") from None
            except (OSError, RuntimeError) as error:
                raise _store_fault(error) from None
            except ValueError as error:
                raise BadInput(f"the query failed: {error}", code="query_failed") from None
            return convert_answer(lines.getvalue(), kind, name)
        finally:
            result = None  # see _collect

    def graph_names(self) -> list[str]:
        return [node.value for node in self._store.named_graphs() if isinstance(node, ox.NamedNode)]

    def close(self) -> None:
        if self.path is not None and not self.read_only:
            self._store.flush()
        del self._store

    def _execute(self, text, bindings, union_default_graph, default_graphs, named_graphs, base_iri=None):
        options: dict = {}
        if base_iri is not None:
            options["base_iri"] = base_iri
        if default_graphs is not None:
            options["default_graph"] = [_named_node(g) for g in default_graphs]
        else:
            options["use_default_graph_as_union"] = union_default_graph
        if named_graphs is not None:
            options["named_graphs"] = [_named_node(g) for g in named_graphs]
        if bindings:
            options["substitutions"] = {ox.Variable(name): _binding_to_ox(value)
                                        for name, value in bindings.items()}
        try:
            return self._store.query(text, **options)
        except SyntaxError as error:
            raise BadInput(f"SPARQL syntax error: {error}", code="sparql_syntax") from None


def convert_answer(body: bytes | None, kind: str, name: str, *, boolean: bool | None = None) -> Answer:
    """An answer in the format ``name`` from SPARQL TSV (solutions) or N-Triples (a graph),
    the lossless line formats answers are counted in, or from an ASK's ``boolean``.

    Raises
    ------
    BadInput
        The text does not parse (``query_failed``).
    """
    media_type = BY_NAME[name].media_type
    try:
        if boolean is not None:
            # pyoxigraph makes booleans only as answers: ask an empty store.
            answered = _EMPTY.query("ASK {}" if boolean else "ASK { FILTER(false) }")
            return Answer(answered.serialize(format=_RESULTS_FORMATS[name]), media_type)
        if kind == SOLUTIONS:
            if name != "tsv":
                body = ox.parse_query_results(body, ox.QueryResultsFormat.TSV).serialize(
                    format=_RESULTS_FORMATS[name])
        elif name != "ntriples":
            body = ox.serialize(ox.parse(body, ox.RdfFormat.N_TRIPLES), format=_RDF_FORMATS[name])
    except (OSError, RuntimeError, ValueError) as error:
        # A format that cannot hold the answer (JSON-LD has no RDF 1.2 triple terms;
        # pyoxigraph says so with an OSError) is the query's problem, not the store's.
        raise BadInput(f"the query failed: {error}", code="query_failed") from None
    return Answer(body or b"", media_type)


def query_kind(text: str, base_iri: str | None = None) -> str:
    """``GRAPH`` or ``SOLUTIONS``: what ``text`` answers, as Oxigraph's parser reads it
    (on an empty store; pyoxigraph evaluates lazily, except an ASK or an aggregate).

    Raises
    ------
    BadInput
        ``text`` is not a query (``sparql_syntax``, with the parser's message) or calls a
        function Oxigraph does not have (``query_failed``).
    """
    try:
        result = _EMPTY.query(text, base_iri=base_iri)
    except SyntaxError as error:
        raise BadInput(f"SPARQL syntax error: {error}", code="sparql_syntax") from None
    except RuntimeError as error:  # planned, not run: a function Oxigraph does not know
        raise BadInput(f"the query failed: {error}", code="query_failed") from None
    return GRAPH if isinstance(result, ox.QueryTriples) else SOLUTIONS


def binding_text(value: Binding) -> str:
    """A term or plain value as SPARQL / N-Triples text (escaped by Oxigraph's writer)."""
    return str(_binding_to_ox(value))


def ntriples_text(triples: Iterable[Triple]) -> str:
    """Triples as N-Triples, one a line (Oxigraph's writer)."""
    return ox.serialize([ox.Triple(*_triple_to_ox(t)) for t in triples],
                        format=ox.RdfFormat.N_TRIPLES).decode("utf-8")


_EMPTY = ox.Store()


def _store_fault(error: Exception) -> StoreUnavailable:
    # A public query names no other endpoint (SERVICE is refused), so what fails while it
    # is evaluated is the store: RocksDB's "IO error: No such file" when a read-only
    # snapshot meets a table file the writer compacted away, a corruption report. The
    # query workers reopen their handle and retry once on this error.
    return StoreUnavailable(f"the store failed while answering: {error}")


_RESULTS_FORMATS = {"json": ox.QueryResultsFormat.JSON, "xml": ox.QueryResultsFormat.XML,
                    "csv": ox.QueryResultsFormat.CSV, "tsv": ox.QueryResultsFormat.TSV}
_RDF_FORMATS = {"turtle": ox.RdfFormat.TURTLE, "ntriples": ox.RdfFormat.N_TRIPLES,
                "rdfxml": ox.RdfFormat.RDF_XML, "jsonld": ox.RdfFormat.JSON_LD}


class _TooManyLines(Exception):
    pass


class _PastDeadline(Exception):
    pass


class _LineLimitedBuffer:
    """A binary sink for Oxigraph's writers that refuses more than ``max_lines`` lines
    or any write after ``deadline``; raising from ``write`` stops the evaluation."""

    def __init__(self, max_lines: int, deadline: float) -> None:
        self._chunks: list[bytes] = []
        self._lines = 0
        self._max_lines = max_lines
        self._deadline = deadline

    def write(self, chunk) -> int:
        chunk = bytes(chunk)
        self._lines += chunk.count(b"\n")
        if self._lines > self._max_lines:
            raise _TooManyLines()
        if time.monotonic() > self._deadline:
            raise _PastDeadline()
        self._chunks.append(chunk)
        return len(chunk)

    def flush(self) -> None:
        pass

    def getvalue(self) -> bytes:
        return b"".join(self._chunks)


def _collect(result) -> QueryResult:
    # pyoxigraph's result iterators may only be dropped by the thread that made them (pyo3
    # "unsendable"): one kept alive by a traceback's frame until the garbage collector
    # frees it, on whatever thread runs it then, raises there. So no frame keeps one: the
    # callers delete theirs in `finally`, and this function its own.
    try:
        if isinstance(result, ox.QueryBoolean):
            return bool(result)
        if isinstance(result, ox.QuerySolutions):
            variables = [variable.value for variable in result.variables]
            rows = Rows(variables)
            for solution in result:
                rows.rows.append({name: _term_from_ox(solution[name])
                                  for name in variables if solution[name] is not None})
            return rows
        return [(_term_from_ox(triple.subject), _term_from_ox(triple.predicate),
                 _term_from_ox(triple.object)) for triple in result]
    finally:
        result = solution = None


def triples_from_ox(triples) -> list[Triple]:
    """pyoxigraph triples as triples of rdflib terms."""
    return [(_term_from_ox(t.subject), _term_from_ox(t.predicate), _term_from_ox(t.object)) for t in triples]


def decode_answer(answer: Answer) -> QueryResult:
    """A serialised answer in SPARQL JSON (SELECT, ASK) or N-Triples (CONSTRUCT, DESCRIBE)
    read back into rows, a boolean or triples of rdflib terms."""
    if answer.media_type.startswith("application/sparql-results+json"):
        return _collect(ox.parse_query_results(answer.body, format=ox.QueryResultsFormat.JSON))
    if answer.media_type.startswith("application/n-triples"):
        return [(_term_from_ox(t.subject), _term_from_ox(t.predicate), _term_from_ox(t.object))
                for t in ox.parse(answer.body, format=ox.RdfFormat.N_TRIPLES)]
    raise ValueError(f"cannot decode an answer of type {answer.media_type}")


# -- term conversion (the only place that knows both term families) ---------------------

def _named_node(iri: str) -> ox.NamedNode:
    try:
        return ox.NamedNode(str(iri))
    except ValueError as error:
        raise BadInput(f"not a valid IRI: {iri!r} ({error})", code="bad_iri") from None


def check_iri(iri: str) -> None:
    """Refuse (``bad_iri``) what Oxigraph would not take as an IRI: a protocol dataset's
    graph, checked before a remote engine is asked (whose refusal would not say so)."""
    _named_node(iri)


def _binding_to_ox(value: Binding):
    if isinstance(value, (URIRef, BNode, Literal)):
        return _term_to_ox(value)
    if isinstance(value, (bool, int, float, str)):
        return ox.Literal(value)
    raise TypeError(f"cannot bind a {type(value).__name__} in a query")


def _term_to_ox(term: Term):
    if isinstance(term, URIRef):
        return _named_node(term)
    if isinstance(term, BNode):
        return ox.BlankNode(_blank_id(str(term)))
    if isinstance(term, Literal):
        if term.language:
            return ox.Literal(str(term), language=term.language)
        if term.datatype is not None:
            return ox.Literal(str(term), datatype=_named_node(term.datatype))
        return ox.Literal(str(term))
    raise TypeError(f"not an RDF term: {term!r}")


def _blank_id(label: str) -> str:
    # pyoxigraph wants blank node ids of letters, digits, '_' and '-' only.
    return re.sub(r"[^A-Za-z0-9_-]", "_", label) or "b"


def _triple_to_ox(triple: Triple):
    subject, predicate, obj = triple
    return _term_to_ox(subject), _term_to_ox(predicate), _term_to_ox(obj)


def _term_from_ox(term) -> Term:
    if isinstance(term, ox.NamedNode):
        return URIRef(term.value)
    if isinstance(term, ox.BlankNode):
        return BNode(term.value)
    if isinstance(term, ox.Literal):
        if term.language:
            return Literal(term.value, lang=term.language)
        if term.datatype.value == _XSD_STRING:
            return Literal(term.value)
        return Literal(term.value, datatype=URIRef(term.datatype.value))
    raise TypeError(f"unsupported term from the store: {term!r}")


# -- parsing (pyoxigraph's parsers are ~40x faster than rdflib's on KnowRob files) ---------

_PARSE_FORMATS = {"xml": ox.RdfFormat.RDF_XML, "turtle": ox.RdfFormat.TURTLE,
                  "ntriples": ox.RdfFormat.N_TRIPLES}


def parse_rdf(data: bytes, format: str, base_iri: str | None = None, *,
              max_triples: int | None = None) -> list[Triple]:
    """Parse an RDF document into triples of rdflib terms (named graphs are merged).

    ``format`` is ``xml`` (RDF/XML), ``turtle`` or ``ntriples``. The caller makes
    untrusted RDF/XML safe first (no DTD: see :mod:`kb.robot.srdl`); this parser never
    fetches anything. With ``max_triples``, parsing stops after ``max_triples + 1``
    triples, so that the caller can tell a document over its limit without reading all of it.

    Raises
    ------
    BadInput
        The document does not parse (``code="bad_rdf"``, with the parser's message).
    """
    # The same IRIs recur thousands of times in a robot; convert each distinct term once
    # (rdflib validates every new URIRef, which dominates the parse time otherwise).
    terms: dict = {}

    def convert(term):
        found = terms.get(term)
        if found is None:
            found = terms[term] = _term_from_ox(term)
        return found

    try:
        quads = ox.parse(data, format=_PARSE_FORMATS[format], base_iri=base_iri)
        if max_triples is not None:
            # The parser yields as it reads: stop at once, not after the whole document.
            quads = itertools.islice(quads, max_triples + 1)
        triples = [(convert(q.subject), convert(q.predicate), convert(q.object)) for q in quads]
    except SyntaxError as error:
        raise BadInput(f"the {format} document does not parse: {error}", code="bad_rdf") from None
    except ValueError as error:
        raise BadInput(f"the {format} document does not parse: {error}", code="bad_rdf") from None
    return triples
