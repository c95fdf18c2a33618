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
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from kb.errors import RoboEarthError, ServiceBusy

#: Who is asking, for the per-client share of the places: the server sets it for each
#: request (``token:NAME`` or ``address:IP``); callers outside a request share one name.
QUERY_CLIENT: ContextVar[str] = ContextVar("query_client", default="local")

#: Seconds a refused client is told to wait: a place is usually free again within
#: milliseconds (short queries); under a runaway load, asking again costs one cheap refusal.
RETRY_AFTER = 1


class _Waiter:
    """One query in the queue: a thread's (``loop`` None) or a coroutine's."""

    __slots__ = ("client", "future", "granted", "loop", "thread")

    def __init__(self, client: str, loop: asyncio.AbstractEventLoop | None) -> None:
        self.client = client
        self.granted = False  #: a place was handed to it (it holds it from then on)
        self.loop = loop
        self.future = loop.create_future() if loop is not None else None
        self.thread = threading.get_ident()  #: the thread it waits on (its loop's)


class Admission:
    """At most ``size`` public queries at once, ``queue_size`` more waiting (thread-safe).

    A place that is given back is handed to the first query in the queue whose client is
    under its share, and only that query is woken: on its own event loop directly when
    the place is given back on that loop's thread (no wake-up through the loop's pipe),
    else through ``call_soon_threadsafe``; a thread through the gate's condition.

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
        # Held as the plain lock where no thread waits on the condition (the coroutines'
        # path): a C call, not the condition's Python-level __enter__ and __exit__.
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._closed = False
        self._waiting: deque[_Waiter] = deque()  # first come first
        self._held: dict[str, int] = {}  # client -> places it holds (only clients holding any)
        self._taken = 0  # places held, by every client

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

    def admitted_async(self, client: str | None = None) -> _AsyncPlace:
        """:meth:`admitted` for a coroutine (``async with``): it waits for its place
        without holding a thread (or the event loop), in the same queue as the threads."""
        return _AsyncPlace(self, QUERY_CLIENT.get() if client is None else client)

    def close(self) -> None:
        """Refuse every query from now on; those waiting are refused at once."""
        with self._changed:
            self._closed = True
            waiting, self._waiting = self._waiting, deque()
            for waiter in waiting:
                self._wake(waiter)
            self._changed.notify_all()

    def _admit(self, client: str) -> None:
        with self._changed:
            waiter = self._take_or_queue(client, None)
            if waiter is None:
                return
            try:
                while not waiter.granted:
                    self._check_open()
                    self._changed.wait()
            except BaseException:
                self._give_up(waiter)
                raise

    async def _admit_async(self, client: str) -> None:
        # The lock is held for microseconds by anyone: no need to leave the loop for it.
        with self._lock:
            waiter = self._take_or_queue(client, asyncio.get_running_loop())
        if waiter is None:
            return
        try:
            await waiter.future
            if not waiter.granted:  # woken by close()
                self._check_open()
        except BaseException:  # its caller went away (cancelled), or the gate closed
            with self._lock:
                self._give_up(waiter)
            raise

    # -- the gate's state (every method below runs with self._changed held) --------------

    def _take_or_queue(self, client: str, loop: asyncio.AbstractEventLoop | None) -> _Waiter | None:
        """Take a place for ``client`` (``None``), or queue a waiter for one.

        Raises
        ------
        ServiceBusy
            The queue, or this client's share of it, is full.
        """
        self._check_open()
        if (self._taken < self.size and self._held.get(client, 0) < self.places_per_client
                and (not self._waiting or self._first_eligible() is None)):
            self._hold(client)
            return None
        mine = sum(1 for waiter in self._waiting if waiter.client == client)
        if len(self._waiting) >= self.queue_size or mine >= self.waiting_per_client:
            raise ServiceBusy(
                f"all {self.size} {self._what} are busy and "
                + (f"the queue's {self.queue_size} places are taken"
                   if len(self._waiting) >= self.queue_size else
                   f"this client holds its {self.waiting_per_client} places in the queue")
                + "; try again later (settings ROBOEARTH_QUERY_QUEUE, ROBOEARTH_QUERY_CLIENT_SHARE)",
                code="query_queue_full", retry_after=RETRY_AFTER)
        waiter = _Waiter(client, loop)
        self._waiting.append(waiter)
        return waiter

    def _give_up(self, waiter: _Waiter) -> None:
        """A waiter leaves without its query: its place, if it was handed one, goes on."""
        if waiter.granted:
            self._put_back(waiter.client)
        elif waiter in self._waiting:
            self._waiting.remove(waiter)

    def _release(self, client: str) -> None:
        with self._lock:
            self._put_back(client)

    def _put_back(self, client: str) -> None:
        self._unhold(client)
        self._hand_on()

    def _hold(self, client: str) -> None:
        self._held[client] = self._held.get(client, 0) + 1
        self._taken += 1

    def _unhold(self, client: str) -> None:
        left = self._held[client] - 1
        if left:
            self._held[client] = left
        else:
            del self._held[client]
        self._taken -= 1

    def _hand_on(self) -> None:
        """Hand the free places to the first waiters under their client's share."""
        threads = False
        while self._waiting and self._taken < self.size:
            waiter = self._first_eligible()
            if waiter is None:
                break
            self._waiting.remove(waiter)
            self._hold(waiter.client)
            waiter.granted = True  # before the wake-up: a coroutine on another thread may run at once
            if waiter.loop is None:
                threads = True
            elif not self._wake(waiter):  # its loop is closed: its coroutine is gone
                waiter.granted = False
                self._unhold(waiter.client)
        if threads:
            self._changed.notify_all()

    def _first_eligible(self) -> _Waiter | None:
        """The first waiter whose client holds less than its share (others are passed over)."""
        for waiter in self._waiting:
            if self._held.get(waiter.client, 0) < self.places_per_client:
                return waiter
        return None

    @staticmethod
    def _wake(waiter: _Waiter) -> bool:
        """Wake a coroutine's waiter (a thread's wakes on the condition); False if its loop
        is closed."""
        if waiter.loop is None:
            return True
        try:
            if waiter.thread == threading.get_ident():  # on its loop: no wake-up through its pipe
                _settle(waiter.future)
            else:
                waiter.loop.call_soon_threadsafe(_settle, waiter.future)
        except RuntimeError:
            return False
        return True

    def _check_open(self) -> None:
        if self._closed:
            raise RoboEarthError("the knowledge base is closed", code="closed")


class _AsyncPlace:
    """``async with admission.admitted_async(client)``: one place while the block runs."""

    __slots__ = ("_admission", "_client")

    def __init__(self, admission: Admission, client: str) -> None:
        self._admission, self._client = admission, client

    async def __aenter__(self) -> None:
        await self._admission._admit_async(self._client)

    async def __aexit__(self, *exc_info) -> None:
        self._admission._release(self._client)


def _settle(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


__all__ = ["QUERY_CLIENT", "RETRY_AFTER", "Admission"]
