"""The literals the service writes, each in the one lexical form it also binds in queries.

A named query matches a bound value by its exact term, so a number must be written the
same way everywhere (``repr`` of the float, not ``str`` here and ``%g`` there).
"""

from __future__ import annotations

from datetime import datetime, timezone

from rdflib import Literal
from rdflib.namespace import XSD


def double(value: float) -> Literal:
    """An ``xsd:double`` literal."""
    return Literal(repr(float(value)), datatype=XSD.double)


def integer(value: int) -> Literal:
    """An ``xsd:integer`` literal."""
    return Literal(str(int(value)), datatype=XSD.integer)


def now_literal() -> Literal:
    """The current time as an ``xsd:dateTime`` in UTC, to the millisecond."""
    return Literal(datetime.now(timezone.utc).isoformat(timespec="milliseconds"), datatype=XSD.dateTime)
