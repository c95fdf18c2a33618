"""Server time of every web page on the demo data (issue 7), and the 3D view's first frame.

Run by hand: python benchmarks/pages.py [--no-browser]

Each page is rendered through the application (no network), median of 5 after one warm-up
request; the goal is under 200 ms each. Then, on a real server (``roboearth serve
--demo`` with geb079.bt and fr_campus.bt uploaded) in headless Debian Chromium with
WebGL through SwiftShader, the time from navigation start to the 3D view's first frame
(``window.roboearthView.firstFrameMs``) of each environment page: the first visit (the
server decodes and cuts the map) and the median of 3 later ones; the goal for
fr_campus.bt is within 3 s.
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


def first_frames() -> None:
    from playwright.sync_api import sync_playwright

    from tests.conftest import shared_file
    from tests.service_client import ServiceServer, cli
    from tests.test_view3d_browser import CHROMIUM, WEBGL_ARGS

    with tempfile.TemporaryDirectory() as folder:
        data = Path(folder) / "data"
        token = cli("token", "create", "bench", "--data", str(data)).strip()
        with ServiceServer(data, "--demo") as server, sync_playwright() as playwright:
            for uid, name in (("geb079", "geb079.bt"), ("fr-campus", "fr_campus.bt")):
                status, body = server.upload("/api/environments", {"uid": uid},
                                             {"octomap": (name, shared_file(f"octomaps/{name}").read_bytes())},
                                             token)
                assert status == 201, body
            browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=WEBGL_ARGS)
            for uid in (DEMO_ENVIRONMENT, "geb079", "fr-campus"):
                times = []
                for _ in range(RUNS - 1):
                    context = browser.new_context(viewport={"width": 1280, "height": 1000})
                    page = context.new_page()
                    page.goto(f"{server.url}/environments/{uid}", wait_until="commit")
                    page.wait_for_function("window.roboearthView && window.roboearthView.ready",
                                           timeout=120_000)
                    times.append(page.evaluate("window.roboearthView.firstFrameMs"))
                    context.close()
                later = statistics.median(times[1:])
                print(f"3D view of {uid:20} first frame: first visit {times[0]:7.0f} ms, "
                      f"later visits {later:7.0f} ms (median of {len(times) - 1})")
            browser.close()


if __name__ == "__main__":
    main()
    if "--no-browser" not in sys.argv:
        first_frames()
