"""Server time of every web page on the demo data (issue 7). Run by hand: python benchmarks/pages.py

Each page is rendered through the application (no network), median of 5 after one warm-up
request; the goal is under 200 ms each.
"""

from __future__ import annotations

import re
import statistics
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.settings import Settings  # noqa: E402
from server.app import create_app  # noqa: E402

RUNS = 5


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = KnowledgeBase(Settings.load({"data": folder}, environ={}))
        seed_demo(knowledge_base)
        client = create_app({"KNOWLEDGE_BASE": knowledge_base}).test_client()
        form = {"environment": DEMO_ENVIRONMENT, "robot": DEMO_ROBOT, "joints": ""}
        answer = client.post("/request", data=form).data
        localization, navigation = re.findall(rb'/maps/([0-9a-f]{32})"', answer)[:2]
        example = knowledge_base.named_query("maps").text
        pages = [("GET", "/", None), ("GET", "/environments", None),
                 ("GET", f"/environments/{DEMO_ENVIRONMENT}", None), ("GET", "/robots", None),
                 ("GET", f"/robots/{DEMO_ROBOT}", None), ("GET", f"/maps/{localization.decode()}", None),
                 ("POST", "/request", form),
                 ("GET", f"/difference/{localization.decode()}/{navigation.decode()}.png", None),
                 ("GET", "/query?query=" + urllib.parse.quote(example), None), ("GET", "/validate", None)]
        worst = 0.0
        for method, path, data in pages:
            times = []
            for run in range(RUNS + 1):
                start = time.perf_counter()
                response = client.open(path, method=method, data=data)
                elapsed = time.perf_counter() - start
                assert response.status_code == 200, (path, response.status_code)
                if run:
                    times.append(elapsed)
            median = statistics.median(times) * 1000
            worst = max(worst, median)
            print(f"{method:4} {path[:60]:60} {median:7.1f} ms")
        print(f"slowest page: {worst:.1f} ms (median of {RUNS}; goal < 200 ms)")
        knowledge_base.close()


if __name__ == "__main__":
    main()
