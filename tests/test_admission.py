"""The gate of public queries (kb.sparql.admission) on its own: who gets a place that is
given back, and that a waiter who leaves never takes a place with it.

The HTTP-level behaviour (refusals with Retry-After, runaways, the remote store through
the same gate) is in test_sparql_limits.py.
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from kb.errors import RoboEarthError, ServiceBusy
from kb.sparql.admission import Admission


async def _settled() -> None:
    """Let every ready callback and task of the loop run."""
    for _ in range(5):
        await asyncio.sleep(0)


def _waiting_for(admission: Admission, client: str, order: list[str], name: str,
                 release: asyncio.Event) -> asyncio.Task:
    async def run() -> None:
        async with admission.admitted_async(client):
            order.append(name)
            await release.wait()
    return asyncio.ensure_future(run())


def test_a_place_given_back_goes_to_the_first_in_the_queue_and_wakes_only_it():
    async def scenario():
        admission = Admission(1, queue_size=3)
        order: list[str] = []
        releases = {name: asyncio.Event() for name in "abcd"}
        tasks = {name: _waiting_for(admission, "x", order, name, releases[name]) for name in "abcd"}
        await _settled()
        assert order == ["a"]
        releases["a"].set()
        await _settled()
        # b holds the place; c and d are still waiting, untouched.
        assert order == ["a", "b"]
        assert not tasks["c"].done() and not tasks["d"].done()
        releases["b"].set()
        releases["c"].set()
        releases["d"].set()
        await asyncio.gather(*tasks.values())
        assert order == ["a", "b", "c", "d"]

    asyncio.run(scenario())


def test_a_client_at_its_share_is_passed_over_until_its_own_query_ends():
    async def scenario():
        # Two places, a client's share one place: a's second query waits for a's first,
        # even when b's query (queued after it) finds the other place free.
        admission = Admission(2, queue_size=4, client_share=0.5)
        order: list[str] = []
        releases = {name: asyncio.Event() for name in ("a1", "b1", "a2", "b2")}
        a1 = _waiting_for(admission, "a", order, "a1", releases["a1"])
        b1 = _waiting_for(admission, "b", order, "b1", releases["b1"])
        await _settled()
        a2 = _waiting_for(admission, "a", order, "a2", releases["a2"])
        b2 = _waiting_for(admission, "b", order, "b2", releases["b2"])
        await _settled()
        assert order == ["a1", "b1"]
        releases["b1"].set()  # b's place is free: a2 is first in the queue but a is at its share
        await _settled()
        assert order == ["a1", "b1", "b2"]
        releases["a1"].set()
        await _settled()
        assert order == ["a1", "b1", "b2", "a2"]
        for release in releases.values():
            release.set()
        await asyncio.gather(a1, b1, a2, b2)

    asyncio.run(scenario())


def test_a_waiter_cancelled_after_it_was_handed_the_place_gives_it_on():
    async def scenario():
        admission = Admission(1, queue_size=2)
        order: list[str] = []
        releases = {name: asyncio.Event() for name in "abc"}
        a = _waiting_for(admission, "x", order, "a", releases["a"])
        await _settled()
        b = _waiting_for(admission, "x", order, "b", releases["b"])
        c = _waiting_for(admission, "x", order, "c", releases["c"])
        await _settled()
        # a gives its place back: b is handed it, but b's caller goes away before b runs.
        releases["a"].set()
        await asyncio.sleep(0)
        b.cancel()
        await _settled()
        assert b.cancelled()
        assert order == ["a", "c"]  # c got the place b was handed
        releases["c"].set()
        await asyncio.gather(a, c)
        # Nothing is held: two queries in a row take the one place.
        for _ in range(2):
            async with admission.admitted_async("x"):
                pass

    asyncio.run(scenario())


def test_a_queue_of_threads_and_coroutines_is_served_first_come_first():
    admission = Admission(1, queue_size=3)
    order: list[str] = []
    held = threading.Event()
    release = threading.Event()

    def holder() -> None:
        with admission.admitted("x"):
            held.set()
            release.wait(10)
            order.append("holder")

    def thread_query(name: str) -> threading.Thread:
        def run() -> None:
            with admission.admitted("x"):
                order.append(name)
        thread = threading.Thread(target=run)
        thread.start()
        return thread

    first = threading.Thread(target=holder)
    first.start()
    assert held.wait(10)

    async def scenario():
        loop = asyncio.get_running_loop()
        threads = [await loop.run_in_executor(None, thread_query, "thread 1")]
        await asyncio.sleep(0.1)

        async def coroutine_query() -> None:
            async with admission.admitted_async("x"):
                order.append("coroutine")

        coroutine = asyncio.ensure_future(coroutine_query())
        await asyncio.sleep(0.1)
        threads.append(await loop.run_in_executor(None, thread_query, "thread 2"))
        await asyncio.sleep(0.1)
        with pytest.raises(ServiceBusy):
            async with admission.admitted_async("y"):
                pass
        release.set()  # given back on another thread: the coroutine is woken through its loop
        await asyncio.wait_for(coroutine, 10)
        for thread in threads:
            await loop.run_in_executor(None, thread.join, 10)

    asyncio.run(scenario())
    first.join(10)
    assert order == ["holder", "thread 1", "coroutine", "thread 2"]


def test_on_its_own_loop_a_place_is_handed_on_without_a_wake_up_through_the_loops_pipe():
    # Every call_soon_threadsafe writes to the loop's self-pipe: under load that was most of
    # the gate's cost, when each given-back place woke every waiter that way.
    class CountingLoop(asyncio.SelectorEventLoop):
        threadsafe_calls = 0

        def call_soon_threadsafe(self, *args, **kwargs):
            CountingLoop.threadsafe_calls += 1
            return super().call_soon_threadsafe(*args, **kwargs)

    async def scenario():
        admission = Admission(1, queue_size=8)
        order: list[str] = []
        releases = {name: asyncio.Event() for name in "abcdefgh"}
        tasks = [_waiting_for(admission, "x", order, name, release) for name, release in releases.items()]
        await _settled()
        for release in releases.values():
            release.set()
        await asyncio.gather(*tasks)
        assert order == list("abcdefgh")

    loop = CountingLoop()
    try:
        loop.run_until_complete(scenario())
    finally:
        loop.close()
    assert CountingLoop.threadsafe_calls == 0


def test_closing_refuses_the_waiting_threads_and_coroutines_at_once():
    admission = Admission(1, queue_size=2)
    outcomes: dict[str, object] = {}

    def thread_query() -> None:
        try:
            with admission.admitted("x"):
                outcomes["thread"] = "admitted"
        except RoboEarthError as error:
            outcomes["thread"] = error.code

    async def scenario():
        async with admission.admitted_async("x"):
            thread = threading.Thread(target=thread_query)
            thread.start()

            async def coroutine_query() -> None:
                async with admission.admitted_async("x"):
                    pass

            waiting = asyncio.ensure_future(coroutine_query())
            await asyncio.sleep(0.1)
            started = time.monotonic()
            admission.close()
            with pytest.raises(RoboEarthError) as refused:
                await waiting
            assert refused.value.code == "closed"
            thread.join(10)
            assert time.monotonic() - started < 5
        with pytest.raises(RoboEarthError) as refused:
            async with admission.admitted_async("x"):
                pass
        assert refused.value.code == "closed"

    asyncio.run(scenario())
    assert outcomes["thread"] == "closed"
