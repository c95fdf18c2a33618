"""The knowledge base: the one object that owns the store, the blobs, the settings and
the named queries. The command line, the API and the web pages all call it."""

from __future__ import annotations

import asyncio
import threading
from contextlib import nullcontext
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TypeVar

from kb.blobs import open_blob_store
from kb.errors import BadInput, NotFound, RoboEarthError
from kb.identifiers import UID_PATTERN, check_uid
from kb.locks import SharedLock
from kb.settings import Settings
from kb.sparql.admission import Admission
from kb.sparql.named import NamedQuery, load_named_queries
from kb.sparql.results import Answer, Negotiated, negotiate
from kb.sparql.workers import QueryJob, QueryWorkerPool
from kb.store import (
    Binding,
    GraphStore,
    OxigraphStore,
    QueryResult,
    Triple,
    decode_answer,
)
from kb.store.sparql_http import SparqlHttpStore
from kb.tokens import TokenRegistry

#: Resource kinds and the IRI path segment each is minted under.
RESOURCE_KINDS = ("environments", "robots", "maps", "events", "jobs", "subscriptions", "deliveries")

__all__ = ["KnowledgeBase", "RESOURCE_KINDS", "without_claims_on"]

T = TypeVar("T")

#: The formats :func:`kb.store.decode_answer` reads back, one per kind of answer.
_DECODABLE = "application/sparql-results+json, application/n-triples"


class KnowledgeBase:
    """The service's knowledge: RDF in one store, bytes in a blob store beside it.

    Parameters
    ----------
    settings:
        The service's settings (:meth:`Settings.load` if omitted).
    in_memory:
        Keep the RDF in memory (tests); the blobs stay where ``settings.blobs`` says.
    store:
        A ready :class:`GraphStore` to use instead of opening one.
    """

    def __init__(self, settings: Settings | None = None, *, in_memory: bool = False,
                 store: GraphStore | None = None) -> None:
        self.settings = settings if settings is not None else Settings.load()
        data = Path(self.settings.data)
        if store is not None:
            self.store = store
        elif in_memory:
            self.store = OxigraphStore(None)
        elif self.settings.store != "embedded":
            self.store = SparqlHttpStore(self.settings.store, self.settings.store_update or None)
        else:
            self.store = OxigraphStore(data / "store")
        self.blobs = open_blob_store(self.settings)
        self.tokens = TokenRegistry(data)
        self.queries: dict[str, NamedQuery] = load_named_queries()
        #: Held around every check-then-write of a resource (does it exist? then store it),
        #: so two uploads of one uid cannot both pass the check, in this process or in any
        #: other that shares the data folder (several processes on a remote store).
        self.writing = SharedLock(data / "locks" / "writing.lock")
        self._components: dict = {}
        self._components_lock = threading.Lock()
        self._query_workers: QueryWorkerPool | None = None
        self._query_workers_lock = threading.Lock()
        #: The gate of public queries (workers on disk, queries sent to a remote engine).
        self._admission = (Admission(self.settings.query_workers, queue_size=self.settings.query_queue,
                                     client_share=self.settings.query_client_share,
                                     what="query workers" if not isinstance(self.store, SparqlHttpStore)
                                     else "places for queries to the store")
                           if self.settings.query_workers else None)
        self._closed = False

    def component(self, factory: Callable[[KnowledgeBase], T]) -> T:
        """The one ``factory(self)`` of this knowledge base, made on first use (even when
        threads race), so that, say, every thread shares one map service and its locks.

        The knowledge base never imports what is built over it (:mod:`kb.service`): the
        factory is the key.
        """
        found = self._components.get(factory)
        if found is None:
            with self._components_lock:
                found = self._components.get(factory)
                if found is None:
                    found = self._components[factory] = factory(self)
        return found

    def without_claims_on_own_iris(self, triples: list[Triple]) -> tuple[list[Triple], int]:
        """The uploaded ``triples`` that are not about the service's own IRIs, and how many
        were left out: an upload may not speak for another resource (a robot's record, a
        map, an environment's floor height)."""
        return without_claims_on(triples, self.settings.base_iri)

    @property
    def generation(self) -> int:
        """A number that grows with every write to the store.

        Caches of derived answers key on it, so any write makes them stale at once. On
        the embedded store every write passes through this process; on a server it is the
        shared generation every write replaces in its own update request, whichever
        process made it (:mod:`kb.store.sparql_http`).
        """
        return self.store.generation

    # -- IRIs -------------------------------------------------------------------------

    def iri(self, kind: str, uid: str) -> str:
        """The IRI of resource ``uid`` of ``kind`` (``environments``, ``robots``, ``maps``)."""
        if kind not in RESOURCE_KINDS:
            raise ValueError(f"unknown resource kind {kind!r}")
        return f"{self.settings.base_iri}{kind}/{check_uid(uid)}"

    def uid_of(self, iri: str, kind: str) -> str | None:
        """The uid in ``iri`` if it is one of ours of ``kind``, else ``None``."""
        prefix = f"{self.settings.base_iri}{kind}/"
        if iri.startswith(prefix) and UID_PATTERN.fullmatch(iri[len(prefix):]):
            return iri[len(prefix):]
        return None

    # -- queries ----------------------------------------------------------------------

    def named_query(self, name: str) -> NamedQuery:
        try:
            return self.queries[name]
        except KeyError:
            raise NotFound(f"no named query {name!r}") from None

    def run(self, name: str, **bindings: Binding) -> QueryResult:
        """Run the named query ``name`` with ``bindings`` substituted for its parameters."""
        query = self.named_query(name)
        query.check_bindings(bindings)
        return self.store.query(query.text, bindings)

    def graph_turtle(self, iri: str) -> str:
        """A resource's named graph as Turtle, with the service's prefixes (every resource
        is a graph, so every resource page has this view)."""
        from rdflib import Graph, URIRef

        from kb.vocab import PREFIXES

        graph = Graph()
        for prefix, namespace in PREFIXES.items():
            graph.bind(prefix, namespace)
        for triple in self.run("graph", graph=URIRef(iri)):
            graph.add(triple)
        return graph.serialize(format="turtle")

    def public_query(self, text: str, *, default_graphs: Sequence[str] | None = None,
                     named_graphs: Sequence[str] | None = None) -> QueryResult:
        """:meth:`public_answer` read back into rows, a boolean or triples of rdflib terms:
        for callers inside the service (the query page, a map request's
        ``environment_query``), under the same limits and in the same killable workers.
        """
        answer = self.public_answer(text, accept=_DECODABLE, default_graphs=default_graphs,
                                    named_graphs=named_graphs)
        return decode_answer(answer)

    def public_answer(self, text: str, *, accept: str | None = None, format_hints: Iterable[str] = (),
                      default_graphs: Sequence[str] | None = None,
                      named_graphs: Sequence[str] | None = None) -> Answer:
        """Answer a caller's SPARQL query read-only, serialised as the caller prefers.

        ``accept`` is the ``Accept`` header and ``format_hints`` the values of any
        ``format`` / ``output`` / ``results`` parameters (see :func:`kb.sparql.results.negotiate`).
        ``default_graphs`` / ``named_graphs`` are the protocol's dataset; with neither,
        the default graph is the union of all graphs (or the query's own ``FROM``).

        On the on-disk store the query runs in a worker process that is killed at the
        time limit (:mod:`kb.sparql.workers`), so even an aggregate is really stopped; on
        a store on a SPARQL server it goes to the engine, whose own time limit stops it.
        Either way it first waits for one of ``query_workers`` places in the bounded queue
        (:mod:`kb.sparql.admission`), under the share of the client named by
        :data:`kb.sparql.admission.QUERY_CLIENT`; its time limit starts once it has its
        place. On the in-memory store (tests) or with ``query_workers = 0`` it runs in the
        calling thread without admission, and the time limit is only checked as the
        answer is written.

        Raises
        ------
        BadInput
            Empty query, an update, SERVICE, a syntax error, a bad graph IRI, too many rows.
        NotAcceptable
            No format the caller accepts fits the answer.
        ServiceBusy
            Every worker is busy and the queue (or this client's share of it) is full.
        QueryTimeout
            The time limit passed; the work has been stopped.
        QueryTooLarge
            The query's worker grew past the memory limit; the work has been stopped.
        StoreUnavailable
            The store failed (even after reopening a read-only handle once).
        """
        formats, limits = self._public_limits(text, accept, format_hints)
        if isinstance(self.store, SparqlHttpStore) and self._admission is not None:
            with self._admission.admitted():  # the store's clock starts inside
                return self.store.answer(text, formats=formats, default_graphs=default_graphs,
                                         named_graphs=named_graphs, **limits)
        workers = self._worker_pool()
        if workers is None:
            return self.store.answer(text, formats=formats, default_graphs=default_graphs,
                                     named_graphs=named_graphs, **limits)
        return workers.answer(self._query_job(text, formats, limits, default_graphs, named_graphs))

    async def public_answer_async(self, text: str, *, accept: str | None = None,
                                  format_hints: Iterable[str] = (),
                                  default_graphs: Sequence[str] | None = None,
                                  named_graphs: Sequence[str] | None = None) -> Answer:
        """:meth:`public_answer` for a coroutine of the server's event loop (``server.asgi``):
        the same checks, limits, admission and errors. On the on-disk store the query
        waits for its place and its worker's answer in the loop, holding no thread; on a
        remote store it waits for its place and the engine's answer there too
        (:meth:`kb.store.sparql_http.SparqlHttpStore.answer_async`). In-thread (the
        in-memory store, or ``query_workers = 0`` on the on-disk one) the store's own call
        runs in the loop's default executor.
        """
        formats, limits = self._public_limits(text, accept, format_hints)
        loop = asyncio.get_running_loop()

        def in_thread() -> Answer:
            return self.store.answer(text, formats=formats, default_graphs=default_graphs,
                                     named_graphs=named_graphs, **limits)

        if isinstance(self.store, SparqlHttpStore):
            # The store's clock starts inside the place (query_workers = 0: no admission).
            admitted = self._admission.admitted_async() if self._admission is not None else nullcontext()
            async with admitted:
                return await self.store.answer_async(text, formats=formats, default_graphs=default_graphs,
                                                     named_graphs=named_graphs, **limits)
        workers = self._worker_pool()
        if workers is None:
            return await loop.run_in_executor(None, in_thread)
        return await workers.answer_async(self._query_job(text, formats, limits, default_graphs, named_graphs))

    def _public_limits(self, text: str, accept: str | None,
                       format_hints: Iterable[str]) -> tuple[Negotiated, dict]:
        """The formats a public query is answered in, and its limits."""
        if not isinstance(text, str) or not text.strip():
            raise BadInput("the query is empty", code="empty_query")
        formats = negotiate(accept, format_hints)
        # Relative IRIs resolve against the service's base (Protocol: "MAY be the endpoint").
        return formats, {"row_limit": self.settings.query_row_limit,
                         "time_limit": self.settings.query_time_limit,
                         "base_iri": self.settings.base_iri}

    def _query_job(self, text: str, formats: Negotiated, limits: dict,
                   default_graphs: Sequence[str] | None, named_graphs: Sequence[str] | None) -> QueryJob:
        return QueryJob(
            text=text, formats=formats,
            default_graphs=None if default_graphs is None else tuple(default_graphs),
            named_graphs=None if named_graphs is None else tuple(named_graphs),
            generation=self.store.generation_for_readers(), **limits)

    def _worker_pool(self) -> QueryWorkerPool | None:
        """The query workers, started on first use; ``None`` when queries run in-thread."""
        path = getattr(self.store, "path", None)
        if self.settings.query_workers == 0 or path is None or not isinstance(self.store, OxigraphStore):
            return None
        with self._query_workers_lock:
            if self._closed:
                raise RoboEarthError("the knowledge base is closed", code="closed")
            if self._query_workers is None:
                self._query_workers = QueryWorkerPool(
                    path, self.settings.query_workers,
                    memory_limit_mib=self.settings.query_memory_limit,
                    admission=self._admission)
            return self._query_workers

    def close(self) -> None:
        """End the components' threads (any with a ``close``) and the query workers, then
        release the store. Closing twice does nothing."""
        with self._query_workers_lock:
            if self._closed:
                return
            self._closed = True
            workers, self._query_workers = self._query_workers, None
        with self._components_lock:
            components = list(self._components.values())
        for component in components:  # their threads first: they use the store
            stop = getattr(component, "close", None)
            if stop is not None:
                stop()
        if workers is not None:
            workers.close()
        if self._admission is not None:
            self._admission.close()
        self.store.close()


def without_claims_on(triples: list[Triple], base_iri: str) -> tuple[list[Triple], int]:
    """The ``triples`` whose subject is not under ``base_iri``, and how many were left out
    (:meth:`KnowledgeBase.without_claims_on_own_iris`, for work done away from the knowledge base)."""
    kept = [triple for triple in triples if not str(triple[0]).startswith(base_iri)]
    return kept, len(triples) - len(kept)
