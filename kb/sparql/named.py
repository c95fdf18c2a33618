"""Named queries: every ``queries/*.rq`` file, loaded by its name, run with bound values.

A file starts with comment lines: the description, then one ``# @param NAME: text``
line per variable the caller binds. Values are bound with the store's substitutions
(SEP-0007), never pasted into the text, so a value is always one inert term.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources

from kb.errors import BadInput

_PARAM = re.compile(r"^#\s*@param\s+(\w+)\s*:\s*(.*)$")


@dataclass(frozen=True)
class NamedQuery:
    """One stored query: its file name without ``.rq``, what it answers, its text."""

    name: str
    description: str
    text: str
    parameters: dict[str, str]

    def check_bindings(self, bindings: dict) -> None:
        """Refuse bindings for variables the query does not declare as parameters."""
        unknown = set(bindings) - set(self.parameters)
        if unknown:
            raise BadInput(f"query {self.name!r} has no parameter(s) {', '.join(sorted(unknown))}; "
                           f"it takes: {', '.join(self.parameters) or 'none'}",
                           code="unknown_parameter")


def parse_named_query(name: str, text: str) -> NamedQuery:
    """Read the header comments of one ``.rq`` file."""
    description: list[str] = []
    parameters: dict[str, str] = {}
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped.startswith("#"):
            break
        param = _PARAM.match(stripped)
        if param:
            parameters[param.group(1)] = param.group(2).strip()
        else:
            description.append(stripped.lstrip("#").strip())
    return NamedQuery(name, " ".join(part for part in description if part), text, parameters)


def load_named_queries() -> dict[str, NamedQuery]:
    """All queries shipped in the ``queries`` package, by name, sorted by name."""
    folder = resources.files("queries")
    found = {}
    for entry in sorted(folder.iterdir(), key=lambda item: item.name):
        if entry.name.endswith(".rq"):
            name = entry.name[: -len(".rq")]
            found[name] = parse_named_query(name, entry.read_text(encoding="utf-8"))
    return found


# -- binding by text, for a store on a server ---------------------------------------------
#
# A SPARQL server takes no substitutions, so the remote store writes the bound terms into
# the text. Only ever into the service's own query text (the files in queries/ and the
# service's fixed queries, never a caller's), and tested on every file in queries/
# (tests/test_store.py): what follows is a scanner for that text, not a SPARQL parser.

# IRIs, strings and comments: where a ``?name`` is not a variable (masked, offsets kept).
_NOT_SYNTAX = re.compile(
    r"<[^<>\"{}|^`\\\s]*>"
    r"|\\."
    r"|'''(?:[^\\]|\\.)*?'''"
    r'|"""(?:[^\\]|\\.)*?"""'
    r"|'(?:[^'\\\n]|\\.)*'"
    r'|"(?:[^"\\\n]|\\.)*"'
    r"|#[^\n]*", re.DOTALL)
_VARIABLE = re.compile(r"[?$]([A-Za-z_][A-Za-z0-9_]*)")
_SELECT = re.compile(r"\bSELECT\b", re.IGNORECASE)
_WHERE_GROUP = re.compile(r"\bWHERE\s*\{", re.IGNORECASE)
_CONDITIONS = re.compile(r"\b(?:GROUP|ORDER)\s+BY\b(.*?)(?=\b(GROUP|HAVING|ORDER|LIMIT|OFFSET|VALUES)\b|$)",
                         re.IGNORECASE | re.DOTALL)
_AS_BEFORE = re.compile(r"\bAS\s*$", re.IGNORECASE)


def substituted(text: str, terms: Mapping[str, str]) -> str:
    """The service's own query ``text`` with each variable named in ``terms`` replaced by
    its term (SPARQL text), the way Oxigraph's substitutions bind a variable before
    evaluation: in the ``SELECT`` projection a bare ``?name`` becomes ``(TERM AS ?name)``,
    so answers still bind it, and in ``GROUP BY`` or ``ORDER BY`` it becomes ``(TERM)`` (a
    constant condition; a bare term is not one). Never for a caller's text.

    Raises
    ------
    ValueError
        A bound variable is the target of an ``AS`` or the query projects ``*`` (the
        service's queries never do).
    """
    projects_all, sites = _variable_sites(text)
    if projects_all:
        raise ValueError("a query that projects * cannot be given bindings")
    pieces, last = [], 0
    for start, end, name, place in sites:
        if name not in terms:
            continue
        if place == "as":
            raise ValueError(f"the bound variable ?{name} is the target of AS")
        term = terms[name]
        pieces.append(text[last:start])
        pieces.append(f"({term} AS ?{name})" if place == "projection"
                      else f"({term})" if place == "condition" else term)
        last = end
    pieces.append(text[last:])
    return "".join(pieces)


@functools.lru_cache(maxsize=256)
def _variable_sites(text: str) -> tuple[bool, tuple[tuple[int, int, str, str], ...]]:
    """Whether ``text`` projects ``*``, and where each of its variables stands: (start,
    end, name, place), place one of ``projection``, ``condition`` (GROUP BY / ORDER BY),
    ``as`` (the target of an ``AS``) or ``term``. Scanned once per text (the service's
    queries are few), so binding costs a join of the pieces."""
    masked = _NOT_SYNTAX.sub(lambda match: " " * len(match.group(0)), text)
    select = _SELECT.search(masked)
    where = _WHERE_GROUP.search(masked)
    projection = (select.end(), where.end() if where else len(masked)) if select else (0, 0)
    projects_all = bool(select) and masked[projection[0]:projection[1]].strip().split()[:1] in (
        ["*"], ["DISTINCT", "*"])
    conditions = [match.span(1) for match in _CONDITIONS.finditer(masked)]
    sites, depth = [], 0
    for position, character in enumerate(masked):
        if character == "(":
            depth += 1
        elif character == ")":
            depth -= 1
        elif character in "?$":
            match = _VARIABLE.match(masked, position)
            if match is None or (position and masked[position - 1].isalnum()):
                continue
            if _AS_BEFORE.search(masked[:position]):
                place = "as"
            elif projection[0] <= position < projection[1] and depth == 0:
                place = "projection"
            elif depth == 0 and any(start <= position < end for start, end in conditions):
                place = "condition"
            else:
                place = "term"
            sites.append((position, match.end(), match.group(1), place))
    return projects_all, tuple(sites)
