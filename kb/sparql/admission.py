"""Admission of public SPARQL queries: a bounded queue and a share per client.

One gate for every store: on the on-disk store a place is one of the query workers
(:mod:`kb.sparql.workers`), on a store on a SPARQL server it is one of the queries the
service sends the engine at once. A query takes a place if one is free, else waits in a
queue of at most ``queue_size`` places and is refused at once (:class:`kb.errors.ServiceBusy`,
503 with ``Retry-After``) when that is full. One client (the server names it by token or
address, see :data:`QUERY_CLIENT`) holds at most ``client_share`` of the places and of the
queue's places; past its share its queries wait for its own to end while other clients'
go first. The time limit starts when the query takes its place, not while it waits
(the caller starts its clock inside :meth:`Admission.admitted`).

Threads wait with :meth:`Admission.admitted`, coroutines of the server's event loop with
:meth:`Admission.admitted_async` (the /sparql requests of ``server.asgi``); both take
places from, and queue in, the same gate.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections import Counter, deque
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from contextvars import ContextVar

from kb.errors import RoboEarthError, ServiceBusy

#: Who is asking, for the per-client share of the places: the server sets it for each
#: request (``token:NAME`` or ``address:IP``); callers outside a request share one name.
QUERY_CLIENT: ContextVar[str] = ContextVar("query_client", default="local")

#: Seconds a refused client is told to wait: a place is usually free again within
#: milliseconds (short queries); under a runaway load, asking again costs one cheap refusal.
RETRY_AFTER = 1


class Admission:
    """At most ``size`` public queries at once, ``queue_size`` more waiting (thread-safe).

    Parameters
    ----------
    size:
        Places: queries answered at once (query workers, or queries sent to the engine).
    queue_size:
        Most queries waiting for a place; one more is refused at once.
    client_share:
        Fraction (0, 1] of the places, and of the queue's places, one client may hold.
    what:
        What a place is, for the refusal's message (``query workers``).
    """

    def __init__(self, size: int, *, queue_size: int = 0, client_share: float = 1.0,
                 what: str = "query places") -> None:
        if size < 1:
            raise ValueError(f"admission needs at least one place, got {size}")
        if not 0 < client_share <= 1:
            raise ValueError(f"a client's share of the places is in (0, 1], got {client_share}")
        self.size = size
        self.queue_size = queue_size
        self.places_per_client = max(1, math.floor(client_share * size))
        self.waiting_per_client = max(1, math.floor(client_share * queue_size)) if queue_size else 0
        self._what = what
        self._changed = threading.Condition()
        self._closed = False
        self._waiting: deque[tuple[object, str]] = deque()  # (ticket, client), first come first
        self._held: Counter[str] = Counter()  # client -> places it holds
        # Waiting coroutines, woken through their own event loop (ticket -> (loop, event)).
        self._async_waiters: dict[object, tuple[asyncio.AbstractEventLoop, asyncio.Event]] = {}

    @contextmanager
    def admitted(self, client: str | None = None) -> Iterator[None]:
        """Hold one place for ``client`` (:data:`QUERY_CLIENT` if omitted) while the
        ``with`` block runs, waiting in the queue for it first.

        Raises
        ------
        ServiceBusy
            Every place is taken and the queue (or this client's share of it) is full.
        RoboEarthError
            ``closed``: the gate was closed before or while the query waited.
        """
        client = QUERY_CLIENT.get() if client is None else client
        self._admit(client)
        try:
            yield
        finally:
            self._release(client)

    @asynccontextmanager
    async def admitted_async(self, client: str | None = None) -> AsyncIterator[None]:
        """:meth:`admitted` for a coroutine: it waits for its place without holding a
        thread (or the event loop), in the same queue as the threads."""
        client = QUERY_CLIENT.get() if client is None else client
        await self._admit_async(client)
        try:
            yield
        finally:
            self._release(client)

    def close(self) -> None:
        """Refuse every query from now on; those waiting are refused at once."""
        with self._changed:
            self._closed = True
            self._notify()

    def _admit(self, client: str) -> None:
        ticket = object()
        with self._changed:
            if self._take_or_queue(ticket, client):
                return
            try:
                while True:
                    self._changed.wait()
                    if self._may_leave_queue(ticket, client):
                        return
            finally:
                self._leave_queue(ticket)

    async def _admit_async(self, client: str) -> None:
        ticket = object()
        with self._changed:  # held for microseconds by anyone: no need to leave the loop
            if self._take_or_queue(ticket, client):
                return
            woken = asyncio.Event()
            self._async_waiters[ticket] = (asyncio.get_running_loop(), woken)
        try:
            while True:
                await woken.wait()
                woken.clear()
                with self._changed:
                    if self._may_leave_queue(ticket, client):
                        return
        finally:
            with self._changed:
                del self._async_waiters[ticket]
                self._leave_queue(ticket)

    # -- the gate's state (every method below runs with self._changed held) --------------

    def _take_or_queue(self, ticket: object, client: str) -> bool:
        """Take a place for ``client`` (True), or queue ``ticket`` for one (False).

        Raises
        ------
        ServiceBusy
            The queue, or this client's share of it, is full.
        """
        self._check_open()
        if self._may_take(client, ahead_of=len(self._waiting)):
            self._held[client] += 1
            return True
        mine = sum(1 for _, waiting in self._waiting if waiting == client)
        if len(self._waiting) >= self.queue_size or mine >= self.waiting_per_client:
            raise ServiceBusy(
                f"all {self.size} {self._what} are busy and "
                + (f"the queue's {self.queue_size} places are taken"
                   if len(self._waiting) >= self.queue_size else
                   f"this client holds its {self.waiting_per_client} places in the queue")
                + "; try again later (settings ROBOEARTH_QUERY_QUEUE, ROBOEARTH_QUERY_CLIENT_SHARE)",
                code="query_queue_full", retry_after=RETRY_AFTER)
        self._waiting.append((ticket, client))
        return False

    def _may_leave_queue(self, ticket: object, client: str) -> bool:
        """After a wake-up: take a place for the queued ``ticket`` if it is its turn."""
        self._check_open()
        position = next(index for index, (waiting, _) in enumerate(self._waiting) if waiting is ticket)
        if self._may_take(client, ahead_of=position):
            self._held[client] += 1
            return True
        return False

    def _leave_queue(self, ticket: object) -> None:
        self._waiting = deque(entry for entry in self._waiting if entry[0] is not ticket)
        self._notify()

    def _release(self, client: str) -> None:
        with self._changed:
            self._held[client] -= 1
            if not self._held[client]:
                del self._held[client]
            if self._waiting:
                self._notify()

    def _notify(self) -> None:
        """Wake every waiting thread and coroutine to look at its turn."""
        self._changed.notify_all()
        for loop, woken in self._async_waiters.values():
            try:
                loop.call_soon_threadsafe(woken.set)
            except RuntimeError:  # that loop is closed: its coroutine is gone with it
                pass

    def _may_take(self, client: str, *, ahead_of: int) -> bool:
        """Whether ``client`` may take a place now, no eligible query of the first
        ``ahead_of`` waiting ones being before it (one whose client is at its share is
        passed over)."""
        if sum(self._held.values()) >= self.size:
            return False
        if self._held[client] >= self.places_per_client:
            return False
        return not any(self._held[waiting] < self.places_per_client
                       for _, waiting in list(self._waiting)[:ahead_of])

    def _check_open(self) -> None:
        if self._closed:
            raise RoboEarthError("the knowledge base is closed", code="closed")


__all__ = ["QUERY_CLIENT", "RETRY_AFTER", "Admission"]
