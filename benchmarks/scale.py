"""Figures of the store on a server: /sparql through the service against the engine itself,
and cached map requests over one and two service processes.

Run from the repository root (by hand, not by CI)::

    python benchmarks/scale.py [--runs 3] [--seconds 10] [--clients 8] [--data DIR]

1. The 10,000 maps of ``benchmarks/sparql.py`` are copied (``oxigraph backup``) to a store
   that ``oxigraph serve`` serves; the service (uvicorn, one process) runs on
   it with ``ROBOEARTH_STORE``. The same client (``--clients`` keep-alive threads, the
   short SELECT of ``benchmarks/sparql.py``) loads the service's /sparql and the engine's
   /query, alternately, ``--runs`` times: requests/s and median latency, and the ratio.
2. The demo environment and robot are stored on the server; after one map request, the
   same request is sent by ``--clients`` threads to one process, then to two processes
   behind haproxy (deploy/haproxy.cfg): requests/s, median and p99 latency.

3. At scale: ``benchmarks/scale_data.py`` writes ``--environments`` environments and
   ``--maps`` map individuals (default 100,000 and 1,000,000; whole graphs, as the service
   writes them) as N-Quads in one file per core, ``oxigraph load --lenient`` bulk-loads
   them in parallel and ``oxigraph optimize`` compacts the store (each step timed; the
   loaded store is kept in ``--data`` for the next run). Each run serves a hard-linked
   backup of it, with the demo environment and robot imported beside them (with their
   files). Then, through the service's own code on that server: the suitable-map lookup
   (median of 200), the first request of a fresh service process (uvicorn, one process;
   a new shape), the first request for each of 5 further new robot shapes and a cached map
   request over HTTP (median of 200): the server's own time (its ``Server-Timing``) and
   the client's on loopback (an upper bound of it, with the connection and the server's
   queueing).

The embedded comparison (the service on its own store against ``oxigraph serve`` on a
copy) is ``benchmarks/sparql.py``.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.sparql import OXIGRAPH, ratios_text, compare, prepare  # noqa: E402
from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.settings import Settings  # noqa: E402
from tests.live_server import free_port, running_server, wait_until_up  # noqa: E402

REPOSITORY = Path(__file__).resolve().parent.parent
#: Seconds of the engine's own time limit (and of the service's, in the /sparql part).
#: Oxigraph server keeps one thread per query for its whole time limit (OriginTrail/dkg
#: issue 1757 measured it; README, "Beyond one machine"): at 2,500 queries/s a limit of
#: 10 s means 25,000 threads, past which it answers "Resource temporarily unavailable".
ENGINE_TIMEOUT = 2


def engine(location: Path, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    with log.open("wb") as output:
        process = subprocess.Popen([str(OXIGRAPH), "serve", "--location", str(location),
                                    "--bind", f"127.0.0.1:{port}", "--timeout-s", str(ENGINE_TIMEOUT)],
                                   stdout=output, stderr=subprocess.STDOUT)
    wait_until_up(f"http://127.0.0.1:{port}/query?query=ASK%7B%7D", process)
    return process, f"127.0.0.1:{port}"


def sparql_remote(data: Path, copy: Path, runs: int, seconds: float, clients: int, workers: int) -> None:
    location = data / "remote-store"
    if not location.exists():
        subprocess.run(["cp", "-r", str(copy), str(location)], check=True)
    process, host = engine(location, data / "engine.log")
    try:
        # The default admission (a place to the engine per CPU, at least 2; a queue of 16), as production runs.
        env = {"ROBOEARTH_STORE": f"http://{host}/query", "ROBOEARTH_STORE_UPDATE": f"http://{host}/update",
               "ROBOEARTH_QUERY_TIME_LIMIT": str(ENGINE_TIMEOUT)}
        with running_server(data / "remote-data", data / "server-remote.log", environment=env,
                            production=True, workers=workers) as ours:
            figures = compare({"service": (ours.url.removeprefix("http://"), "/sparql"),
                               "engine": (host, "/query")}, runs, clients, seconds, settle=ours.pid)
    finally:
        process.terminate()
        process.wait(10)
    print(f"ratio: {figures['service'][0] / figures['engine'][0]:.2f} of the engine's throughput, medians; "
          f"run by run: median {ratios_text(figures)}; remote store, {workers} service process(es) (goal >= 0.6)")


def map_load(host_port: str, clients: int, seconds: float) -> tuple[float, float, float]:
    body = json.dumps({"environment": DEMO_ENVIRONMENT, "robot": DEMO_ROBOT})
    latencies: list[float] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def client() -> None:
        host, port = host_port.rsplit(":", 1)
        connection = http.client.HTTPConnection(host, int(port), timeout=30)
        mine = []
        while time.monotonic() < stop_at:
            started = time.monotonic()
            connection.request("POST", "/api/map-requests", body, {"Content-Type": "application/json"})
            response = connection.getresponse()
            response.read()
            if response.status != 200:
                raise RuntimeError(f"map request answered {response.status}")
            mine.append(time.monotonic() - started)
        connection.close()
        with lock:
            latencies.extend(mine)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    began = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.monotonic() - began
    latencies.sort()
    return (len(latencies) / elapsed, 1000 * statistics.median(latencies),
            1000 * latencies[int(0.99 * (len(latencies) - 1))])


def cached_maps(data: Path, runs: int, seconds: float, clients: int) -> None:
    process, host = engine(data / "maps-store", data / "engine-maps.log")
    shared = data / "maps-data"
    env = {"ROBOEARTH_STORE": f"http://{host}/query", "ROBOEARTH_STORE_UPDATE": f"http://{host}/update",
           "ROBOEARTH_QUERY_WORKERS": "0"}
    try:
        knowledge_base = KnowledgeBase(Settings.load({"data": str(shared), "store": env["ROBOEARTH_STORE"],
                                                      "store_update": env["ROBOEARTH_STORE_UPDATE"]}, environ={}))
        seed_demo(knowledge_base)
        knowledge_base.close()
        with running_server(shared, data / "one.log", environment=env, production=True) as one, \
                running_server(shared, data / "two.log", environment=env, production=True) as two:
            port = free_port()
            proxy_env = {**os.environ, "ROBOEARTH_PROXY_BIND": f"127.0.0.1:{port}",
                         "ROBOEARTH_BACKEND_1": one.url.removeprefix("http://"),
                         "ROBOEARTH_BACKEND_2": two.url.removeprefix("http://")}
            with (data / "haproxy.log").open("wb") as log:
                proxy = subprocess.Popen(["haproxy", "-db", "-f", str(REPOSITORY / "deploy" / "haproxy.cfg")],
                                         env=proxy_env, stdout=log, stderr=subprocess.STDOUT)
            try:
                wait_until_up(f"http://127.0.0.1:{port}/healthz", proxy)
                for target in (one.url, two.url):
                    map_load(target.removeprefix("http://"), 1, 0.5)  # the first request makes the maps
                for label, target in (("1 process ", one.url.removeprefix("http://")),
                                      ("2 processes", f"127.0.0.1:{port}")):
                    results = [map_load(target, clients, seconds) for _ in range(runs)]
                    print(f"cached map requests, {label}: "
                          f"{statistics.median(r for r, _, _ in results):.0f} requests/s, "
                          f"median {statistics.median(m for _, m, _ in results):.2f} ms, "
                          f"p99 {statistics.median(p for _, _, p in results):.2f} ms (median of {runs} runs)",
                          flush=True)
            finally:
                proxy.terminate()
                proxy.wait(10)
    finally:
        process.terminate()
        process.wait(10)


def at_scale(data: Path, environments: int, maps: int) -> None:
    from benchmarks.scale_data import write
    from kb.service.requests import map_service
    from kb.service.robots import register_robot
    from kb.transfer import export_knowledge, import_knowledge
    from tests.robots_for_tests import mobile_robot_urdf

    location = data / f"scale-store-{environments}-{maps}"
    if not location.exists():
        started = time.monotonic()
        files, quads = write(data / f"scale-{environments}-{maps}.nq", environments, maps,
                             Settings.load(environ={}).base_iri, parts=os.cpu_count() or 1)
        print(f"generated {quads} quads in {len(files)} files in {time.monotonic() - started:.0f} s", flush=True)
        loading = location.with_name(location.name + ".loading")  # never taken for a loaded store
        if loading.exists():
            shutil.rmtree(loading)
        started = time.monotonic()
        # The files are read in parallel; --lenient skips the validation of text our own
        # exporter wrote (about 10% of the load time).
        subprocess.run([str(OXIGRAPH), "load", "--lenient", "--location", str(loading), "--file",
                        *map(str, files)], check=True, capture_output=True)
        print(f"oxigraph load: {time.monotonic() - started:.0f} s", flush=True)
        for path in files:
            path.unlink()
        # The bulk loader leaves hundreds of overlapping files that every lookup reads
        # (the loader itself says to optimize before a read-heavy workload): compacted,
        # a map graph's lookups cost a tenth (3.6 ms against 0.4 ms for an environment's maps).
        started = time.monotonic()
        subprocess.run([str(OXIGRAPH), "optimize", "--location", str(loading)], check=True, capture_output=True)
        print(f"oxigraph optimize: {time.monotonic() - started:.0f} s", flush=True)
        loading.rename(location)
    demo = data / "scale-demo"
    if not (demo / "export").exists():
        knowledge_base = KnowledgeBase(Settings.load({"data": str(demo / "data")}, environ={}))
        seed_demo(knowledge_base)
        export_knowledge(knowledge_base, demo / "export")
        knowledge_base.close()
    # Each run on a fresh copy of the loaded store and data folder: new shapes are new.
    working, shared = data / "scale-store-working", data / "scale-shared"
    for folder in (working, shared):
        if folder.exists():
            shutil.rmtree(folder)
    # A backup on the same file system is hard links to the loaded store's files.
    subprocess.run([str(OXIGRAPH), "backup", "--location", str(location), "--destination", str(working)],
                   check=True, capture_output=True)
    process, host = engine(working, data / "engine-scale.log")
    env = {"ROBOEARTH_STORE": f"http://{host}/query", "ROBOEARTH_STORE_UPDATE": f"http://{host}/update",
           "ROBOEARTH_QUERY_WORKERS": "0"}
    try:
        knowledge_base = KnowledgeBase(Settings.load(
            {"data": str(shared), "store": env["ROBOEARTH_STORE"], "store_update": env["ROBOEARTH_STORE_UPDATE"]},
            environ={}))
        import_knowledge(knowledge_base, demo / "export")
        # The first is the fresh process's first map request; five more follow it.
        shapes = [(f"shape-{n}", 0.2 + 0.1 * n, 1.0 + 0.15 * n) for n in range(6)]
        for uid, laser, top in shapes:
            register_robot(knowledge_base, uid, mobile_robot_urdf(uid, laser, top), f"{uid}.urdf")
        service = map_service(knowledge_base)
        octomap = knowledge_base.run("environment-maps", environment=_iri(knowledge_base.iri(
            "environments", DEMO_ENVIRONMENT)))
        octomap_iri = next(str(row["map"]) for row in octomap if str(row["kind"]) == "octomap")
        timings = []
        for _ in range(200):
            started = time.perf_counter()
            service.find_suitable(octomap_iri, "localization", 6, 6)
            timings.append(time.perf_counter() - started)
        print(f"suitable-map lookup, {environments} environments and {maps} maps: median "
              f"{1000 * statistics.median(timings):.2f} ms (goal < 5 ms)", flush=True)
        knowledge_base.close()
        with running_server(shared, data / "scale-service.log", environment=env, production=True) as ours:
            target = ours.url.removeprefix("http://")
            warm_up, *first = [_timed_request(target, uid) for uid, _, _ in shapes]
            map_load(target, 1, 0.2)
            cached = [_timed_request(target, DEMO_ROBOT) for _ in range(200)]
        print(f"first request of a fresh service process (a new shape too): server {warm_up[1]:.1f} ms, "
              f"client {warm_up[0]:.1f} ms")
        print(f"first request for a new robot shape: server median {statistics.median(s for _, s in first):.1f} ms "
              f"(max {max(s for _, s in first):.1f}), client median {statistics.median(c for c, _ in first):.1f} ms "
              f"(max {max(c for c, _ in first):.1f}) over {len(first)} shapes (goal < 250 ms of server time)")
        print(f"cached map request: client median {statistics.median(c for c, _ in cached):.2f} ms, "
              f"server median {statistics.median(s for _, s in cached):.2f} ms (goal < 10 ms)")
    finally:
        process.terminate()
        process.wait(10)


def _timed_request(host_port: str, robot: str) -> tuple[float, float]:
    """A map request on a new connection: the client's time and the server's own (its
    ``Server-Timing``), milliseconds."""
    host, port = host_port.rsplit(":", 1)
    connection = http.client.HTTPConnection(host, int(port), timeout=60)
    body = json.dumps({"environment": DEMO_ENVIRONMENT, "robot": robot})
    started = time.perf_counter()
    connection.request("POST", "/api/map-requests", body, {"Content-Type": "application/json"})
    response = connection.getresponse()
    response.read()
    elapsed = time.perf_counter() - started
    connection.close()
    if response.status != 200:
        raise RuntimeError(f"map request for {robot} answered {response.status}")
    server = float(response.getheader("Server-Timing").split("dur=")[1])
    return 1000 * elapsed, server


def _iri(text: str):
    from rdflib import URIRef

    return URIRef(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--environments", type=int, default=100_000)
    parser.add_argument("--maps", type=int, default=1_000_000)
    parser.add_argument("--only", choices=["sparql", "maps", "scale"], help="Run one part only.")
    parser.add_argument("--data", type=Path, help="Folder kept between runs (default: a new temporary one).")
    arguments = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="roboearth-scale-") as scratch:
        data = arguments.data or Path(scratch)
        data.mkdir(parents=True, exist_ok=True)
        if arguments.only in (None, "sparql"):
            for workers in (1, 2):
                sparql_remote(data, prepare(data), arguments.runs, arguments.seconds, arguments.clients, workers)
        if arguments.only in (None, "maps"):
            cached_maps(data, arguments.runs, arguments.seconds, arguments.clients)
        if arguments.only in (None, "scale"):
            at_scale(data, arguments.environments, arguments.maps)


if __name__ == "__main__":
    main()
