"""Checks of a public query's text: an update, a SERVICE call, a stated dataset."""

from __future__ import annotations

import re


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
