"""Two service processes on one Oxigraph server, behind haproxy with deploy/haproxy.cfg.

What one process keeps (answers, tokens) is never served stale after a write through the
other; 16 identical requests over both make each map once; a SIGKILL of one process while
it makes maps loses nothing, leaves nothing half-made, and the other keeps answering.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import shutil
import signal
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import pytest

from kb.service.demo import demo_octomap_bytes
from kb.store.sparql_http import SparqlHttpStore
from kb.tokens import TokenRegistry
from tests import engines
from tests.conftest import REPOSITORY, required, shared_file
from tests.live_server import free_port, running_server
from tests.robots_for_tests import mobile_robot_urdf
from tests.service_client import multipart


def call(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None):
    request = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def upload(url: str, fields: dict, files: dict, token: str):
    body, content_type = multipart(fields, files)
    status, answer = call(url, "POST", body, {"Content-Type": content_type, "Authorization": f"Bearer {token}"})
    return status, json.loads(answer)


def map_request(url: str, robot: str, environment: str = "ward"):
    status, body = call(url + "/api/map-requests", "POST",
                        json.dumps({"environment": environment, "robot": robot}).encode(),
                        {"Content-Type": "application/json"})
    return status, json.loads(body)


def by_kind(answer: dict) -> dict:
    return {entry["kind"]: entry for entry in answer["maps"]}


def without_generated(answer: dict) -> dict:
    return {**answer, "maps": [{k: v for k, v in entry.items() if k != "generated"} for entry in answer["maps"]]}


@pytest.fixture
def remote(engine_servers, tmp_path):
    engine = engine_servers("oxigraph-server")
    store = SparqlHttpStore(engine.query_url, engine.update_url)
    engines.clear(store)
    yield engine, store
    store.close()


@pytest.fixture
def proxy(tmp_path):
    """haproxy with the repository's config, in front of two backends named by the test."""
    if shutil.which("haproxy") is None:
        required("haproxy is not installed (apt-get install haproxy)")
    started = []

    def start(backend_one: str, backend_two: str) -> str:
        port = free_port()
        env = {**os.environ, "ROBOEARTH_PROXY_BIND": f"127.0.0.1:{port}",
               "ROBOEARTH_BACKEND_1": backend_one, "ROBOEARTH_BACKEND_2": backend_two}
        with (tmp_path / "haproxy.log").open("wb") as log:
            process = subprocess.Popen(["haproxy", "-db", "-f", str(REPOSITORY / "deploy" / "haproxy.cfg")],
                                       env=env, stdout=log, stderr=subprocess.STDOUT)
        started.append(process)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 20
        while call_ok(url + "/healthz") is False:
            assert process.poll() is None, (tmp_path / "haproxy.log").read_text()
            assert time.monotonic() < deadline, "haproxy did not start"
            time.sleep(0.1)
        return url

    yield start
    for process in started:
        process.terminate()
        process.wait(10)


def call_ok(url: str) -> bool:
    try:
        return call(url)[0] == 200
    except OSError:
        return False


def test_two_processes_share_the_store_the_tokens_and_fresh_answers(remote, proxy, tmp_path):
    engine, store = remote
    data = tmp_path / "data"
    env = {"ROBOEARTH_STORE": engine.query_url, "ROBOEARTH_STORE_UPDATE": engine.update_url,
           "ROBOEARTH_QUERY_WORKERS": "0"}
    with running_server(data, tmp_path / "one.log", environment=env, production=True) as one, \
            running_server(data, tmp_path / "two.log", environment=env, production=True) as two:
        # A token made after both started works on both: they read the same token file.
        token = TokenRegistry(data).create("fleet")
        status, body = upload(one.url + "/api/environments", {"uid": "ward", "label": "Ward"},
                              {"octomap": ("ward.bt", demo_octomap_bytes())}, token)
        assert status == 201, body
        status, body = upload(two.url + "/api/robots", {"uid": "low"},
                              {"description": ("low.urdf", mobile_robot_urdf("low", 0.3, 1.2))}, token)
        assert status == 201, body

        # Process two keeps its answer; a new OctoMap revision through process one makes it stale.
        status, first = map_request(two.url, "low")
        assert status == 200, first
        status, again = map_request(two.url, "low")
        assert without_generated(again) == without_generated(first)
        assert not any(entry["generated"] for entry in again["maps"])
        geb079 = shared_file("octomaps/geb079.bt").read_bytes()
        status, body = upload(one.url + "/api/environments/ward/octomaps", {}, {"octomap": ("geb079.bt", geb079)},
                              token)
        assert status == 201, body
        status, after = map_request(two.url, "low")
        assert status == 200, after
        assert by_kind(after)["octomap"]["id"] != by_kind(first)["octomap"]["id"]
        assert by_kind(after)["octomap"]["files"]["bt"]["sha256"] == hashlib.sha256(geb079).hexdigest()
        assert by_kind(after)["localization"]["generated"] is True

        # A token revoked through the command line is refused by both at once.
        TokenRegistry(data).revoke("fleet")
        for server in (one, two):
            status, body = upload(server.url + "/api/robots", {"uid": "late"},
                                  {"description": ("late.urdf", mobile_robot_urdf("late", 0.5, 1.0))}, token)
            assert status == 403, body

        # 16 identical requests for a new robot shape, spread over both by haproxy.
        registry = TokenRegistry(data)
        token = registry.create("second")
        status, body = upload(one.url + "/api/robots", {"uid": "tall"},
                              {"description": ("tall.urdf", mobile_robot_urdf("tall", 0.9, 1.9))}, token)
        assert status == 201, body
        front = proxy(one.url.removeprefix("http://"), two.url.removeprefix("http://"))
        with ThreadPoolExecutor(16) as pool:
            answers = list(pool.map(lambda _: map_request(front, "tall"), range(16)))
        assert all(status == 200 for status, _ in answers), answers
        bodies = [body for _, body in answers]
        assert all(without_generated(body) == without_generated(bodies[0]) for body in bodies)
        for kind in ("localization", "navigation"):
            assert sum(by_kind(body)[kind]["generated"] for body in bodies) == 1
        assert _maps_of(store, by_kind(bodies[0])["octomap"]["iri"]) == {
            "localization": 2, "navigation": 2}  # low's and tall's: one individual each

        # SIGKILL of process one while it makes maps for yet another shape: process two
        # keeps answering, and the maps come out whole, once.
        status, body = upload(two.url + "/api/robots", {"uid": "mid"},
                              {"description": ("mid.urdf", mobile_robot_urdf("mid", 0.6, 1.5))}, token)
        assert status == 201, body
        worker = one.pid  # uvicorn's one process: the knowledge base is in it
        with ThreadPoolExecutor(1) as pool:
            pending = pool.submit(map_request, one.url, "mid")
            time.sleep(0.05)
            os.kill(worker, signal.SIGKILL)
            try:
                pending.result()
            except OSError:
                pass  # the connection died with the process
        status, answer = map_request(front, "mid")
        assert status == 200, answer

        # The tokens' hashes are in the data folder, not in the store: no public query finds one.
        digest = hashlib.sha256(token.encode()).hexdigest()
        assert digest in (data / "tokens.json").read_text()
        query = f'ASK {{ GRAPH ?g {{ ?s ?p ?o FILTER(CONTAINS(STR(?o), "{digest[:16]}")) }} }}'
        status, found = call(front + "/sparql?query=" + urllib.parse.quote(query),
                             headers={"Accept": "application/sparql-results+json"})
        assert status == 200 and json.loads(found)["boolean"] is False
        for kind in ("localization", "navigation"):
            entry = by_kind(answer)[kind]
            status, pgm = call(front + entry["links"]["pgm"])
            assert status == 200 and hashlib.sha256(pgm).hexdigest() == entry["files"]["pgm"]["sha256"]
        assert _maps_of(store, by_kind(answer)["octomap"]["iri"]) == {"localization": 3, "navigation": 3}
        status, _ = call(two.url + "/healthz")
        assert status == 200


def _maps_of(store: SparqlHttpStore, octomap_iri: str) -> dict[str, int]:
    """How many map individuals of each kind the store holds for one OctoMap revision."""
    rows = store.query("""
        PREFIX re: <http://www.roboearth.org/kb/mapservice#>
        PREFIX prov: <http://www.w3.org/ns/prov#>
        SELECT ?kind (COUNT(DISTINCT ?map) AS ?maps) WHERE {
          GRAPH ?map { ?map re:mapKind ?kind ; prov:wasDerivedFrom ?octomap }
        } GROUP BY ?kind""", {"octomap": _iri(octomap_iri)})
    return {str(row["kind"]): int(row["maps"]) for row in rows}


def _iri(text: str):
    from rdflib import URIRef

    return URIRef(text)


def test_an_event_stream_on_one_process_hears_a_write_through_the_other(remote, tmp_path):
    """A robot holding the event stream of process two hears of a revision posted through
    process one, within a second (events are graphs in the shared store, which each
    process's stream polls every ROBOEARTH_EVENT_POLL_INTERVAL)."""
    import threading

    from roboearth.client import Client

    engine, _store = remote
    data = tmp_path / "data"
    env = {"ROBOEARTH_STORE": engine.query_url, "ROBOEARTH_STORE_UPDATE": engine.update_url,
           "ROBOEARTH_QUERY_WORKERS": "0", "ROBOEARTH_SSE_MAX_SECONDS": "30"}
    with running_server(data, tmp_path / "one.log", environment=env, production=True) as one, \
            running_server(data, tmp_path / "two.log", environment=env, production=True) as two:
        token = TokenRegistry(data).create("fleet")
        status, body = upload(one.url + "/api/environments", {"uid": "ward", "label": "Ward"},
                              {"octomap": ("ward.bt", demo_octomap_bytes())}, token)
        assert status == 201, body
        listener = Client(two.url, timeout=30)
        start = listener.latest_event_id("ward")
        heard: list[tuple[float, dict]] = []

        def listen():
            for event in listener.events("ward", start):
                if event.type == "octomap.revised":
                    heard.append((time.monotonic(), event.json()))
                    return

        thread = threading.Thread(target=listen, daemon=True)
        thread.start()
        time.sleep(0.5)  # the stream is open on process two
        status, body = upload(one.url + "/api/environments/ward/octomaps", {},
                              {"octomap": ("geb079.bt", shared_file("octomaps/geb079.bt").read_bytes())}, token)
        assert status == 201, body
        thread.join(timeout=20)
        assert heard, "process two's stream never told of the revision made through process one"
        _, event = heard[0]  # (0.19 s after the answer here; benchmarks/updates.py measures it)
        assert event["environment"] == "ward"
        assert body["octomap"]["id"] in json.dumps(event)


def _query_from(front: str, source: str, text: str) -> tuple[int, dict]:
    """A public query through ``front`` from the loopback address ``source`` (one client)."""
    host, port = front.removeprefix("http://").rsplit(":", 1)
    connection = http.client.HTTPConnection(host, int(port), timeout=60, source_address=(source, 0))
    try:
        connection.request("GET", "/sparql?" + urllib.parse.urlencode({"query": text}),
                           headers={"Accept": "application/sparql-results+json"})
        response = connection.getresponse()
        return response.status, json.loads(response.read())
    finally:
        connection.close()


def test_behind_the_proxy_each_client_keeps_its_own_share_of_the_queries(proxy, tmp_path):
    # haproxy says who the client is (X-Forwarded-For), and uvicorn believes it from the
    # proxy's address only: else every client behind the proxy is one client, held to one
    # client's share of the places and of the queue. One worker, a queue of three: a
    # client's share is one place and one place in the queue.
    endless = ("SELECT (COUNT(*) AS ?c) WHERE { "
               + " ".join(f"VALUES ?{v} {{ {' '.join(str(n) for n in range(100))} }}" for v in "vwxyz") + " }")
    env = {"ROBOEARTH_QUERY_WORKERS": "1", "ROBOEARTH_QUERY_QUEUE": "3", "ROBOEARTH_QUERY_TIME_LIMIT": "3"}
    with running_server(tmp_path / "data", tmp_path / "server.log", environment=env, production=True) as server:
        backend = server.url.removeprefix("http://")
        front = proxy(backend, backend)
        assert _query_from(front, "127.0.0.2", "ASK {}")[0] == 200  # the worker is up
        outcomes: dict[str, tuple[int, dict]] = {}

        def send(name: str, source: str, text: str) -> threading.Thread:
            thread = threading.Thread(target=lambda: outcomes.update({name: _query_from(front, source, text)}))
            thread.start()
            time.sleep(0.4)  # in this order
            return thread

        sent = [send("a: runaway", "127.0.0.2", endless),  # a's place: the one worker
                send("a: waits", "127.0.0.2", "ASK {}"),   # a's place in the queue
                send("b: waits", "127.0.0.3", "ASK {}")]   # b's own place in the queue
        refused = _query_from(front, "127.0.0.2", "ASK {}")  # a has no more places
        # Sent straight to the service, a client's own X-Forwarded-For is not believed.
        host, port = backend.rsplit(":", 1)
        connection = http.client.HTTPConnection(host, int(port), timeout=60, source_address=("127.0.0.4", 0))
        connection.request("GET", "/sparql?" + urllib.parse.urlencode({"query": "ASK {}"}),
                           headers={"Accept": "application/sparql-results+json", "X-Forwarded-For": "127.0.0.2"})
        spoofed = connection.getresponse()
        spoofed_status = spoofed.status
        connection.close()
        for thread in sent:
            thread.join(60)
    assert refused[0] == 503 and refused[1]["error"]["code"] == "query_queue_full", refused
    assert "this client holds its 1 places in the queue" in refused[1]["error"]["message"]
    assert outcomes["a: runaway"][0] == 503 and outcomes["a: runaway"][1]["error"]["code"] == "query_timeout"
    assert outcomes["a: waits"][0] == 200
    assert outcomes["b: waits"][0] == 200, outcomes["b: waits"]
    # 127.0.0.4 is its own client (not a, whose share is used up): it took the queue's last place.
    assert spoofed_status == 200


def test_requests_a_backend_took_before_it_died_are_answered_by_the_other(proxy, tmp_path):
    # A process that stops answering (SIGSTOP: hung, or dying slowly) still has its
    # listening socket: the kernel accepts haproxy's connections into its queue and the
    # requests wait there, sent, until the process is killed and its socket answers them
    # with a reset. haproxy then sends reads, queries and map requests (the service
    # answers them the same however often they come) to the other process instead of
    # answering 502, and not a write: it may have been done.
    with running_server(tmp_path / "one", tmp_path / "one.log", production=True) as one, \
            running_server(tmp_path / "two", tmp_path / "two.log", production=True) as two:
        front = proxy(one.url.removeprefix("http://"), two.url.removeprefix("http://"))
        ask = urllib.parse.quote("ASK {}")
        write = ("POST", "/api/robots", b"{}", {"Content-Type": "application/json"})
        reads = [("GET", "/healthz", None, {}),
                 ("GET", f"/sparql?query={ask}", None, {"Accept": "application/sparql-results+json"}),
                 ("POST", "/sparql", b"ASK {}", {"Content-Type": "application/sparql-query",
                                                 "Accept": "application/sparql-results+json"}),
                 ("POST", "/api/map-requests", json.dumps({"environment": "nowhere", "robot": "x"}).encode(),
                  {"Content-Type": "application/json"})] * 2  # round robin: each kind reaches both
        killed_at = [float("inf")]

        def sent(method: str, path: str, body: bytes | None, headers: dict) -> tuple[int, bool]:
            """The status, and whether it came only after the kill (the stopped one held it)."""
            status, _ = call(front + path, method, body, headers)
            return status, time.monotonic() > killed_at[0]

        os.kill(one.pid, signal.SIGSTOP)
        try:
            with ThreadPoolExecutor(len(reads) + 2) as pool:
                futures = []
                for request in (write, write, *reads):  # two writes in a row: one to each
                    futures.append(pool.submit(sent, *request))
                    time.sleep(0.02)
                time.sleep(1.0)  # the other process has answered what it took
                killed_at[0] = time.monotonic()
                os.kill(one.pid, signal.SIGKILL)
                outcomes = [future.result() for future in futures]
        finally:
            os.kill(one.pid, signal.SIGKILL)
    writes, answered = outcomes[:2], outcomes[2:]
    # The write the stopped process held is not sent again (502); the other was two's to refuse.
    assert sorted(writes) == [(401, False), (502, True)], writes
    # Every read is answered, those it held included: the map request names an environment
    # nobody stored (the other process's 404, not a 502).
    assert [status for status, _ in answered] == [200, 200, 200, 404] * 2, answered
    assert any(held for _, held in answered), "the stopped process held no read"
