"""The knowledge base: the one object that owns the store, the blobs, the settings and
the named queries. The command line, the API and the web pages all call it."""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from pathlib import Path

from kb.blobs import BlobStore
from kb.errors import BadInput, NotFound
from kb.identifiers import UID_PATTERN, check_uid
from kb.queries import NamedQuery, load_named_queries
from kb.settings import Settings
from kb.store import Binding, GraphStore, OxigraphStore, QueryResult
from kb.tokens import TokenRegistry

#: Resource kinds and the IRI path segment each is minted under.
RESOURCE_KINDS = ("environments", "robots", "maps")

__all__ = ["KnowledgeBase", "RESOURCE_KINDS"]


class KnowledgeBase:
    """The service's knowledge: RDF in one store, bytes in a blob store beside it.

    Parameters
    ----------
    settings:
        The service's settings (:meth:`Settings.load` if omitted).
    in_memory:
        Keep the RDF in memory and the blobs in ``settings.data`` (tests).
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
        else:
            self.store = OxigraphStore(data / "store")
        self.blobs = BlobStore(data / "blobs")
        self.tokens = TokenRegistry(data)
        self.queries: dict[str, NamedQuery] = load_named_queries()

    @cached_property
    def service(self):
        """The :class:`kb.service.MapService` answering map requests over this knowledge base."""
        from kb.service import MapService

        return MapService(self)

    @property
    def generation(self) -> int:
        """A number that grows with every write to the store.

        Caches of derived answers key on it, so any write makes them stale at once.
        (pyoxigraph's on-disk store admits one process, so every write passes here.)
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
        if iri.startswith(prefix) and UID_PATTERN.match(iri[len(prefix):]):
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

    def public_query(self, text: str, *, default_graphs: Sequence[str] | None = None,
                     named_graphs: Sequence[str] | None = None) -> QueryResult:
        """Run a caller's query read-only, within the row and time limits of the settings.

        With no dataset given, the default graph is the union of all graphs.
        """
        if not isinstance(text, str) or not text.strip():
            raise BadInput("the query is empty", code="empty_query")
        return self.store.query_limited(
            text, row_limit=self.settings.query_row_limit,
            time_limit=self.settings.query_time_limit,
            default_graphs=default_graphs, named_graphs=named_graphs)

    def close(self) -> None:
        self.store.close()
