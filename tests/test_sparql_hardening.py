"""The holes of issue 11 on the SPARQL side, tried over a real server on loopback.

- SERVICE: a TCP listener on loopback stands for the host an attacker aims at; the
  issue's query and its disguises go through ``/sparql`` and through a map request's
  ``environment_query``; the listener must never see a connection. Apart from the parser
  check, the query workers are in a network namespace of their own, where Oxigraph cannot
  reach the listener even when handed a SERVICE query directly.
- Orphans: the server is killed with SIGKILL while its workers run runaway queries; the
  workers must end with it.
- Memory: the limit is on a query's growth, so a limit below what an idle worker holds
  still lets queries run.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from kb.knowledge import KnowledgeBase
from kb.service.demo import DEMO_ROBOT, seed_demo
from kb.settings import Settings
from tests.conftest import REPOSITORY
from tests.live_server import alive, descendants, query_workers, running_server

_HUNDRED = " ".join(str(n) for n in range(100))
#: A count over 10^10 rows of VALUES: runs for hours, needs no data.
ENDLESS = ("SELECT (COUNT(*) AS ?c) WHERE { "
           + " ".join(f"VALUES ?{v} {{ {_HUNDRED} }}" for v in "vwxyz") + " }")


def _attacks(port: int) -> list[str]:
    probe = f"http://127.0.0.1:{port}/probe"
    return [
        # The issue's reproduction: the escape made the old check read '#>' as a comment.
        f"SELECT * WHERE {{ OPTIONAL {{ ?s ?p <http://x/\\u0041#> }} SERVICE <{probe}> {{ ?a ?b ?c }} }}",
        f"PREFIX ex: <http://e/> SELECT * {{ ?s ex:a\\' ?o . SERVICE <{probe}> {{ ?a ?b ?c }} }} # '",
        f"SELECT ?environment WHERE {{ ?environment ?p ?o FILTER EXISTS {{ sErViCe SILENT <{probe}> "
        f"{{ ?a ?b ?c }} }} }}",
        f"SELECT ?environment WHERE {{ {{ SELECT * {{ SERVICE <{probe}> {{ ?environment ?b ?c }} }} }} }}",
        f"PREFIX p: <http://127.0.0.1:{port}/> SELECT ?environment WHERE {{ SERVICE p:\\u0070robe "
        "{ ?environment ?b ?c } }",
    ]


@pytest.fixture
def listener():
    """A TCP socket listening on loopback: the host a SERVICE call would reach."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(16)
        yield sock


def _no_connection(listener: socket.socket, wait: float = 0.5) -> bool:
    readable, _, _ = select.select([listener], [], [], wait)
    return not readable


def _request(url: str, data: bytes | None = None, headers: dict | None = None) -> tuple[int, dict]:
    request = urllib.request.Request(url, data=data, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status, json.loads(response.read() or b"{}")
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read() or b"{}")


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    data = tmp_path_factory.mktemp("hardening") / "data"
    knowledge_base = KnowledgeBase(Settings.load({"data": str(data)}, environ={}))
    try:
        seed_demo(knowledge_base)
    finally:
        knowledge_base.close()
    return data


def test_no_service_call_reaches_a_listener(demo_data, listener, tmp_path):
    port = listener.getsockname()[1]
    with running_server(demo_data, tmp_path / "server.log",
                        environment={"ROBOEARTH_QUERY_WORKERS": "2"}) as server:
        for text in _attacks(port):
            status, body = _request(f"{server.url}/sparql?query={urllib.parse.quote(text)}")
            assert status == 400 and body["error"]["code"] in ("service_refused", "sparql_syntax"), body
            status, body = _request(f"{server.url}/sparql", data=text.encode(),
                                    headers={"Content-Type": "application/sparql-query"})
            assert status == 400, body
            status, body = _request(
                f"{server.url}/api/map-requests",
                data=json.dumps({"environment_query": text, "robot": DEMO_ROBOT}).encode(),
                headers={"Content-Type": "application/json"})
            assert status == 400 and body["error"]["code"] in ("service_refused", "sparql_syntax"), body
        assert _no_connection(listener), "a SERVICE call reached the listener"
        # The workers that ran them (alive after the request threads that started them
        # ended) live in a network namespace of their own, where the kernel allows one.
        workers = query_workers(server.pid)  # not the forkserver of description work
        assert workers and all(alive(pid) for pid in workers)
        if _why_no_isolation() is None:
            server_net = os.stat(f"/proc/{server.pid}/ns/net").st_ino
            assert all(os.stat(f"/proc/{pid}/ns/net").st_ino != server_net for pid in workers)


def _why_no_isolation() -> str | None:
    """Why this machine gives a process no network namespace of its own (None: it does)."""
    done = subprocess.run([sys.executable, "-c", "from kb.sparql.workers import isolate_network; "
                           "print(isolate_network() or '')"], cwd=REPOSITORY, capture_output=True,
                          text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPOSITORY)})
    assert done.returncode == 0, done.stderr
    return done.stdout.strip() or None


def test_a_worker_cannot_reach_the_network_even_past_the_check(listener):
    # What a worker does when it starts, then Oxigraph handed a SERVICE query directly.
    refused = _why_no_isolation()
    if refused is not None:
        pytest.skip(f"no network namespace here ({refused}); workers log it and rely on the check")
    port = listener.getsockname()[1]
    code = ("from kb.sparql.workers import isolate_network\n"
            "assert isolate_network() is None\n"
            "import pyoxigraph\n"
            "try:\n"
            f"    list(pyoxigraph.Store().query('SELECT * {{ SERVICE <http://127.0.0.1:{port}/> {{ ?s ?p ?o }} }}'))\n"
            "except OSError as error:\n"
            "    print(error)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPOSITORY, capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(REPOSITORY)})
    assert done.returncode == 0, done.stderr
    assert "unreachable" in done.stdout.lower()
    assert _no_connection(listener)


def test_the_workers_die_with_a_server_killed_by_sigkill(demo_data, tmp_path):
    environment = {"ROBOEARTH_QUERY_WORKERS": "2", "ROBOEARTH_QUERY_TIME_LIMIT": "600",
                   "ROBOEARTH_QUERY_CLIENT_SHARE": "1"}
    workers: list[int] = []
    try:
        with running_server(demo_data, tmp_path / "server.log", environment=environment) as server:
            url = f"{server.url}/sparql?query={urllib.parse.quote(ENDLESS)}"
            for _ in range(2):
                threading.Thread(target=_request_ignoring_errors, args=(url,), daemon=True).start()
            workers = _busy_workers(server.pid, count=2)
            os.kill(server.pid, signal.SIGKILL)
            server.process.wait(timeout=10)
            deadline = time.monotonic() + 10
            while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not any(alive(pid) for pid in workers), "query workers outlived the killed server"
    finally:
        for pid in workers:  # on failure, do not leave runaway processes behind
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def _request_ignoring_errors(url: str) -> None:
    try:
        urllib.request.urlopen(url, timeout=120).read()
    except OSError:
        pass  # the server is killed under it


def _busy_workers(server_pid: int, count: int) -> list[int]:
    """The server's query workers once ``count`` of them are computing (CPU time grows)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        pids = descendants(server_pid)
        first = {pid: _cpu_ticks(pid) for pid in pids}
        time.sleep(0.3)
        busy = [pid for pid in pids if _cpu_ticks(pid) - first[pid] > 5]
        if len(busy) >= count:
            return busy
    raise AssertionError("the runaway queries never started")


def _cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0
    return int(fields[11]) + int(fields[12])  # utime + stime


def test_the_memory_limit_is_on_a_querys_growth_not_the_workers_baseline(tmp_path):
    # An idle worker holds some 60-100 MiB (Python, rdflib, pyoxigraph); a limit of 20 MiB
    # is far below that, and a count over 10^7 rows (about 0.6 s here: several of the
    # 0.1 s memory looks; a few MiB) must still be answered. Against the whole RSS it was
    # a 503.
    counted = ("SELECT (COUNT(*) AS ?c) WHERE { "
               + " ".join(f"VALUES ?{v} {{ {_HUNDRED} }}" for v in "xyz")
               + " VALUES ?w { 0 1 2 3 4 5 6 7 8 9 } }")
    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_workers": 1, "query_memory_limit": 20}, environ={}))
    try:
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")
        answer = knowledge_base.public_answer(counted)
        assert b'"10000000"' in answer.body
    finally:
        knowledge_base.close()
