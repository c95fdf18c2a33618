"""Runaway queries are really stopped, and the server stays responsive while they run.

Against uvicorn serving server.asgi with one process (how README says production runs), over
200,000 stored triples, with a 2 s time limit: the issue's example aggregate (about 40 s
uncut here) is answered with an error within the limit + 1 s; meanwhile a short query
(from another client), a map download and /healthz answer within 100 ms; afterwards the
server's memory is back near where it was, and the worker that ran the query is gone.
Admission: with every worker busy, queries wait in the bounded queue without losing their
own time, a client past its share and a full queue are refused at once with Retry-After.
Each loopback address (127.0.0.0/8) is another client.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from rdflib import Literal, URIRef

import kb
from kb.errors import QueryTimeout, QueryTooLarge, RoboEarthError, ServiceBusy
from kb.knowledge import KnowledgeBase
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo
from kb.service.requests import MapRequest, map_service
from kb.settings import Settings
from kb.sparql.results import negotiate
from kb.sparql.workers import QueryJob, QueryWorkerPool
from tests.live_server import (alive, query_workers, rss_mib, running_server,
                               wait_until_settled)

TIME_LIMIT = 2.0
RUNAWAY = "SELECT (COUNT(*) AS ?c) WHERE { ?a ?p ?o . ?b ?p ?o }"
SHORT = ("SELECT ?map WHERE { GRAPH <http://localhost:5000/kb/maps/bulk-0007> "
         "{ ?map ?p 3 } } LIMIT 3")
# A cross product of five 100-value tables: 10^10 rows to count, no data needed.
_HUNDRED = " ".join(str(n) for n in range(100))
ENDLESS = ("SELECT (COUNT(*) AS ?c) WHERE { "
           + " ".join(f"VALUES ?{v} {{ {_HUNDRED} }}" for v in "vwxyz") + " }")


def _seed_200k(knowledge_base: KnowledgeBase) -> None:
    # 200 map graphs of 1,000 triples; 5 predicates x 20 objects, so every (p, o) pair is
    # shared by 2,000 triples and the runaway join has 4 * 10^8 rows to count.
    predicates = [URIRef(f"http://www.roboearth.org/kb/mapservice#cell{n}") for n in range(5)]
    objects = [Literal(n) for n in range(20)]
    for number in range(200):
        graph = knowledge_base.iri("maps", f"bulk-{number:04d}")
        knowledge_base.store.add_to_graph(graph, [
            (URIRef(f"{graph}#c{n}"), predicates[n % 5], objects[(n // 5) % 20]) for n in range(1000)])


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("limits")
    knowledge_base = KnowledgeBase(Settings.load({"data": str(root / "data")}, environ={}))
    try:
        _seed_200k(knowledge_base)
        seed_demo(knowledge_base)
        answer = map_service(knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
    finally:
        knowledge_base.close()
    environment = {"ROBOEARTH_QUERY_TIME_LIMIT": str(TIME_LIMIT), "ROBOEARTH_QUERY_WORKERS": "2",
                   "ROBOEARTH_QUERY_QUEUE": "2"}
    with running_server(root / "data", root / "server.log", environment=environment,
                        production=True) as live:
        live.map_download = next(entry["links"]["pgm"] for entry in answer["maps"]
                                 if entry["kind"] == "localization")
        yield live


def _get(url: str, timeout: float = 30.0, client: str = "127.0.0.1") -> tuple[int, bytes, float]:
    """Status, body and seconds of a GET sent from the loopback address ``client``: the
    whole of 127.0.0.0/8 reaches the server, so each address is another client."""
    return _get_with_headers(url, timeout, client)[:3]


def _get_with_headers(url: str, timeout: float = 30.0, client: str = "127.0.0.1"):
    parts = urllib.parse.urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=timeout,
                                            source_address=(client, 0))
    started = time.monotonic()
    try:
        connection.request("GET", parts.path + ("?" + parts.query if parts.query else ""))
        response = connection.getresponse()
        body = response.read()
        return response.status, body, time.monotonic() - started, response.headers
    finally:
        connection.close()


def _query_url(server, text: str) -> str:
    return f"{server.url}/sparql?query={urllib.parse.quote(text)}"


def _query_workers(server) -> list[int]:
    return query_workers(server.pid)


def _warm(server) -> None:
    """Start the pool and let both workers finish importing (a cold one takes ~0.3 s), and
    the server its background loading (numba's map kernels)."""
    status, body, _ = _get(_query_url(server, "SELECT (COUNT(*) AS ?c) WHERE { ?s ?p ?o }"))
    assert status == 200 and int(json.loads(body)["results"]["bindings"][0]["c"]["value"]) > 200_000
    deadline = time.monotonic() + 10
    while len(_query_workers(server)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    wait_until_settled(server.pid)
    for _ in range(4):
        assert _get(_query_url(server, SHORT))[0] == 200


def test_a_runaway_aggregate_is_stopped_and_the_server_stays_responsive(server):
    _warm(server)
    app = server.pid  # uvicorn's one process holds the knowledge base
    workers_before = _query_workers(server)
    app_memory_before = rss_mib(app)
    workers_memory_before = sum(rss_mib(pid) for pid in workers_before)

    outcome = {}

    def run_away():  # from another client than the short requests (whose share it would take)
        outcome["status"], outcome["body"], outcome["elapsed"] = _get(_query_url(server, RUNAWAY),
                                                                      client="127.0.0.2")

    runaway = threading.Thread(target=run_away)
    runaway.start()
    time.sleep(0.5)  # it is computing in a worker now
    latencies = []
    while len(latencies) < 24:
        for url in (_query_url(server, SHORT), server.url + server.map_download, f"{server.url}/healthz"):
            status, _, elapsed = _get(url)
            assert status == 200
            latencies.append(elapsed)
        time.sleep(0.05)
    assert runaway.is_alive(), "the runaway query finished before the other requests were measured"
    runaway.join(timeout=30)

    assert outcome["status"] == 503
    assert json.loads(outcome["body"])["error"]["code"] == "query_timeout"
    assert outcome["elapsed"] <= TIME_LIMIT + 1.0
    assert max(latencies) < 0.1, latencies

    # The worker that ran it was killed and replaced; memory is back.
    time.sleep(1.5)
    workers_after = _query_workers(server)
    assert len(workers_after) == 2
    killed = set(workers_before) - set(workers_after)
    assert len(killed) == 1 and not any(alive(pid) for pid in killed)
    assert rss_mib(app) < app_memory_before + 20
    assert sum(rss_mib(pid) for pid in workers_after) < workers_memory_before + 30
    # And the endpoint answers the next query normally.
    assert _get(_query_url(server, SHORT))[0] == 200


def test_admission_a_bounded_queue_a_share_per_client_and_no_time_lost_waiting(server):
    # Two workers, two places in the queue, a client's share one worker and one place.
    _warm(server)
    outcomes: dict[str, tuple] = {}

    finished: dict[str, float] = {}

    def send(name: str, text: str, client: str) -> threading.Thread:
        def run():
            outcomes[name] = _get_with_headers(_query_url(server, text), client=client)
            finished[name] = time.monotonic()
        thread = threading.Thread(target=run)
        thread.start()
        time.sleep(0.3)  # in this order
        return thread

    sent = [send("a: runaway", ENDLESS, "127.0.0.2"),   # takes a worker (a's share)
            send("b: runaway", ENDLESS, "127.0.0.3"),   # takes the other worker
            send("a: short", SHORT, "127.0.0.2")]       # waits: a holds its share
    # Refused at once: a's one place is taken; then c takes the last place and d finds none.
    refused_a = _get_with_headers(_query_url(server, SHORT), client="127.0.0.2")
    sent.append(send("c: short", SHORT, "127.0.0.4"))
    refused_d = _get_with_headers(_query_url(server, SHORT), client="127.0.0.5")
    assert sent[0].is_alive() and sent[1].is_alive(), "the runaways ended before the refusals"
    for status, body, _, headers in (refused_a, refused_d):
        assert status == 503 and json.loads(body)["error"]["code"] == "query_queue_full"
        assert int(headers["Retry-After"]) >= 1
    # Short requests do not wait for a worker at all.
    assert _get(f"{server.url}/healthz")[0] == 200
    assert _get(server.url + server.map_download)[0] == 200
    for thread in sent:
        thread.join(timeout=60)

    assert outcomes["a: runaway"][0] == outcomes["b: runaway"][0] == 503
    assert json.loads(outcomes["a: runaway"][1])["error"]["code"] == "query_timeout"
    # The queued ones waited until a runaway was stopped at its limit (most of their own
    # limit: they were sent 0.6 and 0.9 s after it) and were answered all the same. That
    # a wait past a query's whole limit is not counted is shown on the remote store below,
    # through the same gate, where the short ones wait for two runaways in turn.
    first_stopped = min(finished["a: runaway"], finished["b: runaway"])
    for name in ("a: short", "c: short"):
        assert outcomes[name][0] == 200, (name, outcomes[name][1])
        assert finished[name] >= first_stopped


@pytest.fixture(scope="module")
def remote_server(tmp_path_factory, engine_servers):
    """The service on Oxigraph server: one place for queries sent to the engine, three in
    the queue, a client's share one place in it."""
    from kb.store.sparql_http import SparqlHttpStore
    from tests import engines

    engine = engine_servers("oxigraph-server")
    store = SparqlHttpStore(engine.query_url, engine.update_url)
    engines.clear(store)
    store.close()
    root = tmp_path_factory.mktemp("remote-limits")
    environment = {"ROBOEARTH_STORE": engine.query_url, "ROBOEARTH_STORE_UPDATE": engine.update_url,
                   "ROBOEARTH_QUERY_TIME_LIMIT": str(TIME_LIMIT), "ROBOEARTH_QUERY_WORKERS": "1",
                   "ROBOEARTH_QUERY_QUEUE": "3"}
    with running_server(root / "data", root / "server.log", environment=environment,
                        production=True) as live:
        yield live


def test_admission_of_queries_to_a_remote_store_is_the_same_gate(remote_server):
    server = remote_server
    assert _get(_query_url(server, SHORT))[0] == 200
    outcomes: dict[str, tuple] = {}

    def send(name: str, text: str, client: str) -> threading.Thread:
        def run():
            outcomes[name] = _get_with_headers(_query_url(server, text), client=client)
        thread = threading.Thread(target=run)
        thread.start()
        time.sleep(0.3)  # in this order
        return thread

    sent = [send("a: runaway", ENDLESS, "127.0.0.2"),   # takes the one place
            send("b: runaway", ENDLESS, "127.0.0.3"),   # waits (first in the queue)
            send("c: short", SHORT, "127.0.0.4")]       # waits behind both runaways
    # Refused at once: c holds its one place in the queue; then d takes the last place
    # and e finds none.
    refused_c = _get_with_headers(_query_url(server, SHORT), client="127.0.0.4")
    sent.append(send("d: short", SHORT, "127.0.0.5"))
    refused_e = _get_with_headers(_query_url(server, SHORT), client="127.0.0.6")
    assert sent[0].is_alive() and sent[1].is_alive(), "the runaways ended before the refusals"
    for status, body, _, headers in (refused_c, refused_e):
        assert status == 503 and json.loads(body)["error"]["code"] == "query_queue_full"
        assert int(headers["Retry-After"]) >= 1
    assert "this client holds" in json.loads(refused_c[1])["error"]["message"]
    assert "places are taken" in json.loads(refused_e[1])["error"]["message"]
    assert _get(f"{server.url}/healthz")[0] == 200  # a short request waits for no place
    for thread in sent:
        thread.join(timeout=60)

    # Each runaway had its whole time limit once it was sent to the engine (the second
    # waited for the first) and was stopped at it.
    for name in ("a: runaway", "b: runaway"):
        status, body, elapsed, _ = outcomes[name]
        assert status == 503 and json.loads(body)["error"]["code"] == "query_timeout", (name, body)
    assert outcomes["b: runaway"][2] > 1.5 * TIME_LIMIT
    # The short ones waited for both (past their own limit) and were answered all the same.
    for name in ("c: short", "d: short"):
        status, _, elapsed, _ = outcomes[name]
        assert status == 200, (name, outcomes[name][1])
        assert elapsed > TIME_LIMIT


# -- the pool itself, without HTTP ------------------------------------------------------

def test_the_pool_kills_a_runaway_replaces_it_and_closes_cleanly(tmp_path):
    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 1.0, "query_workers": 1}, environ={}))
    try:
        assert knowledge_base.public_answer("ASK {}").body == b'{"head":{},"boolean":true}'
        pool = knowledge_base._worker_pool()
        (first,) = pool.worker_pids()
        started = time.monotonic()
        with pytest.raises(QueryTimeout) as raised:
            knowledge_base.public_answer(ENDLESS)
        assert raised.value.code == "query_timeout"
        assert time.monotonic() - started < 1.0 + 1.0
        (second,) = pool.worker_pids()
        assert second != first and not alive(first) and pool.killed == 1
        assert knowledge_base.public_answer("ASK {}").media_type == "application/sparql-results+json"
    finally:
        knowledge_base.close()
    assert not alive(second)


def test_a_worker_runs_the_servers_own_code_from_any_working_directory(tmp_path, monkeypatch):
    """A worker is ``python -m kb.sparql.workers`` run from the folder that holds the
    server's ``kb`` package, so a source tree needs no PYTHONPATH (the tests set one)."""
    monkeypatch.delenv("PYTHONPATH", raising=False)
    monkeypatch.chdir(tmp_path)
    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path / "data"), "query_workers": 1},
                                                 environ={}))
    try:
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")
        (worker,) = knowledge_base._worker_pool().worker_pids()
        assert Path(f"/proc/{worker}/cwd").resolve() == Path(kb.__file__).resolve().parent.parent
    finally:
        knowledge_base.close()


def test_the_in_memory_store_answers_in_thread(knowledge_base):
    assert knowledge_base._worker_pool() is None
    assert knowledge_base.public_answer("ASK {}", accept="text/csv").body == b"true"


def test_a_pool_refuses_work_after_close(tmp_path):
    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path / "data")}, environ={}))
    pool = QueryWorkerPool(knowledge_base.store.path, 1)
    job = QueryJob("ASK {}", negotiate(None), 10, 5.0, None, None, knowledge_base.store.generation_for_readers())
    try:
        assert pool.answer(job).body.endswith(b"true}")
    finally:
        pool.close()
        knowledge_base.close()
    with pytest.raises(RoboEarthError) as raised:
        pool.answer(job)
    assert raised.value.code == "closed"


def test_answers_larger_than_the_pipe_arrive_whole_in_threads_and_on_event_loops(tmp_path):
    """A pipe holds 64 KiB: a worker's reply past that arrives in pieces, read as they
    come whether a thread or a loop waits (uvloop, like libuv, leaves the pipe
    non-blocking once it has watched it; a blocking read then found nothing mid-reply
    and took the worker for dead)."""
    import asyncio

    import uvloop

    rows = 20_000  # some 2 MB of JSON
    query = "SELECT ?i WHERE { VALUES ?i { " + " ".join(map(str, range(rows))) + " } }"
    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_workers": 1, "query_row_limit": rows}, environ={}))

    def rows_in(answer) -> int:
        return len(json.loads(answer.body)["results"]["bindings"])

    try:
        assert rows_in(knowledge_base.public_answer(query)) == rows
        for run in (asyncio.run, uvloop.run):
            assert rows_in(run(knowledge_base.public_answer_async(query))) == rows
            assert rows_in(knowledge_base.public_answer(query)) == rows  # the same worker, in a thread
        assert knowledge_base._worker_pool().killed == 0
    finally:
        knowledge_base.close()


def test_the_loop_keeps_watching_a_workers_pipe_only_while_it_is_the_loops(tmp_path):
    """The event loop goes on watching a worker's pipe after a reply (no registration per
    answer); a thread that takes the worker gets its own reply, a worker that dies idle
    does not make the loop spin on its closed pipe, and a killed worker's replacement
    (its pipes likely under the same descriptor numbers) answers on the loop."""
    import asyncio

    import uvloop

    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 1.0, "query_workers": 1}, environ={}))

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")
        pool = knowledge_base._worker_pool()
        # The same worker, watched by the loop, answers a thread while the loop runs.
        in_thread = await loop.run_in_executor(
            None, lambda: knowledge_base.public_answer("SELECT ?n { VALUES ?n { 1 2 3 } }"))
        assert len(json.loads(in_thread.body)["results"]["bindings"]) == 3
        assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")

        # It dies while idle: its pipe ends, and the loop stops watching it.
        (first,) = pool.worker_pids()
        os.kill(first, signal.SIGKILL)
        spent = time.thread_time()
        await asyncio.sleep(0.5)
        assert time.thread_time() - spent < 0.2, "the loop spun on a dead worker's pipe"
        with pytest.raises(RoboEarthError) as failed:
            await knowledge_base.public_answer_async("ASK {}")
        assert failed.value.code == "query_worker_failed"

        # A runaway is killed on the loop; the replacement answers there, then in a thread.
        with pytest.raises(QueryTimeout):
            await knowledge_base.public_answer_async(ENDLESS)
        assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")
        assert (await loop.run_in_executor(None, lambda: knowledge_base.public_answer("ASK {}"))
                ).body.endswith(b"true}")
        assert pool.killed == 1 and first not in pool.worker_pids()

    try:
        uvloop.run(scenario())
    finally:
        knowledge_base.close()


def _hoarding(tmp_path) -> tuple[str, KnowledgeBase]:
    """A query that sorts 10^8 rows (gigabytes before the first row), and a knowledge base
    with one worker whose memory limit is 150 MiB."""
    hoarder = ("SELECT ?w ?x ?y ?z WHERE { "
               + " ".join(f"VALUES ?{v} {{ {_HUNDRED} }}" for v in "wxyz") + " } ORDER BY ?z ?y ?x ?w")
    return hoarder, KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 20.0, "query_workers": 1,
         "query_memory_limit": 150}, environ={}))


def test_a_query_that_hoards_memory_is_stopped(tmp_path):
    hoarder, knowledge_base = _hoarding(tmp_path)
    try:
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")
        started = time.monotonic()
        with pytest.raises(QueryTooLarge) as raised:
            knowledge_base.public_answer(hoarder)
        assert raised.value.code == "query_memory_limit" and raised.value.status == 503
        assert time.monotonic() - started < 10
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")
    finally:
        knowledge_base.close()


# -- the event loop's path (server.asgi) through the same pool and gate -------------------

def test_on_the_event_loop_a_runaway_is_killed_and_threads_and_coroutines_share_one_queue(tmp_path):
    import asyncio

    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 1.0, "query_workers": 1,
         "query_queue": 2, "query_client_share": 1.0}, environ={}))
    try:
        async def scenario():
            assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")
            pool = knowledge_base._worker_pool()
            (first,) = pool.worker_pids()
            runaway = asyncio.create_task(knowledge_base.public_answer_async(ENDLESS))
            await asyncio.sleep(0.3)  # it holds the one worker
            loop = asyncio.get_running_loop()
            # A thread's query and a coroutine's wait in the same queue; a third is refused.
            in_thread = loop.run_in_executor(None, lambda: knowledge_base.public_answer("ASK {}"))
            await asyncio.sleep(0.2)
            waiting = asyncio.create_task(knowledge_base.public_answer_async("ASK {}"))
            await asyncio.sleep(0.2)
            with pytest.raises(ServiceBusy) as refused:
                await knowledge_base.public_answer_async("ASK {}")
            assert refused.value.code == "query_queue_full"
            assert not runaway.done() and not waiting.done()
            with pytest.raises(QueryTimeout):
                await runaway
            assert (await in_thread).body.endswith(b"true}")
            assert (await waiting).body.endswith(b"true}")
            (second,) = pool.worker_pids()
            assert second != first and not alive(first) and pool.killed == 1

        asyncio.run(scenario())
    finally:
        knowledge_base.close()


def test_a_query_whose_caller_goes_away_on_the_event_loop_ends_its_work(tmp_path):
    # An ASGI request task is cancelled when its client disconnects: its worker is killed
    # (the work really stops) and its place is free for the next query at once.
    import asyncio

    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 30.0, "query_workers": 1,
         "query_queue": 0}, environ={}))
    try:
        async def scenario():
            assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")
            pool = knowledge_base._worker_pool()
            (first,) = pool.worker_pids()
            runaway = asyncio.create_task(knowledge_base.public_answer_async(ENDLESS))
            await asyncio.sleep(0.3)
            runaway.cancel()
            with pytest.raises(asyncio.CancelledError):
                await runaway
            started = time.monotonic()
            assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")
            assert time.monotonic() - started < 5
            (second,) = pool.worker_pids()
            assert second != first and not alive(first)

        asyncio.run(scenario())
    finally:
        knowledge_base.close()


def test_a_query_that_hoards_memory_is_stopped_on_the_event_loop(tmp_path):
    import asyncio

    hoarder, knowledge_base = _hoarding(tmp_path)
    try:
        async def scenario():
            with pytest.raises(QueryTooLarge) as raised:
                await knowledge_base.public_answer_async(hoarder)
            assert raised.value.code == "query_memory_limit"
            assert (await knowledge_base.public_answer_async("ASK {}")).body.endswith(b"true}")

        asyncio.run(scenario())
    finally:
        knowledge_base.close()
