"""/healthz while an OctoMap is fused in a bounded child. Run by hand:
python benchmarks/bounded_octomaps.py

Over a real server (``roboearth serve``, environment ``campus`` = fr_campus.bt), prints:
- the median /healthz answer time with the server idle, and while fr_campus-sized updates
  are fused (a tenth of fr_campus's leaves negated; and fr_campus.bt itself, every leaf),
  each fusion's time and the ratio of the medians (goal: near 1x: the fusion holds no
  lock and not the server's GIL);
- the peak private memory of the fusing child (what ROBOEARTH_OCTOMAP_MEMORY_LIMIT is
  sized from).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

import numpy as np  # noqa: E402

from kb.bounded import private_mib  # noqa: E402
from kb.mapping.octomap import OctoMap, read_octomap, write_bt  # noqa: E402
from tests.live_server import description_children, running_server  # noqa: E402
from tests.service_client import multipart  # noqa: E402

SHARED = Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))


def healthz(url: str) -> float:
    start = time.perf_counter()
    with urllib.request.urlopen(url + "/healthz", timeout=120) as response:
        response.read()
    return time.perf_counter() - start


def merge(url: str, token: str, update: bytes) -> int:
    body, content_type = multipart({}, {"octomap": ("update.bt", update)})
    request = urllib.request.Request(url + "/api/environments/campus/octomap-updates", data=body, method="POST",
                                     headers={"Content-Type": content_type, "Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(request, timeout=600) as response:
        json.loads(response.read())
        return response.status


def while_fusing(server, token: str, update: bytes) -> tuple[list[float], float, float]:
    """/healthz times while ``update`` is fused, the fusion's time and the child's peak MiB."""
    done = threading.Event()
    peak = [0.0]

    def watch():
        while not done.is_set():
            for child in description_children(server.pid):
                peak[0] = max(peak[0], private_mib(child))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch)
    watcher.start()
    times: list[float] = []
    start = time.perf_counter()
    work = threading.Thread(target=lambda: (merge(server.url, token, update), done.set()))
    work.start()
    while not done.is_set():
        times.append(healthz(server.url))
        time.sleep(0.02)
    elapsed = time.perf_counter() - start
    work.join()
    watcher.join()
    return times, elapsed, peak[0]


def main() -> None:
    from kb.knowledge import KnowledgeBase
    from kb.service.environments import register_environment
    from kb.settings import Settings

    campus = (SHARED / "octomaps" / "fr_campus.bt").read_bytes()
    tree = read_octomap(campus)
    rows = np.sort(np.random.default_rng(13).choice(tree.leaf_count, tree.leaf_count // 10, replace=False))
    tenth = write_bt(OctoMap(resolution=tree.resolution, tree_type=tree.tree_type, origin=tree.origin[rows],
                             size=tree.size[rows], log_odds=-tree.log_odds[rows]))
    with tempfile.TemporaryDirectory() as root:
        data = Path(root) / "data"
        knowledge_base = KnowledgeBase(Settings.load({"data": str(data)}, environ={}))
        try:
            register_environment(knowledge_base, "campus", octomap=campus)
            token = knowledge_base.tokens.create("bench")
        finally:
            knowledge_base.close()
        with running_server(data, Path(root) / "serve.log") as server:
            for _ in range(5):
                healthz(server.url)
            idle = [healthz(server.url) for _ in range(40)]
            print(f"/healthz idle: median {statistics.median(idle) * 1000:.1f} ms ({len(idle)} requests)")
            for name, update in (("a tenth of fr_campus, negated", tenth), ("fr_campus.bt into itself", campus)):
                times, elapsed, peak = while_fusing(server, token, update)
                print(f"/healthz while fusing {name}: median {statistics.median(times) * 1000:.1f} ms, "
                      f"max {max(times) * 1000:.0f} ms ({len(times)} requests during the {elapsed:.1f} s "
                      f"fusion); ratio to idle {statistics.median(times) / statistics.median(idle):.2f}x; "
                      f"the child's peak private memory {peak:.0f} MiB")


if __name__ == "__main__":
    main()
