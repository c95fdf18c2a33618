"""Checks of a public query's text: an update, a SERVICE call, a stated dataset."""

from __future__ import annotations

import re
from collections.abc import Mapping


_UPDATE_KEYWORDS = re.compile(
    r"^\s*(INSERT|DELETE|LOAD|CLEAR|CREATE|DROP|COPY|MOVE|ADD|WITH)\b", re.IGNORECASE)
_PROLOGUE = re.compile(r"^\s*(#[^\n]*\n|PREFIX\s+[^\s:]*:\s*<[^>]*>|BASE\s*<[^>]*>)", re.IGNORECASE)


_GRAPH_FORMS = re.compile(r"^\s*(CONSTRUCT|DESCRIBE)\b", re.IGNORECASE)


def _after_prologue(text: str) -> str:
    rest = text
    while True:
        match = _PROLOGUE.match(rest)
        if not match:
            return rest
        rest = rest[match.end():]


def answers_a_graph(text: str) -> bool:
    """True if ``text`` is a CONSTRUCT or DESCRIBE query (its answer is triples)."""
    return bool(_GRAPH_FORMS.match(_after_prologue(text)))


def looks_like_update(text: str) -> bool:
    """True if ``text`` is a SPARQL Update rather than a query.

    Only used to give a clear refusal: the read-only entry point never hands text to
    an update method, so a text this misses still cannot change anything.
    """
    return bool(_UPDATE_KEYWORDS.match(_after_prologue(text)))


# IRIs, long and short strings, escapes in prefixed names (``ex:a\#b``, ``ex:a\'b``) and
# comments: the parts of a query where a keyword is not one. An escape is consumed before a
# ``#`` or a quote it escapes could be taken for a comment or a string (which would hide
# what follows from the check while the parser still reads it).
_NOT_SYNTAX = re.compile(
    r"<[^<>\"{}|^`\\\s]*>"
    r"|\\."
    r"|'''(?:[^\\]|\\.)*?'''"
    r'|"""(?:[^\\]|\\.)*?"""'
    r"|'(?:[^'\\\n]|\\.)*'"
    r'|"(?:[^"\\\n]|\\.)*"'
    r"|#[^\n]*", re.DOTALL)
_SERVICE = re.compile(r"\bSERVICE\b", re.IGNORECASE)
_FROM = re.compile(r"\bFROM\b", re.IGNORECASE)


def calls_a_service(text: str) -> bool:
    """True if ``text`` uses ``SERVICE``: Oxigraph would fetch the remote endpoint, so a
    public query could make the server send HTTP requests anywhere."""
    return bool(_SERVICE.search(_NOT_SYNTAX.sub(" ", text)))


def states_its_dataset(text: str) -> bool:
    """True if ``text`` has ``FROM`` or ``FROM NAMED`` clauses (the only use of ``FROM``)."""
    return bool(_FROM.search(_NOT_SYNTAX.sub(" ", text)))


_WHERE_GROUP = re.compile(r"\bWHERE\s*\{", re.IGNORECASE)


def where_group_start(text: str) -> int | None:
    """The offset just after the ``{`` that opens the query's ``WHERE`` group, or ``None``.

    Strings, IRIs and comments are skipped the way :func:`calls_a_service` skips them
    (masked with spaces, so offsets are kept).
    """
    masked = _NOT_SYNTAX.sub(lambda match: " " * len(match.group(0)), text)
    match = _WHERE_GROUP.search(masked)
    return None if match is None else match.end()


_VARIABLE = re.compile(r"[?$]([A-Za-z_][A-Za-z0-9_]*)")
_SELECT = re.compile(r"\bSELECT\b", re.IGNORECASE)
_GROUP_BY = re.compile(r"\bGROUP\s+BY\b(.*?)(?=\b(HAVING|ORDER|LIMIT|OFFSET|VALUES)\b|$)",
                       re.IGNORECASE | re.DOTALL)


def substituted(text: str, terms: Mapping[str, str]) -> str:
    """``text`` with each variable named in ``terms`` replaced by its term (SPARQL text),
    the way Oxigraph's substitutions bind a variable before evaluation: in the ``SELECT``
    projection a bare ``?name`` becomes ``(TERM AS ?name)``, so answers still bind it, and
    in ``GROUP BY`` it becomes ``(TERM)`` (a constant group condition).

    Raises
    ------
    ValueError
        A bound variable is the target of an ``AS`` or the query projects ``*`` (the
        callers, named queries, never do).
    """
    masked = _NOT_SYNTAX.sub(lambda match: " " * len(match.group(0)), text)
    select = _SELECT.search(masked)
    projection = (select.end(), where_group_start(masked) or len(masked)) if select else (0, 0)
    if select and masked[projection[0]:projection[1]].strip().split()[:1] in (["*"], ["DISTINCT", "*"]):
        raise ValueError("a query that projects * cannot be given bindings")
    grouping = _GROUP_BY.search(masked)
    group_by = grouping.span(1) if grouping else (0, 0)
    pieces, last, depth = [], 0, 0
    for position, character in enumerate(masked):
        if character == "(":
            depth += 1
        elif character == ")":
            depth -= 1
        elif character in "?$":
            match = _VARIABLE.match(masked, position)
            if match is None or match.group(1) not in terms or (position and masked[position - 1].isalnum()):
                continue
            term = terms[match.group(1)]
            if re.search(r"\bAS\s*$", masked[:position], re.IGNORECASE):
                raise ValueError(f"the bound variable ?{match.group(1)} is the target of AS")
            in_projection = projection[0] <= position < projection[1] and depth == 0
            pieces.append(text[last:position])
            in_group_by = group_by[0] <= position < group_by[1] and depth == 0
            pieces.append(f"({term} AS ?{match.group(1)})" if in_projection
                          else f"({term})" if in_group_by else term)
            last = match.end()
    pieces.append(text[last:])
    return "".join(pieces)


def refuse_what_a_public_query_may_not_do(text: str) -> None:
    """The checks every store's public ``answer`` makes first: no update, no SERVICE.

    Raises
    ------
    BadInput
        ``update_refused`` or ``service_refused``.
    """
    from kb.errors import BadInput

    if looks_like_update(text):
        raise BadInput("SPARQL Update is not allowed here: this endpoint is read-only",
                       code="update_refused")
    if calls_a_service(text):
        raise BadInput("SERVICE is not allowed here: the endpoint answers from its own store only",
                       code="service_refused")
