"""SPARQL result formats and content negotiation (plain data; no store, no Flask).

A query's answer is one of two kinds: *solutions* (SELECT and ASK) or a *graph*
(CONSTRUCT and DESCRIBE). The endpoint does not know the kind before the query runs, so
:func:`negotiate` picks a format for each kind up front from the ``Accept`` header and
any ``format``-style parameter; the store then uses the one for the kind it gets.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

from kb.errors import NotAcceptable

SOLUTIONS = "solutions"
GRAPH = "graph"


@dataclass(frozen=True)
class ResultFormat:
    """One serialisation: ``name`` (the store knows it by that), its canonical media
    type (the response's ``Content-Type``), other media types clients ask for it by,
    and the short names a ``format=`` parameter may use."""

    name: str
    kind: str
    media_type: str
    aliases: tuple[str, ...] = ()
    short_names: tuple[str, ...] = ()

    @property
    def media_types(self) -> tuple[str, ...]:
        return (self.media_type, *self.aliases)


#: Every format, in the server's order of preference within each kind (first = default).
FORMATS: tuple[ResultFormat, ...] = (
    # SPARQLWrapper asks for JSON as "application/sparql-results+json,application/json,
    # text/javascript,application/javascript"; rdflib's SPARQLStore asks for the XML type.
    ResultFormat("json", SOLUTIONS, "application/sparql-results+json",
                 ("application/json", "text/javascript", "application/javascript"), ("json",)),
    ResultFormat("xml", SOLUTIONS, "application/sparql-results+xml",
                 ("application/xml", "text/xml"), ("xml",)),
    ResultFormat("csv", SOLUTIONS, "text/csv", (), ("csv",)),
    ResultFormat("tsv", SOLUTIONS, "text/tab-separated-values", (), ("tsv",)),
    ResultFormat("turtle", GRAPH, "text/turtle",
                 ("application/turtle", "application/x-turtle"), ("turtle", "ttl")),
    ResultFormat("ntriples", GRAPH, "application/n-triples", (), ("ntriples", "n-triples", "nt")),
    ResultFormat("rdfxml", GRAPH, "application/rdf+xml",
                 ("application/xml", "text/xml"), ("rdfxml", "rdf+xml", "rdf", "xml")),
    ResultFormat("jsonld", GRAPH, "application/ld+json",
                 ("application/json",), ("jsonld", "json-ld", "json")),
)

@dataclass(frozen=True)
class Answer:
    """A serialised query answer: the bytes to send and their media type."""

    body: bytes
    media_type: str


BY_NAME = {result_format.name: result_format for result_format in FORMATS}

#: What :func:`negotiate` returns: the format name to use for each kind, or ``None``
#: when the client accepts none of that kind (answered 406 if the query is of it).
Negotiated = dict[str, "str | None"]


def negotiate(accept: str | None, hints: Iterable[str] = ()) -> Negotiated:
    """Pick, for each kind of answer, the format the client prefers.

    Parameters
    ----------
    accept:
        The request's ``Accept`` header; absent or empty means anything.
    hints:
        Values of ``format``, ``output`` or ``results`` parameters (SPARQLWrapper sends
        them): a short name (``json``, ``xml``, ``csv``, ``turtle`` ...) or a media type.
        A hint that names a format of a kind wins over ``Accept`` for that kind; one that
        names nothing known is ignored, never an error.

    Raises
    ------
    NotAcceptable
        The client accepts no format of either kind.
    """
    solutions, graph = _negotiate(accept, tuple(hints))
    if solutions is None and graph is None:
        raise NotAcceptable("none of the media types in Accept can be produced; use one of "
                            + ", ".join(f.media_type for f in FORMATS))
    return {SOLUTIONS: solutions, GRAPH: graph}


@functools.lru_cache(maxsize=256)
def _negotiate(accept: str | None, hints: tuple[str, ...]) -> tuple[str | None, str | None]:
    # Clients send the same few Accept headers again and again; parsing one costs more
    # than the short query it comes with.
    ranges = parse_accept(accept)
    chosen = []
    for kind in (SOLUTIONS, GRAPH):
        candidates = [f for f in FORMATS if f.kind == kind]
        hinted = _hinted(candidates, hints)
        chosen.append(hinted.name if hinted else _best(candidates, ranges))
    return chosen[0], chosen[1]


def not_acceptable_for(kind: str) -> NotAcceptable:
    """The error for a query whose kind of answer the client accepts no format of."""
    what = "SELECT and ASK" if kind == SOLUTIONS else "CONSTRUCT and DESCRIBE"
    offered = ", ".join(f.media_type for f in FORMATS if f.kind == kind)
    return NotAcceptable(f"{what} results can be sent as {offered}; Accept allows none of them")


def parse_accept(accept: str | None) -> list[tuple[str, float]]:
    """``Accept`` as (media range, quality) pairs; ``*/*`` when it is absent or empty.

    Parameters other than ``q`` are dropped; a quality that does not parse counts as 1.
    """
    if accept is None or not accept.strip():
        return [("*/*", 1.0)]
    ranges = []
    for part in accept.split(","):
        fields = [field.strip() for field in part.split(";")]
        media_range = fields[0].lower()
        if "/" not in media_range:
            continue
        quality = 1.0
        for parameter in fields[1:]:
            name, _, value = parameter.partition("=")
            if name.strip().lower() == "q":
                try:
                    quality = min(max(float(value), 0.0), 1.0)
                except ValueError:
                    quality = 1.0
        ranges.append((media_range, quality))
    return ranges


def _format_quality(candidate: ResultFormat, ranges: list[tuple[str, float]]) -> float:
    # RFC 9110 12.5.1: the most specific matching range decides. A range naming the
    # canonical type comes first, then one naming an alias; wildcards only speak for the
    # canonical type, so "text/*" means CSV, not JSON by way of text/javascript.
    def named(media_type: str) -> list[float]:
        return [quality for media_range, quality in ranges if media_range == media_type]

    for media_type in candidate.media_types:
        if named(media_type):
            return max(named(media_type))
    for wildcard in (candidate.media_type.split("/")[0] + "/*", "*/*"):
        if named(wildcard):
            return max(named(wildcard))
    return 0.0


def _best(candidates: list[ResultFormat], ranges: list[tuple[str, float]]) -> str | None:
    best, best_quality = None, 0.0
    for candidate in candidates:  # in server order, so ties go to the earlier one
        quality = _format_quality(candidate, ranges)
        if quality > best_quality:
            best, best_quality = candidate, quality
    return best.name if best else None


def _hinted(candidates: list[ResultFormat], hints: Iterable[str]) -> ResultFormat | None:
    for hint in hints:
        value = (hint or "").strip().lower()
        for candidate in candidates:
            if value in candidate.short_names or value.split(";")[0].strip() in candidate.media_types:
                return candidate
    return None
