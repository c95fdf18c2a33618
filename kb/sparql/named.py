"""Named queries: every ``queries/*.rq`` file, loaded by its name, run with bound values.

A file starts with comment lines: the description, then one ``# @param NAME: text``
line per variable the caller binds. Values are bound with the store's substitutions
(SEP-0007), never pasted into the text, so a value is always one inert term.
"""

from __future__ import annotations

import re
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
