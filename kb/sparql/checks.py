"""What a caller's query may not do, decided on the parsed query.

A public query may not call ``SERVICE`` (Oxigraph would fetch the remote endpoint: the
server would send HTTP requests anywhere the caller names and quote the reply back) and
may not be an update. Whether it states its own dataset (``FROM`` / ``FROM NAMED``)
decides what its default graph is. All three are read from the query as rdflib's SPARQL
1.1 parser builds it (:func:`rdflib.plugins.sparql.parser.parseQuery`), never by scanning
the text: a keyword inside an IRI, a string, a comment or an escape is then no keyword,
and one hidden behind an escape is still one.

Parsing costs milliseconds (pyparsing), which the endpoint cannot pay on every short
query, so it is skipped when it cannot matter: SPARQL keywords are ASCII letters matched
without case, and the only escapes that could spell one are the code point escapes
``\\uXXXX`` / ``\\UXXXXXXXX`` (SPARQL 1.1 section 19.2: rdflib expands them everywhere
before parsing; Oxigraph only inside IRIs, names and strings, so for it a keyword is
always plain letters). The prologue's plain PREFIX and BASE declarations are skipped
(their IRIs are often the service's own ``…/mapservice#``; no keyword can be in them).
So a text whose rest, with those escapes expanded everywhere (again, in case one spells
another; past a few rounds it is parsed) and case folded, holds neither ``service`` nor
``from`` has no SERVICE and no dataset clause for either parser. Every other text is
parsed. A text rdflib cannot parse is refused (a disagreement between the two parsers
refuses, it never calls out), and the query workers have no network at all
(:mod:`kb.sparql.workers`).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from functools import lru_cache

from kb.errors import BadInput

__all__ = ["QueryShape", "check_public_query", "is_update", "names_an_iri_in", "refuse_update"]

_CODE_POINT_ESCAPE = re.compile(r"\\u([0-9A-Fa-f]{4})|\\U([0-9A-Fa-f]{8})")
#: Lower-case words whose absence (after escapes and case folding) proves there is nothing
#: to check: the keyword SERVICE and the FROM of a dataset clause.
_NEEDS_PARSING = ("service", "from")
#: The query's prologue as Oxigraph tokenizes it, strictly: PREFIX and BASE declarations
#: whose IRIs hold no escape, ASCII prefix names, comments, ASCII whitespace. Its IRIs may
#: say "service" (the service's own vocabulary is ``…/mapservice#``) but no keyword can
#: be in it; anything less plain ends the match, and the rest is looked at.
_IRI = r"<[^<>\"{}|^`\\\x00-\x20]*>"
_PROLOGUE = re.compile(
    r"(?:[ \t\r\n]+|#[^\r\n]*"
    r"|PREFIX[ \t\r\n]+(?:[A-Za-z](?:[A-Za-z0-9_.-]*[A-Za-z0-9_-])?)?:[ \t\r\n]*" + _IRI
    + r"|BASE[ \t\r\n]*" + _IRI + r")*", re.IGNORECASE)
#: Rounds of escape expansion before a text is taken as one that may name them.
_EXPANSION_ROUNDS = 4
#: Texts up to this many characters have their verdict kept (by text), the rest are parsed
#: each time: a cache of long texts would hold megabytes.
_CACHED_TEXT = 8192
# pyparsing keeps parser state in the grammar objects: one parse at a time per process
# (the query workers are single-threaded; the in-thread path shares this lock).
_PARSING = threading.Lock()

_SERVICE_REFUSED = "SERVICE is not allowed here: the endpoint answers from its own store only"
_UPDATE_REFUSED = "SPARQL Update is not allowed here: this endpoint is read-only"


@dataclass(frozen=True)
class QueryShape:
    """What the endpoint needs to know of an admitted query."""

    states_its_dataset: bool  #: it has FROM or FROM NAMED clauses


_PLAIN = QueryShape(states_its_dataset=False)


def check_public_query(text: str) -> QueryShape:
    """Admit ``text`` as a public, read-only query, or refuse it.

    Raises
    ------
    BadInput
        ``service_refused``: the query has a ``SERVICE`` pattern anywhere (a nested group,
        ``OPTIONAL``, ``EXISTS``, a sub-select ...); ``update_refused``: it is an update;
        ``sparql_syntax``: it may name SERVICE or FROM and the parser cannot read it (or it
        nests too deeply to read).
    """
    verdict = _cached_verdict(text) if len(text) <= _CACHED_TEXT else _verdict(text)
    if isinstance(verdict, BadInput):
        raise BadInput(verdict.message, code=verdict.code)
    return verdict


def is_update(text: str) -> bool:
    """True if rdflib's parser reads ``text`` as a SPARQL Update.

    For the refusal's message only: the store's query entry point never runs an update
    (Oxigraph answers it with a syntax error), so a text this misses changes nothing.
    """
    from rdflib.plugins.sparql import parser

    with _PARSING:
        try:
            parser.parseUpdate(text)
        except Exception:  # pyparsing's ParseException, RecursionError, a bad escape ...
            return False
    return True


def refuse_update() -> BadInput:
    """The one refusal of an update sent as a query."""
    return BadInput(_UPDATE_REFUSED, code="update_refused")


def _may_name(text: str) -> bool:
    """Whether ``text`` might hold SERVICE or FROM for some parser (see the module)."""
    text = text[_PROLOGUE.match(text).end():]
    # Expanding may make a new escape out of an expanded backslash: repeat until nothing
    # changes; a text that keeps changing past a few rounds is parsed rather than expanded
    # on (each round costs its length: nested escapes would make that quadratic).
    rounds = 0
    while "\\" in text:
        expanded = _CODE_POINT_ESCAPE.sub(_code_point, text)
        if expanded == text:
            break
        rounds += 1
        if rounds > _EXPANSION_ROUNDS:
            return True
        text = expanded
    folded = text.casefold()
    return any(word in folded for word in _NEEDS_PARSING)


def _code_point(match: re.Match) -> str:
    value = int(match.group(1) or match.group(2), 16)
    return chr(value) if value <= 0x10FFFF else "\ufffd"


@lru_cache(maxsize=512)
def _cached_verdict(text: str) -> QueryShape | BadInput:
    return _verdict(text)


def _verdict(text: str) -> QueryShape | BadInput:
    """The shape of ``text`` as rdflib parses it, or the refusal (returned, so that the
    cache keeps refusals too)."""
    if not _may_name(text):
        return _PLAIN
    from pyparsing import ParseBaseException
    from rdflib.plugins.sparql import parser

    with _PARSING:
        try:
            parsed = parser.parseQuery(text)
        except RecursionError:
            return BadInput("the query nests too deeply to be checked", code="sparql_syntax")
        except (ParseBaseException, ValueError) as error:
            failure = error
        else:
            failure = None
    if failure is not None:
        if is_update(text):
            return refuse_update()
        return BadInput(f"SPARQL syntax error (the endpoint reads every query that may name "
                        f"SERVICE or FROM with rdflib's SPARQL 1.1 parser): {failure}",
                        code="sparql_syntax")
    names = _pattern_names(parsed)
    if "ServiceGraphPattern" in names:
        return BadInput(_SERVICE_REFUSED, code="service_refused")
    return QueryShape(states_its_dataset="DatasetClause" in names)


def names_an_iri_in(text: str, schemes: tuple[str, ...]) -> bool:
    """True if the parsed ``text`` names an IRI in one of ``schemes`` (lower case, with the
    colon: ``("bif:", "sql:")``): an IRI, a prefix declared as one, or a prefixed name whose
    prefix is one (an engine's predefined prefixes). Always parsed (escapes expanded, case
    folded); a text rdflib cannot parse names one, as far as this check knows.

    For the engines whose query endpoint calls their own functions by IRI (Virtuoso's
    ``bif:``): the remote store's public queries there pay the parse.
    """
    from rdflib import URIRef
    from rdflib.plugins.sparql import parser
    from rdflib.plugins.sparql.parserutils import CompValue

    with _PARSING:
        try:
            parsed = parser.parseQuery(text)
        except Exception:  # pyparsing's ParseException, RecursionError, a bad escape ...
            return True
    prefixes = tuple(scheme.removesuffix(":") for scheme in schemes)
    for node in _nodes(parsed):
        if isinstance(node, URIRef) and str(node).strip().casefold().startswith(schemes):
            return True
        if isinstance(node, CompValue) and node.name in ("pname", "PrefixDecl"):
            if str(node.get("prefix") or "").casefold() in prefixes:
                return True
    return False


def _pattern_names(parsed) -> set[str]:
    """The names of every node of rdflib's parse tree (``ServiceGraphPattern``,
    ``DatasetClause``, ``SubSelect`` ...), however deep."""
    from rdflib.plugins.sparql.parserutils import CompValue

    return {node.name for node in _nodes(parsed) if isinstance(node, CompValue)}


def _nodes(parsed):
    """Every node of rdflib's parse tree, however deep (its leaves included)."""
    from pyparsing import ParseResults
    from rdflib.plugins.sparql.parserutils import CompValue

    pending = [parsed]
    while pending:
        node = pending.pop()
        yield node
        if isinstance(node, CompValue):
            pending.extend(node.values())
        elif isinstance(node, (ParseResults, list, tuple)):
            pending.extend(node)
        elif isinstance(node, dict):
            pending.extend(node.values())
