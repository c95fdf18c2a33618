"""Files on a folder against files on S3 (a SeaweedFS cluster on loopback: one master, two
volume servers, replication 001, the S3 gateway, as the tests start it).
Run by hand: python benchmarks/blobs.py [--runs 5]

Prints, each the median of several runs, with the ratio S3 / folder measured in the same run:
- put throughput (MB/s) of 32 new blobs of 256 KiB, one at a time and as put_many;
- get throughput (MB/s) of the same blobs, read back and hash-checked;
- the download of a map file over HTTP through the service (uvicorn, one process, as
  README says to run production): fr_campus.bt (2.1 MB, streamed in chunks) and a
  localization map's PGM, median latency of 30 downloads each.
"""

from __future__ import annotations

import argparse
import http.client
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.blobs import open_blob_store  # noqa: E402
from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.service.environments import register_environment  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.service.robots import register_robot  # noqa: E402
from kb.settings import Settings  # noqa: E402
from tests.live_server import running_server  # noqa: E402
from tests.robots_for_tests import mobile_robot_urdf  # noqa: E402
from tests.seaweedfs import BUCKET, seaweed_cluster  # noqa: E402

SHARED = Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))
BLOB_BYTES = 256 * 1024
BLOBS = 32
DOWNLOADS = 30


def throughput(settings: Settings, runs: int) -> dict[str, float]:
    """MB/s of put, put_many and get, each the median of ``runs`` rounds of new blobs."""
    store = open_blob_store(settings)
    figures: dict[str, list[float]] = {"put": [], "put_many": [], "get": []}
    megabytes = BLOBS * BLOB_BYTES / 1e6
    for _ in range(runs):
        singles = [os.urandom(BLOB_BYTES) for _ in range(BLOBS)]
        start = time.perf_counter()
        digests = [store.put(blob) for blob in singles]
        figures["put"].append(megabytes / (time.perf_counter() - start))
        batch = [os.urandom(BLOB_BYTES) for _ in range(BLOBS)]
        start = time.perf_counter()
        store.put_many(batch)
        figures["put_many"].append(megabytes / (time.perf_counter() - start))
        start = time.perf_counter()
        for digest in digests:
            store.get(digest)
        figures["get"].append(megabytes / (time.perf_counter() - start))
    return {name: statistics.median(values) for name, values in figures.items()}


def stocked(settings: Settings) -> dict[str, str]:
    """fr_campus and geb079 with maps for a small robot: the download paths to time."""
    knowledge_base = KnowledgeBase(settings)
    try:
        campus = register_environment(knowledge_base, "campus",
                                      octomap=(SHARED / "octomaps/fr_campus.bt").read_bytes())
        register_environment(knowledge_base, "geb079", octomap=(SHARED / "octomaps/geb079.bt").read_bytes())
        register_robot(knowledge_base, "scout", mobile_robot_urdf("scout", 0.30, 1.2), "scout.urdf")
        answer = map_service(knowledge_base).request(MapRequest(environment="geb079", robot="scout"))
    finally:
        knowledge_base.close()
    localization = next(entry for entry in answer["maps"] if entry["kind"] == "localization")
    return {"fr_campus.bt": campus["octomap"]["links"]["bt"], "localization .pgm": localization["links"]["pgm"]}


def download_latency(settings: Settings, environment: dict[str, str], scratch: Path) -> dict[str, float]:
    """Median milliseconds of a whole download of each map file over HTTP, one connection."""
    links = stocked(settings)
    server_env = {**environment, "ROBOEARTH_BLOBS": settings.blobs,
                  "ROBOEARTH_S3_ENDPOINT_URL": settings.s3_endpoint_url}
    figures = {}
    with running_server(Path(settings.data), scratch / f"server-{time.monotonic_ns()}.log",
                        environment=server_env, production=True) as server:
        host, port = server.url.removeprefix("http://").split(":")
        connection = http.client.HTTPConnection(host, int(port), timeout=60)
        for name, link in links.items():
            times = []
            for _ in range(DOWNLOADS + 3):
                start = time.perf_counter()
                connection.request("GET", link)
                response = connection.getresponse()
                body = response.read()
                times.append(time.perf_counter() - start)
                assert response.status == 200 and len(body) == int(response.headers["Content-Length"])
            figures[name] = statistics.median(times[3:]) * 1000  # the first ones warm up
        connection.close()
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    arguments = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch_name:
        scratch = Path(scratch_name)
        with seaweed_cluster(scratch / "seaweedfs") as cluster:
            cluster.create_bucket()
            os.environ.update(cluster.environment)
            folder = Settings.load({"data": str(scratch / "folder")}, environ={})
            s3 = Settings.load({"data": str(scratch / "s3"), "blobs": f"s3://{BUCKET}/bench",
                                "s3_endpoint_url": cluster.endpoint_url}, environ={})
            rates = {"folder": throughput(folder, arguments.runs), "s3": throughput(s3, arguments.runs)}
            latency = {"folder": download_latency(folder, {}, scratch),
                       "s3": download_latency(s3, cluster.environment, scratch)}
    print(f"blobs of {BLOB_BYTES // 1024} KiB, {BLOBS} a round, median of {arguments.runs} rounds")
    print(f"{'':<34}{'folder':>10}{'S3':>10}{'S3/folder':>11}")
    for name in ("put", "put_many", "get"):
        print(f"{name + ' MB/s':<34}{rates['folder'][name]:>10.1f}{rates['s3'][name]:>10.1f}"
              f"{rates['s3'][name] / rates['folder'][name]:>11.2f}")
    for name in latency["folder"]:
        print(f"{'download ' + name + ' ms (HTTP)':<34}{latency['folder'][name]:>10.2f}"
              f"{latency['s3'][name]:>10.2f}{latency['s3'][name] / latency['folder'][name]:>11.2f}")


if __name__ == "__main__":
    main()
