"""SPARQL endpoint figures: throughput against `oxigraph serve`, and a runaway query.

Run from the repository root (by hand, not by CI)::

    python benchmarks/sparql.py [--runs 3] [--seconds 20] [--clients 8] [--data DIR]

1. Stores 10,000 maps (plus environments and robots; one graph each, as the service
   does) and copies the store for the peer with ``oxigraph backup``.
2. Throughput: ``--clients`` threads on 127.0.0.1, each with one keep-alive connection,
   send a short SELECT (one map's graph, a different map each time) for ``--seconds``
   to our endpoint (uvicorn serving server.asgi, one process: how README runs
   production, with the default limits) and to ``oxigraph serve-read-only`` on the copy; alternately,
   ``--runs`` times, once the service's start-up work is over (its processes idle). Prints answers/s and median latency of each, and the ratio of the
   medians.
   Each client thread sends from its own loopback address (one client each); an answer
   other than 200 with rows (a 503 when every worker is busy and the queue is full) is
   counted as an error, not in the rate.
3. A runaway query (``SELECT (COUNT(*) ...) { ?a ?p ?o . ?b ?p ?o }``) against our
   endpoint with a 2 s time limit: when its error answer came, the latency of a short
   query and of /healthz sent meanwhile by another client (the runaway's own client
   holds its share of the workers, ``ROBOEARTH_QUERY_CLIENT_SHARE``: with two workers a
   second query of its own waits), and the server's memory before and after.
"""

from __future__ import annotations

import argparse
import http.client
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rdflib import Literal, URIRef  # noqa: E402
from rdflib.namespace import PROV, RDF, RDFS, XSD  # noqa: E402

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.settings import Settings  # noqa: E402
from kb.vocab import RE, ROBOEARTH, SRDL2_COMP  # noqa: E402
from tests.live_server import (  # noqa: E402
    free_port,
    query_workers,
    rss_mib,
    running_server,
    wait_until_settled,
    wait_until_up,
)

MAPS = 10_000
OXIGRAPH = Path(sys.executable).with_name("oxigraph")
# What a robot asks of a map it was handed: its kind, height, environment and file.
SHORT = ("PREFIX re: <http://www.roboearth.org/kb/mapservice#>\n"
         "PREFIX roboearth: <http://www.roboearth.org/kb/roboearth.owl#>\n"
         "SELECT ?kind ?height ?environment ?file WHERE { GRAPH <http://localhost:5000/kb/maps/%s> {\n"
         "  ?map re:mapKind ?kind ; re:minHeight ?height ; re:forEnvironment ?environment ;\n"
         "       roboearth:linkToMapFile ?file } }")
#: The address of the client that sends short queries while another's runaway runs.
OTHER_CLIENT = "127.0.0.2"
RUNAWAY = "SELECT (COUNT(*) AS ?c) WHERE { ?a ?p ?o . ?b ?p ?o }"
ACCEPT = {"Accept": "application/sparql-results+json"}


# -- the data: graphs shaped as the service stores them, written straight into the store,
# since making 10,000 maps through map requests would take the benchmark's whole budget.

ENVIRONMENTS = {"kitchen": "TUM kitchen", "lab": "Robot lab", "hospital-ward": "Hospital ward 3"}
ROBOTS = {"pr2": "PR2", "amigo": "AMIGO"}


def environment_graph(knowledge_base: KnowledgeBase, uid: str, label: str) -> tuple[str, list]:
    iri = knowledge_base.iri("environments", uid)
    node = URIRef(iri)
    return iri, [
        (node, RDF.type, RE.Environment),
        (node, RE.uid, Literal(uid)),
        (node, RDFS.label, Literal(label, lang="en")),
        (node, RE.floorHeight, Literal(0.0, datatype=XSD.double)),
        (node, RE.currentOctoMap, URIRef(knowledge_base.iri("maps", f"octomap-{uid}"))),
    ]


def robot_graph(knowledge_base: KnowledgeBase, uid: str, label: str) -> tuple[str, list]:
    iri = knowledge_base.iri("robots", uid)
    node = URIRef(iri)
    individual = URIRef(f"http://knowrob.org/kb/{uid}.owl#{uid}_robot1")
    laser = URIRef(f"http://knowrob.org/kb/{uid}.owl#{uid}_base_laser")
    return iri, [
        (node, RDF.type, RE.Robot),
        (node, RE.uid, Literal(uid)),
        (node, RDFS.label, Literal(label)),
        (node, RE.describes, individual),
        (individual, RDF.type, SRDL2_COMP.Robot),
        (individual, SRDL2_COMP.subComponent, laser),
        (laser, RDF.type, SRDL2_COMP.LaserScanner),
    ]


_MAP_CLASSES = {"localization": RE.LocalizationMap, "navigation": RE.NavigationMap,
                "octomap": ROBOEARTH.OctoMap}


def map_graph(knowledge_base: KnowledgeBase, map_id: str, environment_uid: str,
              kind: str, height: float) -> tuple[str, list]:
    iri = knowledge_base.iri("maps", map_id)
    node = URIRef(iri)
    environment = URIRef(knowledge_base.iri("environments", environment_uid))
    return iri, [
        (node, RDF.type, _MAP_CLASSES[kind]),
        (node, RE.mapKind, Literal(kind)),
        (node, RE.forEnvironment, environment),
        (node, RE.minHeight, Literal(height, datatype=XSD.double)),
        (node, RE.resolution, Literal(0.05, datatype=XSD.double)),
        (node, PROV.wasDerivedFrom, URIRef(knowledge_base.iri("maps", f"octomap-{environment_uid}"))),
        (node, ROBOEARTH.linkToMapFile, Literal(f"{map_id}.pgm")),
    ]


def seed(knowledge_base: KnowledgeBase, maps: int = 6) -> None:
    """Three environments, two robots and ``maps`` maps (one graph each)."""
    store = knowledge_base.store
    for uid, label in ENVIRONMENTS.items():
        store.add_to_graph(*environment_graph(knowledge_base, uid, label))
    for uid, label in ROBOTS.items():
        store.add_to_graph(*robot_graph(knowledge_base, uid, label))
    environments = list(ENVIRONMENTS)
    for number in range(maps):
        kind = ("localization", "navigation", "octomap")[number % 3]
        store.add_to_graph(*map_graph(knowledge_base, f"map-{number:05d}",
                                      environments[number % len(environments)], kind, 0.1 * (number % 20)))


def prepare(data: Path) -> Path:
    """Seed ``data`` once (a marker file says it is done); return the peer's copy."""
    copy = data / "oxigraph-copy"
    if (data / "seeded").exists():
        return copy
    started = time.monotonic()
    knowledge_base = KnowledgeBase(Settings.load({"data": str(data)}, environ={}))
    try:
        seed(knowledge_base, maps=MAPS)
    finally:
        knowledge_base.close()
    subprocess.run([str(OXIGRAPH), "backup", "--location", str(data / "store"),
                    "--destination", str(copy)], check=True, capture_output=True)
    (data / "seeded").write_text("")
    print(f"stored {MAPS} maps in {time.monotonic() - started:.1f} s", flush=True)
    return copy


def load(host_port: str, path: str, clients: int, seconds: float) -> tuple[float, float, int]:
    """(answers/s, median latency in ms, errors) for ``clients`` threads for ``seconds``:
    answers are 200s with rows; errors (a 503 from a full queue ...) are not counted in
    the rate but in the latency."""
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors = [0] * clients
    kinds: list[list[int]] = [[] for _ in range(clients)]
    stop_at = time.monotonic() + seconds

    def client(index: int) -> None:
        host, port = host_port.rsplit(":", 1)
        # Each client from its own loopback address, as each robot is: the service's
        # per-client share (ROBOEARTH_QUERY_CLIENT_SHARE) would fold one address into one client.
        connection = http.client.HTTPConnection(host, int(port), timeout=30,
                                                source_address=(f"127.0.0.{10 + index}", 0))
        chooser = random.Random(index)
        try:
            while time.monotonic() < stop_at:
                text = SHORT % f"map-{chooser.randrange(MAPS):05d}"
                started = time.monotonic()
                connection.request("GET", f"{path}?query={urllib.parse.quote(text)}", headers=ACCEPT)
                response = connection.getresponse()
                body = response.read()
                latencies[index].append(time.monotonic() - started)
                if response.status != 200 or b'"bindings":[{' not in body:
                    errors[index] += 1
                    kinds[index].append(response.status)
        finally:
            connection.close()

    threads = [threading.Thread(target=client, args=(n,)) for n in range(clients)]
    began = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.monotonic() - began
    everything = [latency for per_client in latencies for latency in per_client]
    answered = len(everything) - sum(errors)
    statuses = Counter(status for per_client in kinds for status in per_client)
    if statuses:
        print(f"  non-answers by status: {dict(statuses)}", flush=True)
    return answered / elapsed, 1000 * statistics.median(everything), sum(errors)


def throughput(data: Path, copy: Path, runs: int, seconds: float, clients: int) -> None:
    oxigraph_port = free_port()
    with (data / "oxigraph.log").open("wb") as log:
        peer = subprocess.Popen([str(OXIGRAPH), "serve-read-only", "--location", str(copy),
                                 "--bind", f"127.0.0.1:{oxigraph_port}", "--union-default-graph"],
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_until_up(f"http://127.0.0.1:{oxigraph_port}/query?query=ASK%7B%7D", peer)
            with running_server(data, data / "server.log", production=True) as ours:
                figures = compare({"ours": (ours.url.removeprefix("http://"), "/sparql"),
                                   "oxigraph": (f"127.0.0.1:{oxigraph_port}", "/query")},
                                  runs, clients, seconds, settle=ours.pid)
        finally:
            peer.terminate()
            peer.wait(timeout=10)
    print(f"ratio:    {figures['ours'][0] / figures['oxigraph'][0]:.2f} of oxigraph's throughput, medians "
          f"(goal >= 0.6, issue 12); run by run: median {ratios_text(figures)}")


def compare(targets: dict[str, tuple[str, str]], runs: int, clients: int,
            seconds: float, settle: int | None = None) -> dict[str, tuple[float, float]]:
    """Load each of ``targets`` (name -> (host:port, path)) for one run's ``seconds`` to
    warm it (the service starts its query workers; every process reads the maps' pages
    into its caches: after a warm-up of one second the first run of each was up to 40%
    slower than the next), wait until the process ``settle`` and its children are idle
    (the service's own start-up work done: kernels loaded, workers imported), then ``runs``
    times each in turn, printing every run; return
    name -> (median answers/s, median of the runs' median latencies in ms), and under
    ``"ratios"`` the median of each run's own ratio, first target to second (each against
    the run right next to it: on a machine whose speed drifts, steadier than the ratio of
    the medians), with its lowest and highest."""
    for host, path in targets.values():
        load(host, path, clients, seconds)
    if settle is not None:
        wait_until_settled(settle)
    figures: dict[str, list[tuple[float, float]]] = {name: [] for name in targets}
    for run in range(runs):
        for name, (host, path) in targets.items():
            rate, median_ms, errors = load(host, path, clients, seconds)
            figures[name].append((rate, median_ms))
            print(f"run {run + 1} {name:8s} {rate:8.0f} answers/s  median {median_ms:6.2f} ms"
                  f"  errors {errors}", flush=True)
    medians = {name: (statistics.median(rate for rate, _ in values),
                      statistics.median(ms for _, ms in values)) for name, values in figures.items()}
    for name, (rate, ms) in medians.items():
        print(f"{name + ':':9s} {rate:.0f} answers/s, median latency {ms:.2f} ms (median of {runs} runs)")
    first, second = list(figures.values())[:2]
    ratios = [ours / peer for (ours, _), (peer, _) in zip(first, second)]
    medians["ratios"] = (statistics.median(ratios), min(ratios), max(ratios))
    return medians


def ratios_text(figures: dict) -> str:
    median, lowest, highest = figures["ratios"]
    return f"{median:.2f} (from {lowest:.2f} to {highest:.2f})"


def runaway(data: Path) -> None:
    limit = 2.0
    environment = {"ROBOEARTH_QUERY_TIME_LIMIT": str(limit)}
    with running_server(data, data / "server-runaway.log", production=True, environment=environment) as ours:
        host, port = ours.url.removeprefix("http://").rsplit(":", 1)

        def get(path: str, source: str = "127.0.0.1") -> tuple[int, float]:
            connection = http.client.HTTPConnection(host, int(port), timeout=60, source_address=(source, 0))
            started = time.monotonic()
            try:
                connection.request("GET", path, headers=ACCEPT)
                response = connection.getresponse()
                response.read()
                return response.status, time.monotonic() - started
            finally:
                connection.close()

        short = "/sparql?query=" + urllib.parse.quote(SHORT % "map-00042")
        for _ in range(8):
            get(short)
        time.sleep(1.5)  # every worker has finished starting
        app = ours.pid  # uvicorn's one process holds the knowledge base
        memory_before = rss_mib(app), sum(rss_mib(pid) for pid in query_workers(app))
        outcome = {}
        thread = threading.Thread(target=lambda: outcome.update(
            zip(("status", "elapsed"), get("/sparql?query=" + urllib.parse.quote(RUNAWAY)))))
        thread.start()
        time.sleep(0.3)
        during = {"short query": [], "/healthz": []}
        while thread.is_alive():  # another client: the runaway's own waits for its share
            during["short query"].append(get(short, OTHER_CLIENT)[1])
            during["/healthz"].append(get("/healthz", OTHER_CLIENT)[1])
            time.sleep(0.02)
        thread.join()
        time.sleep(1.5)  # the replacement worker has started
        memory_after = rss_mib(app), sum(rss_mib(pid) for pid in query_workers(app))
    print(f"runaway query: answered {outcome['status']} after {outcome['elapsed']:.2f} s "
          f"(time limit {limit:g} s)")
    for name, values in during.items():
        print(f"  {name} meanwhile: median {1000 * statistics.median(values):.1f} ms, "
              f"max {1000 * max(values):.1f} ms ({len(values)} requests)")
    print(f"  memory: server process {memory_before[0]:.0f} -> {memory_after[0]:.0f} MiB, "
          f"query workers {memory_before[1]:.0f} -> {memory_after[1]:.0f} MiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--data", type=Path, help="data directory to keep between runs")
    arguments = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        data = arguments.data or Path(scratch) / "data"
        data.mkdir(parents=True, exist_ok=True)
        copy = prepare(data)
        throughput(data, copy, arguments.runs, arguments.seconds, arguments.clients)
        runaway(data)


if __name__ == "__main__":
    main()
