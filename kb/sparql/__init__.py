"""Public SPARQL: named queries, result formats, the checks of a caller's query, the killable workers."""
