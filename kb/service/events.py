"""Events: what changed, kept in the store for subscribers (webhooks, Server-Sent Events).

An event is a graph ``<{base}events/{id}>`` of its own, written in the same transaction
as the change it reports, so a change is never stored without its event nor an event
without its change. Its id sorts in the order events were made: the time in
nanoseconds, minted while the knowledge base's write lock is held (so one process never
commits an older id after a newer one), then a counter. Every event also makes, in that
same transaction, one pending delivery per webhook subscription that wants it
(:mod:`kb.service.webhooks` sends them). Events older than ``event_retention`` seconds
are dropped by the background worker.

Types: ``octomap.revised`` (a new revision of an environment's OctoMap),
``map.generated`` (a map remade for a new revision, with its changes) and
``map.superseded`` (an older map and the one that replaces it).
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Iterator

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF

from kb.errors import ServiceBusy
from kb.knowledge import KnowledgeBase
from kb.literals import now_literal
from kb.store import Triple
from kb.vocab import RE

EVENT_TYPES = ("octomap.revised", "map.generated", "map.superseded")

_counter = itertools.count()
_clock = threading.Lock()
_last_id = [""]


def mint_event_id() -> str:
    """A new event id, greater than every id minted before in this process.

    Call it with the knowledge base's write lock held, right before the commit.
    """
    with _clock:
        candidate = f"{time.time_ns():020d}-{next(_counter) % 1000000:06d}"
        if candidate <= _last_id[0]:  # the clock went back: stay ordered
            candidate = _last_id[0][:20] + f"-{next(_counter) % 1000000:06d}"
        _last_id[0] = candidate
        return candidate


def event_graphs(knowledge_base: KnowledgeBase, event_type: str, environment: str,
                 payload: dict) -> dict[str, list[Triple]]:
    """The graphs of one new event (and of its webhook deliveries), to be committed with
    the change it reports. ``payload`` gets the event's id, type, environment and time.

    Call it with ``knowledge_base.writing`` held.
    """
    from kb.service.webhooks import delivery_graphs

    if event_type not in EVENT_TYPES:
        raise ValueError(f"unknown event type {event_type!r}")
    event_id = mint_event_id()
    iri = URIRef(knowledge_base.iri("events", event_id))
    created = now_literal()
    body = {"id": event_id, "type": event_type,
            "environment": knowledge_base.uid_of(environment, "environments"),
            "time": str(created), **payload}
    text = json.dumps(body, sort_keys=True)
    graphs = {str(iri): [
        (iri, RDF.type, RE.Event),
        (iri, RE.eventId, Literal(event_id)),
        (iri, RE.eventType, Literal(event_type)),
        (iri, RE.aboutEnvironment, URIRef(environment)),
        (iri, RE.payload, Literal(text)),
        (iri, PROV.generatedAtTime, created),
    ]}
    graphs.update(delivery_graphs(knowledge_base, event_id, event_type, environment, text))
    return graphs


def events_after(knowledge_base: KnowledgeBase, after: str = "",
                 environment: str | None = None) -> list[dict]:
    """Events after id ``after`` (all kept, for ``""``), oldest first, at most 500;
    only ``environment``'s (an IRI) if given. Each is ``{"id", "type", "data"}``,
    ``data`` the JSON text subscribers get."""
    bindings = {"after": Literal(after)}
    if environment is not None:
        bindings["environment"] = URIRef(environment)
    return [{"id": str(row["id"]), "type": str(row["type"]), "data": str(row["payload"])}
            for row in knowledge_base.run("events-after", **bindings)]


def latest_event_id(knowledge_base: KnowledgeBase, environment: str | None = None) -> str:
    """The newest kept event's id (``""`` if none): where a new subscriber starts."""
    bindings = {} if environment is None else {"environment": URIRef(environment)}
    rows = knowledge_base.run("latest-event", **bindings)
    return str(rows.rows[0]["id"]) if len(rows) else ""


def drop_expired_events(knowledge_base: KnowledgeBase) -> int:
    """Drop the events older than ``event_retention`` seconds; return how many."""
    cutoff = f"{time.time_ns() - int(knowledge_base.settings.event_retention * 1e9):020d}"
    rows = knowledge_base.run("expired-events", before=Literal(cutoff))
    for row in rows:
        knowledge_base.store.drop_graph(str(row["event"]))
    return len(rows)


#: Seconds of quiet after which a stream sends a comment line.
_HEARTBEAT = 2.0


class StreamSlots:
    """The event streams one process holds open, at most ``sse_max_clients`` (a
    ``component`` of the knowledge base), so streams never take every server thread."""

    def __init__(self, knowledge_base: KnowledgeBase) -> None:
        self._slots = threading.BoundedSemaphore(knowledge_base.settings.sse_max_clients)

    def acquire(self) -> bool:
        return self._slots.acquire(blocking=False)

    def release(self) -> None:
        self._slots.release()


def event_stream(knowledge_base: KnowledgeBase, after: str | None, environment: str | None) -> Iterator[str]:
    """Server-Sent Events text: every event after id ``after`` (from now on when
    ``None``), then each new one as it is stored, polled every ``event_poll_interval``
    seconds; a comment every 2 s keeps proxies from closing the stream (and finds a
    client that left, whose slot then comes back), which ends after
    ``sse_max_seconds`` (a client reconnects with ``Last-Event-ID``). Holds a stream slot
    (:class:`StreamSlots`) until it ends or is closed.

    Raises
    ------
    ServiceBusy
        Every stream slot is taken (when the first chunk is asked for).
    """
    slots = knowledge_base.component(StreamSlots)
    if not slots.acquire():
        raise ServiceBusy(f"{knowledge_base.settings.sse_max_clients} event streams are open, "
                          "the most this server holds (setting ROBOEARTH_SSE_MAX_CLIENTS); "
                          "retry later", code="too_many_streams", retry_after=2.0)
    stream = _stream(knowledge_base, slots, after, environment)
    return _Started(stream, next(stream))


class _Started:
    """A started stream: closing it always runs its ``finally`` (an unstarted generator's
    ``close`` would not, and its slot would never come back)."""

    def __init__(self, stream: Iterator[str], first: str) -> None:
        self._stream, self._first = stream, first

    def __iter__(self) -> Iterator[str]:
        if self._first is not None:
            first, self._first = self._first, None
            yield first
        yield from self._stream

    def close(self) -> None:
        self._stream.close()


def _stream(knowledge_base: KnowledgeBase, slots: StreamSlots, after: str | None,
            environment: str | None) -> Iterator[str]:
    settings = knowledge_base.settings
    try:
        last = latest_event_id(knowledge_base, environment) if after is None else after
        yield f"retry: 1000\n: events after {last or 'the first'}\n\n"
        started = quiet_since = time.monotonic()
        while time.monotonic() - started < settings.sse_max_seconds:
            batch = events_after(knowledge_base, last, environment)
            for event in batch:
                last = event["id"]
                yield f"id: {event['id']}\nevent: {event['type']}\ndata: {event['data']}\n\n"
            if batch:
                quiet_since = time.monotonic()
                continue
            if time.monotonic() - quiet_since > _HEARTBEAT:
                quiet_since = time.monotonic()
                yield ": still here\n\n"
            time.sleep(settings.event_poll_interval)
    finally:
        slots.release()
