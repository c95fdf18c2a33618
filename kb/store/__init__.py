"""The RDF store: the :class:`GraphStore` interface and its backends, one module each.

:mod:`kb.store.base` is the interface; :mod:`kb.store.oxigraph` the embedded pyoxigraph
store (and the RDF parsers the rest of ``kb/`` uses); :mod:`kb.store.sparql_http` a store
on a SPARQL 1.1 server (Oxigraph server, Virtuoso).
"""

from kb.store.base import Binding, GraphStore, QueryResult, Rows, Term, Triple
from kb.store.oxigraph import OxigraphStore, decode_answer, parse_rdf

__all__ = ["Binding", "GraphStore", "OxigraphStore", "QueryResult", "Rows", "Term", "Triple",
           "decode_answer", "parse_rdf"]
