"""Figures of issue 11's description side. Run by hand: python benchmarks/harden_descriptions.py

Against the production server (uvicorn serving server.asgi, one process, as README says) on loopback:

- /healthz and a map download: median latency with no other load (the peer), while 4
  clients loop hostile uploads refused at the limits (the 500-link chain URDF, 100,000
  nested rdf:Description), and, on a server with the chain caps lifted, while 2 clients
  loop the 500-link chain into the reasoner (each stopped in its child at the time or
  memory limit); each printed with its ratio to the peer;
- the 500-link chain URDF: time until it is refused (median of 5), and the peak resident
  memory of the server process (uvicorn's one process: the children are not in it) over the
  whole run, the hostile cases included;
- registering KnowRob's PR2.owl over HTTP (POST /api/robots, median of 5), against the
  same reading and reasoning done in the calling process, and (``--peer-tree DIR``) against
  the same registration on a server running another tree's code (main's, before this work).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.robot.description import read_robot_description, robot_info  # noqa: E402
from kb.robot.reasoning import closure  # noqa: E402
from tests.live_server import (LiveServer, free_port, rss_mib, running_server,  # noqa: E402
                               seed_demo_data, wait_until_up)
from tests.robot_fixtures import chain_urdf, nested_rdfxml  # noqa: E402
from tests.service_client import multipart  # noqa: E402

SHARED = Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))
RUNS = 5
PROBES = 200  # requests per latency figure
UNCAPPED = {"ROBOEARTH_DESCRIPTION_MAX_CHAIN_DEPTH": "100000",
            "ROBOEARTH_DESCRIPTION_MAX_CHAIN_CLOSURE": "100000000"}


def request(url: str, body: bytes | None = None, headers: dict | None = None) -> tuple[int, bytes]:
    prepared = urllib.request.Request(url, data=body, headers=headers or {}, method="POST" if body else "GET")
    try:
        with urllib.request.urlopen(prepared, timeout=120) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def upload(server, token: str, uid: str, data: bytes, name: str) -> tuple[int, dict]:
    body, content_type = multipart({"uid": uid}, {"description": (name, data)})
    status, answer = request(server.url + "/api/robots", body,
                             {"Content-Type": content_type, "Authorization": f"Bearer {token}"})
    return status, json.loads(answer)


def latencies(server, download: str) -> dict[str, float]:
    """Median milliseconds of /healthz and of the map download, PROBES requests each, interleaved."""
    times: dict[str, list[float]] = {"healthz": [], "download": []}
    for _ in range(PROBES):
        for name, path in (("healthz", "/healthz"), ("download", download)):
            started = time.perf_counter()
            status, _ = request(server.url + path)
            times[name].append((time.perf_counter() - started) * 1000)
            assert status == 200, (path, status)
    return {name: statistics.median(values) for name, values in times.items()}


class Peak:
    """The peak resident memory of the server process (uvicorn's one process) while the block runs."""

    def __init__(self, server) -> None:
        self.app = app_process(server)
        self.stop = threading.Event()
        self.peak = 0.0
        self.thread = threading.Thread(target=self._watch)

    def __enter__(self) -> Peak:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()

    def _watch(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, rss_mib(self.app))
            time.sleep(0.02)


class Hostile:
    """``clients`` threads looping uploads of ``payloads`` until stopped."""

    def __init__(self, server, token: str, payloads: list[tuple[bytes, str]], clients: int) -> None:
        self.server, self.token, self.payloads = server, token, payloads
        self.stop = threading.Event()
        self.outcomes: list[str] = []
        self.threads = [threading.Thread(target=self._loop, args=(n,)) for n in range(clients)]

    def __enter__(self) -> Hostile:
        for thread in self.threads:
            thread.start()
        time.sleep(1.0)  # every client has an upload in flight
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join()

    def _loop(self, number: int) -> None:
        count = 0
        while not self.stop.is_set():
            data, name = self.payloads[count % len(self.payloads)]
            status, answer = upload(self.server, self.token, f"hostile-{number}-{count}", data, name)
            self.outcomes.append(f"{status} {answer.get('error', {}).get('code', '')}")
            count += 1


def app_process(server) -> int:
    """The process that holds the knowledge base: uvicorn's one process."""
    return server.pid


def pr2_in_process() -> float:
    data = (SHARED / "srdl/knowrob_indigo/PR2.owl").read_bytes()
    times = []
    for _ in range(RUNS):
        started = time.perf_counter()
        model = read_robot_description(data, "PR2.owl")
        robot_info(model)
        closure(model.srdl)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--peer-tree", help="also register the PR2 on a server running this tree's code "
                                            "(e.g. /work/main), as the peer")
    arguments = parser.parse_args()
    chain = chain_urdf(500)
    deep = nested_rdfxml(100_000)
    print(f"hostile inputs: 500-link chain URDF {len(chain) / 1024:.0f} KB, "
          f"100,000 nested rdf:Description {len(deep) / 2**20:.1f} MB")
    peaks = []
    with tempfile.TemporaryDirectory() as folder:
        token, download = seed_demo_data(Path(folder) / "data")
        with running_server(Path(folder) / "data", Path(folder) / "server.log", production=True) as server, \
                Peak(server) as memory:
            latencies(server, download)  # warm up
            idle_rss = rss_mib(memory.app)
            peer = latencies(server, download)
            refused = []
            for _ in range(RUNS):
                started = time.perf_counter()
                status, answer = upload(server, token, "chain", chain, "chain.urdf")
                refused.append(time.perf_counter() - started)
                assert status == 413, answer
            code = answer["error"]["code"]
            with Peak(server) as hostile_memory, \
                    Hostile(server, token, [(chain, "chain.urdf"), (deep, "deep.owl")], clients=4) as hostile:
                during_refusals = latencies(server, download)
            hostile_peaks = [hostile_memory.peak]
            refusals = sorted(set(hostile.outcomes))
            registrations, answer = register_pr2s(server, token)
            laser, box = answer["laser"]["height"], answer["bounding_box"]
            after_rss = rss_mib(memory.app)
        peaks.append(memory.peak)
        with running_server(Path(folder) / "data", Path(folder) / "uncapped.log", production=True,
                            environment=UNCAPPED) as server, Peak(server) as memory:
            latencies(server, download)
            uncapped_peer = latencies(server, download)
            started = time.perf_counter()
            status, answer = upload(server, token, "chain", chain, "chain.urdf")
            stopped = time.perf_counter() - started
            stopped_code = answer["error"]["code"]
            with Peak(server) as hostile_memory, Hostile(server, token, [(chain, "chain.urdf")], clients=2) as hostile:
                during_reasoning = latencies(server, download)
            hostile_peaks.append(hostile_memory.peak)
            reasoned = sorted(set(hostile.outcomes))
        peaks.append(memory.peak)

    def row(name: str, figures: dict[str, float], against: dict[str, float]) -> None:
        print(f"  {name:<58} /healthz {figures['healthz']:6.2f} ms ({figures['healthz'] / against['healthz']:4.2f}x)"
              f"   map download {figures['download']:6.2f} ms ({figures['download'] / against['download']:4.2f}x)")

    print(f"median latency over {PROBES} requests each (ratio to the peer without load):")
    row("peer: no other load", peer, peer)
    row("4 clients looping hostile uploads, refused at the limits", during_refusals, peer)
    row("peer on the server with the chain caps lifted", uncapped_peer, uncapped_peer)
    row("2 clients looping the 500-link chain into the reasoner", during_reasoning, uncapped_peer)
    print(f"  outcomes of the hostile uploads: refused {refusals}; reasoned {reasoned}")
    print(f"500-link chain URDF: refused ({code}) in {statistics.median(refused) * 1000:.1f} ms (median of {RUNS}); "
          f"with the chain caps lifted, stopped in its child ({stopped_code}) after {stopped:.2f} s")
    print(f"server process resident memory: {idle_rss:.0f} MiB idle; peak {max(hostile_peaks):.0f} "
          f"MiB while the hostile uploads ran (goal < 300 MB); {after_rss:.0f} MiB after 5 PR2s were stored too; "
          f"peak {max(peaks):.0f} MiB over the whole run")
    in_process = pr2_in_process()
    over_http = statistics.median(registrations)
    print(f"PR2.owl registration over HTTP, read and reasoned in a child: {over_http:.3f} s (median of {RUNS}; "
          f"goal < 1 s); laser {laser} m, box {box}")
    print(f"  the reading and reasoning alone, in the calling process: {in_process:.3f} s "
          f"(the registration takes {over_http / in_process:.2f} times as long: the store's write and the answer)")
    if arguments.peer_tree:
        peer_http = pr2_over_http(arguments.peer_tree)
        print(f"  the same registration over HTTP served by the code of {arguments.peer_tree}: {peer_http:.3f} s "
              f"(ratio {over_http / peer_http:.2f})")


def register_pr2s(server, token: str) -> tuple[list[float], dict]:
    """Seconds of RUNS registrations of PR2.owl over HTTP, and the last answer."""
    pr2 = (SHARED / "srdl/knowrob_indigo/PR2.owl").read_bytes()
    times = []
    for run in range(RUNS):
        started = time.perf_counter()
        status, answer = upload(server, token, f"pr2-{run}", pr2, "PR2.owl")
        times.append(time.perf_counter() - started)
        assert status == 201, answer
    return times, answer


def pr2_over_http(tree: str) -> float:
    """PR2.owl registration over HTTP by uvicorn serving another tree's code (main's, say;
    as WSGI, ``server:create_app``, which every tree has)."""
    root = str(Path(tree).resolve())
    with tempfile.TemporaryDirectory() as folder:
        token, _ = seed_demo_data(Path(folder) / "data")
        port = free_port()
        # Run from that tree (``-m`` puts the working directory first on sys.path), writing
        # nothing into it.
        environment = {**os.environ, "PYTHONPATH": root, "PYTHONDONTWRITEBYTECODE": "1",
                       "NUMBA_CACHE_DIR": str(Path(folder) / "numba"), "ROBOEARTH_DATA": str(Path(folder) / "data")}
        with (Path(folder) / "peer.log").open("wb") as log:
            process = subprocess.Popen([sys.executable, "-m", "uvicorn", "--interface", "wsgi", "--factory",
                                        "--host", "127.0.0.1", "--port", str(port),
                                        "server:create_app"], cwd=root, env=environment, stdout=log,
                                       stderr=subprocess.STDOUT)
            try:
                server = LiveServer(f"http://127.0.0.1:{port}", process)
                wait_until_up(server.url + "/healthz", process)
                time.sleep(2)  # as long as our server had to start its forkserver
                times, _ = register_pr2s(server, token)
            finally:
                process.terminate()
                process.wait(timeout=30)
    return statistics.median(times)


if __name__ == "__main__":
    main()
