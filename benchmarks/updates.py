"""Figures of a changing world (issue 13). Run by hand: python benchmarks/updates.py

Prints:
- fusing an update that holds 10 % of fr_campus.bt's leaves (chosen at random, each
  with its log-odds negated: the robot saw those places the other way), in-process with
  kb.mapping.fusion, against pyoctomap doing the same fusion (updateNode on every finest
  voxel of every update leaf, then updateInnerOccupancy; its non-lazy updateNode prunes
  on the way, so no prune pass is timed for it): medians of 3 runs, and the ratio (goal
  at most 0.5x);
- over a real server (roboearth serve, geb079.bt, the PR2's maps served): the time from
  an update's answer to its octomap.revised event and to the first map.generated event
  on an SSE stream held open (median of 5);
- webhook deliveries per second to a receiver on loopback (200 events, one subscription).
"""

from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

import numpy as np  # noqa: E402

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.mapping.fusion import fuse_log_odds  # noqa: E402
from kb.mapping.octomap import octomap_from_voxels, read_octomap, write_bt  # noqa: E402
from kb.settings import Settings  # noqa: E402

SHARED = Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))


def fusion_figures(runs: int = 3) -> tuple[float, float]:
    import pyoctomap

    sys.path.insert(0, str(REPOSITORY / "tests"))
    from octomap_reference import leaf_voxels

    path = SHARED / "octomaps" / "fr_campus.bt"
    tree = read_octomap(path.read_bytes())
    rows = np.random.default_rng(13).choice(tree.leaf_count, tree.leaf_count // 10, replace=False)
    origin, size, log_odds = tree.origin[rows], tree.size[rows], -tree.log_odds[rows]
    fuse_log_odds(tree, origin[:10], size[:10], log_odds[:10])  # compile the kernels first
    ours = []
    for _ in range(runs):
        start = time.perf_counter()
        fuse_log_odds(tree, origin, size, log_odds)
        ours.append(time.perf_counter() - start)
    groups = [(float(value), (leaf_voxels(origin[log_odds == value], size[log_odds == value]) + 0.5)
               * tree.resolution) for value in np.unique(log_odds)]
    theirs = []
    for _ in range(runs):
        reference = pyoctomap.OcTree(tree.resolution)
        assert reference.readBinary(str(path))
        start = time.perf_counter()
        for value, centres in groups:
            reference.updateNodes(centres, value)
        reference.updateInnerOccupancy()
        theirs.append(time.perf_counter() - start)
        del reference
    return statistics.median(ours), statistics.median(theirs)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _request(url: str, body: bytes | None = None, headers: dict | None = None) -> bytes:
    import urllib.request

    request = urllib.request.Request(url, data=body, headers=headers or {})
    with urllib.request.urlopen(request, timeout=120) as answer:
        return answer.read()


def latency_figures(runs: int = 5) -> tuple[float, float]:
    sys.path.insert(0, str(REPOSITORY))
    from kb.service.demo import hospital_room_voxels  # noqa: F401 - the package must import
    from tests.service_client import multipart

    folder = Path(tempfile.mkdtemp())
    data = folder / "data"
    launcher = "import sys; from server.cli import main; sys.exit(main())"
    token = subprocess.run([sys.executable, "-c", launcher, "token", "create", "bench", "--data", str(data)],
                           capture_output=True, text=True, check=True, cwd=REPOSITORY).stdout.strip()
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY), "ROBOEARTH_EVENT_POLL_INTERVAL": "0.05"}
    server = subprocess.Popen([sys.executable, "-c", launcher, "serve", "--data", str(data), "--port", str(port)],
                              cwd=REPOSITORY, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {token}"}
    try:
        for _ in range(600):
            try:
                _request(url + "/healthz")
                break
            except OSError:
                time.sleep(0.1)
        geb079 = (SHARED / "octomaps" / "geb079.bt").read_bytes()
        body, kind = multipart({"uid": "geb079"}, {"octomap": ("geb079.bt", geb079)})
        _request(url + "/api/environments", body, {**auth, "Content-Type": kind})
        pr2 = (SHARED / "srdl" / "knowrob_indigo" / "PR2.owl").read_bytes()
        body, kind = multipart({"uid": "pr2"}, {"description": ("PR2.owl", pr2)})
        _request(url + "/api/robots", body, {**auth, "Content-Type": kind})
        decoded = read_octomap(geb079)
        revised, generated = [], []
        for run in range(runs):
            # The previous run's maps are all remade first: its events are not this one's.
            while True:
                counts = json.loads(_request(url + "/api/environments/geb079/remaking"))["counts"]
                if counts["pending"] == 0 and counts["running"] == 0:
                    break
                time.sleep(0.05)
            _request(url + "/api/map-requests", json.dumps({"environment": "geb079", "robot": "pr2"}).encode(),
                     {"Content-Type": "application/json"})
            stream = socket.create_connection(("127.0.0.1", port), timeout=60)
            stream.sendall(b"GET /api/events?environment=geb079 HTTP/1.1\r\nHost: x\r\n\r\n")
            seen: dict[str, float] = {}
            started = threading.Event()

            def read(stream=stream, seen=seen, started=started):
                buffer = b""
                while "map.generated" not in seen:
                    chunk = stream.recv(65536)
                    if not chunk:
                        return
                    buffer += chunk
                    if b": events after" in buffer:
                        started.set()
                    for kind in ("octomap.revised", "map.generated"):
                        if f"event: {kind}".encode() in buffer and kind not in seen:
                            seen[kind] = time.perf_counter()

            reader = threading.Thread(target=read, daemon=True)
            reader.start()
            assert started.wait(120), "the event stream did not start"
            # A box appears at the laser's height, somewhere new each run.
            box = np.zeros((8, 8, 8), bool)
            corner = (int(decoded.origin[:, 0].min()) + 40 + 16 * run, 0, 0)
            update = write_bt(octomap_from_voxels(box | True, box, decoded.resolution, corner))
            body, kind = multipart({}, {"octomap": ("box.bt", update)})
            _request(url + "/api/environments/geb079/octomap-updates", body, {**auth, "Content-Type": kind})
            answered = time.perf_counter()
            reader.join(60)
            stream.close()
            revised.append(seen["octomap.revised"] - answered)
            generated.append(seen["map.generated"] - answered)
        return statistics.median(revised), statistics.median(generated)
    finally:
        server.terminate()
        server.wait(30)


def delivery_figure(events: int = 200) -> float:
    from kb.mapping.octomap import OctoMap as _  # noqa: F401
    from kb.service.environments import register_environment
    from kb.service.events import event_graphs
    from kb.service.webhooks import create_subscription, list_deliveries, send_due_deliveries
    from tests.test_changing_world_e2e import Receiver

    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = KnowledgeBase(Settings.load({"data": folder, "webhook_allow_private": True},
                                                     environ={}), in_memory=True)
        register_environment(knowledge_base, "room", description=b"@prefix x: <http://x/> . x:a x:b x:c .")
        receiver = Receiver()
        try:
            made = create_subscription(knowledge_base, {"url": receiver.url}, "bench")
            environment = knowledge_base.iri("environments", "room")
            for number in range(events):
                with knowledge_base.writing:
                    knowledge_base.store.replace_graphs(event_graphs(
                        knowledge_base, "octomap.revised", environment, {"revision": str(number)}))
            start = time.perf_counter()
            while len(receiver.received) < events:
                send_due_deliveries(knowledge_base, limit=events)
            elapsed = time.perf_counter() - start
            assert all(d["state"] == "delivered" for d in list_deliveries(knowledge_base, made["id"]))
            return events / elapsed
        finally:
            receiver.close()
            knowledge_base.close()


def main() -> None:
    ours, theirs = fusion_figures()
    print(f"fusion of 10 % of fr_campus.bt's leaves: ours {ours * 1000:.0f} ms, pyoctomap "
          f"{theirs * 1000:.0f} ms, ratio {ours / theirs:.2f}x (goal <= 0.5x)", flush=True)
    revised, generated = latency_figures()
    print(f"update answered -> octomap.revised on SSE: {revised * 1000:.0f} ms; "
          f"-> first map.generated (remade map stored) on SSE: {generated * 1000:.0f} ms (median of 5)")
    print(f"webhook deliveries: {delivery_figure():.0f} per second (one receiver on loopback)")


if __name__ == "__main__":
    main()
