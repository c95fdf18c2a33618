"""The store's interface: what the knowledge base needs of a triple store.

All access to the triple store goes through :class:`GraphStore`, a narrow interface
(add to a graph, replace graphs, drop a graph, query, update, answer a public query), one
module per backend beside this one: :mod:`kb.store.oxigraph` (embedded) and
:mod:`kb.store.sparql_http` (a SPARQL 1.1 server, where the engines' differences are listed). Terms crossing the interface are rdflib's
(:class:`~rdflib.URIRef`, :class:`~rdflib.BNode`, :class:`~rdflib.Literal`): plain values
that every part of ``kb/`` already knows, whatever store is behind.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, Union

from rdflib import BNode, Literal, URIRef

from kb.sparql.results import Answer, Negotiated

Term = Union[URIRef, BNode, Literal]
Triple = tuple[Term, Term, Term]
Binding = Union[Term, str, int, float, bool]


@dataclass
class Rows:
    """The answer to a SELECT: the projected variables and one dict per solution.

    A variable left unbound in a solution is absent from its dict.
    """

    variables: list[str]
    rows: list[dict[str, Term]] = field(default_factory=list)

    def __iter__(self):
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)


QueryResult = Union[Rows, bool, list[Triple]]


class GraphStore(Protocol):
    """What the knowledge base needs of a triple store. Every write is one transaction."""

    def add_to_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        """Add triples to the named graph ``graph`` (created if absent)."""

    def replace_graph(self, graph: str, triples: Iterable[Triple]) -> None:
        """Make ``graph`` hold exactly ``triples``; readers see the old or the new graph."""

    def replace_graphs(self, graphs: Mapping[str, Iterable[Triple]]) -> None:
        """Replace several graphs in one transaction: readers see all old or all new."""

    def drop_graph(self, graph: str) -> None:
        """Remove ``graph`` and its triples; no error if it does not exist."""

    def query(self, text: str, bindings: Mapping[str, Binding] | None = None, *,
              union_default_graph: bool = True,
              default_graphs: Sequence[str] | None = None,
              named_graphs: Sequence[str] | None = None) -> QueryResult:
        """Run a SPARQL query with ``bindings`` substituted for its variables."""

    def update(self, text: str) -> None:
        """Run a SPARQL Update as one transaction."""

    def answer(self, text: str, *, formats: Negotiated, row_limit: int, time_limit: float,
               default_graphs: Sequence[str] | None = None,
               named_graphs: Sequence[str] | None = None, base_iri: str | None = None) -> Answer:
        """Run a public read-only query and serialise its answer (see :meth:`OxigraphStore.answer`)."""

    def graph_names(self) -> list[str]:
        """The IRIs of all named graphs."""

    @property
    def generation(self) -> int:
        """A number that changes with every write (caches key on it): through this object
        for the embedded store, through any process for a store on a server."""

    def close(self) -> None:
        """Release the store; it must not be used afterwards."""
