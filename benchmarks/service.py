"""Figures of the map service (issue 5). Run by hand: python benchmarks/service.py

Prints, each the median of 5 runs:
- the first request for the PR2 on geb079.bt (both maps generated), in server time;
- the suitable-map lookup with 10 and with 10,000 stored maps (it must stay flat);
- cached map requests over HTTP on loopback, 8 concurrent clients for 20 s (wrk
  against the production server (uvicorn serving server.asgi, one process), as README says to run
  production): requests/s and median latency.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from rdflib import Literal, URIRef  # noqa: E402
from rdflib.namespace import PROV  # noqa: E402

from kb.service.environments import register_environment  # noqa: E402
from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.literals import double, integer  # noqa: E402
from kb.service.robots import register_robot  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.settings import Settings  # noqa: E402
from tests.live_server import PRODUCTION_OPTIONS  # noqa: E402
from kb.vocab import RE  # noqa: E402

SHARED = Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))
RUNS = 5


def stocked(folder: Path) -> KnowledgeBase:
    knowledge_base = KnowledgeBase(Settings.load({"data": str(folder)}, environ={}))
    register_environment(knowledge_base, "geb079", octomap=(SHARED / "octomaps/geb079.bt").read_bytes())
    register_robot(knowledge_base, "pr2", (SHARED / "srdl/knowrob_indigo/PR2.owl").read_bytes(), "PR2.owl")
    return knowledge_base


def first_request() -> float:
    times = []
    for _ in range(RUNS):
        with tempfile.TemporaryDirectory() as folder:
            knowledge_base = stocked(Path(folder))
            start = time.perf_counter()
            answer = map_service(knowledge_base).request(MapRequest(environment="geb079", robot="pr2"))
            times.append(time.perf_counter() - start)
            assert sum(entry["generated"] for entry in answer["maps"]) == 2
            knowledge_base.close()
    return statistics.median(times)


def lookup(count: int) -> float:
    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = KnowledgeBase(Settings.load({"data": folder}, environ={}))
        octomap = URIRef(knowledge_base.iri("maps", "octomap0"))
        graphs = {}
        for index in range(count):
            iri = URIRef(knowledge_base.iri("maps", f"m{index}"))
            graphs[str(iri)] = [(iri, PROV.wasDerivedFrom, octomap), (iri, RE.mapKind, Literal("localization")),
                                (iri, RE.minLayer, integer(index)), (iri, RE.maxLayer, integer(index)),
                                (iri, RE.occupancyThreshold, double(0.5))]
            if len(graphs) == 1000:
                knowledge_base.store.replace_graphs(graphs)
                graphs = {}
        if graphs:
            knowledge_base.store.replace_graphs(graphs)
        service = map_service(knowledge_base)
        times = []
        for run in range(RUNS * 20):
            layer = (run * 7919) % count
            start = time.perf_counter()
            found = service.find_suitable(str(octomap), "localization", layer, layer)
            times.append(time.perf_counter() - start)
            assert found == [f"m{layer}"]
        knowledge_base.close()
    return statistics.median(times)


WRK_SCRIPT = """
wrk.method = "POST"
wrk.body = '{"environment": "geb079", "robot": "pr2"}'
wrk.headers["Content-Type"] = "application/json"
"""


def cached_http(seconds: int) -> tuple[float, float]:
    if shutil.which("wrk") is None:
        raise SystemExit("wrk is needed for the HTTP figure: apt-get install wrk")
    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = stocked(Path(folder))
        map_service(knowledge_base).request(MapRequest(environment="geb079", robot="pr2"))
        knowledge_base.close()
        port = 5871
        server = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", *PRODUCTION_OPTIONS, "--host", "127.0.0.1",
             "--port", str(port), "--log-level", "warning", "server.asgi:create_asgi_app"],
            cwd=REPOSITORY, env={**os.environ, "ROBOEARTH_DATA": folder})
        try:
            _wait(f"http://127.0.0.1:{port}/healthz")
            script = Path(folder) / "post.lua"
            script.write_text(WRK_SCRIPT)
            rates, medians = [], []
            for _ in range(RUNS):
                output = subprocess.run(["wrk", "-t", "2", "-c", "8", "-d", f"{seconds}s", "--latency",
                                         "-s", str(script), f"http://127.0.0.1:{port}/api/map-requests"],
                                        capture_output=True, text=True, check=True).stdout
                if "Non-2xx" in output:
                    raise SystemExit("cached requests failed:\n" + output)
                rates.append(float(re.search(r"Requests/sec:\s+([\d.]+)", output).group(1)))
                medians.append(_milliseconds(re.search(r"50%\s+([\d.]+\w+)", output).group(1)))
        finally:
            server.terminate()
            server.wait(timeout=20)
    return statistics.median(rates), statistics.median(medians)


def _milliseconds(text: str) -> float:
    value, unit = re.match(r"([\d.]+)(\w+)", text).groups()
    return float(value) * {"us": 0.001, "ms": 1.0, "s": 1000.0}[unit]


def _wait(url: str) -> None:
    import urllib.request

    deadline = time.monotonic() + 60
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).read()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=int, default=20, help="duration of each HTTP load run")
    arguments = parser.parse_args()
    print(f"first request, PR2 on geb079.bt, both maps generated: {first_request() * 1000:.1f} ms "
          f"(median of {RUNS}; goal < 150 ms)")
    small, large = lookup(10), lookup(10_000)
    print(f"suitable-map lookup:    10 maps {small * 1000:.3f} ms, 10,000 maps {large * 1000:.3f} ms "
          f"(ratio {large / small:.2f}; goal: flat)")
    rate, median = cached_http(arguments.seconds)
    print(f"cached map requests over HTTP, 8 clients x {arguments.seconds} s: {rate:.0f} requests/s, "
          f"median latency {median:.2f} ms (median of {RUNS}; goal >= 500/s and < 10 ms)")


if __name__ == "__main__":
    main()
