"""Short requests under hostile load: /healthz and a map download, with and without it.

Run from the repository root (by hand, not by CI)::

    python benchmarks/harden.py [--runs 3] [--requests 100] [--clients 12]

Seeds the demo environment and robot and generates their maps, then serves the data
with the production server (uvicorn serving server.asgi, one process, how README runs production, default settings). For
each load below, ``--runs`` times: ``--requests`` GETs of ``/healthz`` and of the
localization map's PGM, one after the other from one client, and the median latency of
each. Printed per run, then the median of the runs and its ratio to the same request
without load (the peer). The issue's goal: under 20 ms with load.

Loads (``LOADS``; each is a context manager over the running server):

- ``no load``: the peer.
- ``12 clients looping runaway queries``: ``--clients`` threads, each from its own
  loopback address (so the per-client share does not fold them into one), send a
  SPARQL count over 10^10 rows again as soon as they have an answer (a 503 at the time
  limit, or at once when the queue is full), ignoring ``Retry-After``.

A load for "while a hostile description is being processed" belongs in ``LOADS`` too
(see the marked place below): a context manager taking the :class:`Bench` that keeps
the hostile work going while the block runs.
"""

from __future__ import annotations

import argparse
import http.client
import statistics
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.settings import Settings  # noqa: E402
from tests.live_server import running_server  # noqa: E402

_HUNDRED = " ".join(str(n) for n in range(100))
RUNAWAY = ("SELECT (COUNT(*) AS ?c) WHERE { "
           + " ".join(f"VALUES ?{v} {{ {_HUNDRED} }}" for v in "vwxyz") + " }")
GOAL_MS = 20.0


@dataclass
class Bench:
    """What a load needs: the server's address, the data it serves, the map download."""

    host: str
    port: int
    data: Path
    map_download: str
    clients: int


def seed(data: Path) -> str:
    """The demo environment and robot, their maps generated; the localization PGM's path."""
    knowledge_base = KnowledgeBase(Settings.load({"data": str(data)}, environ={}))
    try:
        seed_demo(knowledge_base)
        answer = map_service(knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
    finally:
        knowledge_base.close()
    return next(entry["links"]["pgm"] for entry in answer["maps"] if entry["kind"] == "localization")


def get(bench: Bench, path: str, client: str = "127.0.0.1", timeout: float = 60.0) -> tuple[int, float]:
    """(status, seconds) of one GET on a fresh connection from the loopback address ``client``."""
    connection = http.client.HTTPConnection(bench.host, bench.port, timeout=timeout,
                                            source_address=(client, 0))
    started = time.monotonic()
    try:
        connection.request("GET", path)
        response = connection.getresponse()
        response.read()
        return response.status, time.monotonic() - started
    finally:
        connection.close()


# -- loads --------------------------------------------------------------------------------

@contextmanager
def no_load(bench: Bench) -> Iterator[None]:
    yield


@contextmanager
def runaway_queries(bench: Bench) -> Iterator[None]:
    stop = threading.Event()
    answered: list[int] = []
    path = "/sparql?query=" + urllib.parse.quote(RUNAWAY)

    def client(address: str) -> None:
        while not stop.is_set():
            try:
                answered.append(get(bench, path, client=address)[0])
            except OSError:
                time.sleep(0.1)

    threads = [threading.Thread(target=client, args=(f"127.0.0.{10 + n}",), daemon=True)
               for n in range(bench.clients)]
    for thread in threads:
        thread.start()
    time.sleep(2.0)  # every worker busy, the queue full
    try:
        yield
    finally:
        stop.set()
        refused = sum(1 for status in answered if status == 503)
        print(f"    (runaway clients got {len(answered)} answers meanwhile, {refused} of them 503)")
        # Their last queries end at the time limit; the server is stopped after the loads.


#: name -> load. Issue 11's other half adds "while a hostile description is being
#: processed" here, as one more context manager over a Bench.
LOADS: dict[str, Callable[[Bench], AbstractContextManager]] = {
    "no load": no_load,
    "12 clients looping runaway queries": runaway_queries,
}


# -- measuring ----------------------------------------------------------------------------

def medians(bench: Bench, requests: int) -> dict[str, float]:
    """Median milliseconds of /healthz and of the map download, ``requests`` of each."""
    latencies: dict[str, list[float]] = {"/healthz": [], "map download": []}
    for _ in range(requests):
        for name, path in (("/healthz", "/healthz"), ("map download", bench.map_download)):
            status, seconds = get(bench, path)
            if status != 200:
                raise RuntimeError(f"{name} answered {status}")
            latencies[name].append(seconds)
        time.sleep(0.01)
    return {name: 1000 * statistics.median(values) for name, values in latencies.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--requests", type=int, default=100)
    parser.add_argument("--clients", type=int, default=12)
    arguments = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        data = Path(scratch) / "data"
        map_download = seed(data)
        with running_server(data, Path(scratch) / "server.log", production=True) as server:
            host, port = server.url.removeprefix("http://").rsplit(":", 1)
            bench = Bench(host, int(port), data, map_download, arguments.clients)
            medians(bench, 10)  # warm
            figures: dict[str, list[dict[str, float]]] = {name: [] for name in LOADS}
            for run in range(arguments.runs):
                for name, load in LOADS.items():
                    with load(bench):
                        measured = medians(bench, arguments.requests)
                    figures[name].append(measured)
                    print(f"run {run + 1} {name:40s} " + "  ".join(
                        f"{what} {ms:6.2f} ms" for what, ms in measured.items()), flush=True)
    peer = {what: statistics.median(run[what] for run in figures["no load"])
            for what in figures["no load"][0]}
    print(f"median of {arguments.runs} runs (goal under load: under {GOAL_MS:g} ms):")
    for name, runs in figures.items():
        for what in peer:
            value = statistics.median(run[what] for run in runs)
            print(f"  {name:40s} {what:13s} {value:6.2f} ms  ratio to no load {value / peer[what]:5.2f}"
                  + ("" if name == "no load" else f"  {'ok' if value < GOAL_MS else 'OVER GOAL'}"))


if __name__ == "__main__":
    main()
