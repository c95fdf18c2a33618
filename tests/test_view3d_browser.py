"""The 3D view in a real headless Chromium (Debian's, WebGL through SwiftShader).

The demo room, geb079.bt and fr_campus.bt are drawn without console errors on a canvas
that is not blank (screenshots in tests/screenshots/); a localization map's slab lies at
the laser's height, read back from the scene through the page's window hook; without
WebGL the page says so. benchmarks/pages.py prints the time to the first frame.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import shared_file
from tests.service_client import ServiceServer, cli

CHROMIUM = os.environ.get("ROBOEARTH_CHROMIUM", "/usr/bin/chromium")
SCREENSHOTS = Path(__file__).resolve().parent / "screenshots"
BACKGROUND = (0xF4, 0xF6, 0xF8)
#: Chromium flags for WebGL without a GPU (SwiftShader, which Chromium only offers for
#: WebGL when told it may).
WEBGL_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              "--disable-quic", "--no-first-run", "--disable-background-networking",
              "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists() and os.environ.get("ROBOEARTH_REQUIRE_SHARED") != "1",
    reason=f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run installs it)")


@pytest.fixture(scope="module")
def stocked_server(tmp_path_factory):
    """A demo server with geb079 and fr_campus uploaded and the demo robot's maps made."""
    data = tmp_path_factory.mktemp("view3d") / "data"
    token = cli("token", "create", "viewer", "--data", str(data)).strip()
    with ServiceServer(data, "--demo") as server:
        for uid, name in (("geb079", "geb079.bt"), ("fr-campus", "fr_campus.bt")):
            status, body = server.upload("/api/environments", {"uid": uid},
                                         {"octomap": (name, shared_file(f"octomaps/{name}").read_bytes())},
                                         token)
            assert status == 201, body
        status, answer = server.json("POST", "/api/map-requests",
                                     {"environment": "demo-hospital-room", "robot": "demo-rover"})
        assert status == 200, answer
        server.maps = {entry["kind"]: entry for entry in answer["maps"]}
        server.laser_height = answer["laser"]["height"]
        yield server


@pytest.fixture(scope="module")
def playwright():
    playwright_api = pytest.importorskip("playwright.sync_api")
    with playwright_api.sync_playwright() as running:
        yield running


@pytest.fixture(scope="module")
def browser(playwright):
    launched = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=WEBGL_ARGS)
    yield launched
    launched.close()


def open_view(browser, url: str, shot: str):
    """Open ``url``, wait for the view's first frame; return (page hook, canvas pixels)."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda message: message.type == "error" and errors.append(message.text))
    page.on("pageerror", lambda error: errors.append(str(error)))
    response = page.goto(url, wait_until="load")
    assert response is not None and response.status == 200
    page.wait_for_function("window.roboearthView && window.roboearthView.ready", timeout=60_000)
    hook = page.evaluate("""() => { const v = window.roboearthView;
        return {webgl: v.webgl, error: v.error || null, boxes: v.boxes, depth: v.depth,
                slabs: v.slabs, status: document.querySelector('.view3d-status').textContent}; }""")
    assert errors == [], f"{url}: {errors}"
    assert hook["error"] is None, hook
    canvas = page.locator(".view3d canvas")
    pixels = None
    if canvas.count():
        png = canvas.screenshot()
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        (SCREENSHOTS / f"{shot}.png").write_bytes(png)
        pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.int16)
    context.close()
    return hook, pixels


def drawn_fraction(pixels: np.ndarray) -> float:
    """Share of the canvas that is not the background colour."""
    return float((np.abs(pixels - np.array(BACKGROUND)).sum(axis=2) > 24).mean())


@pytest.mark.parametrize("uid, shot", [("demo-hospital-room", "view3d-demo-room"),
                                       ("geb079", "view3d-geb079"),
                                       ("fr-campus", "view3d-fr-campus")])
def test_an_environments_octomap_is_drawn_in_3d(stocked_server, browser, uid, shot):
    hook, pixels = open_view(browser, f"{stocked_server.url}/environments/{uid}", shot)
    assert hook["webgl"] and hook["boxes"] > 100
    assert drawn_fraction(pixels) > 0.03, f"{uid}: the canvas is (nearly) blank"
    assert "occupied boxes" in hook["status"]


def test_a_localization_maps_slab_lies_at_the_lasers_height(stocked_server, browser):
    localization = stocked_server.maps["localization"]
    hook, pixels = open_view(browser, f"{stocked_server.url}/maps/{localization['id']}",
                             "view3d-localization-slab")
    (slab,) = hook["slabs"]
    assert slab["kind"] == "localization" and slab["robots"] == ["demo-rover"]
    assert slab["minZ"] <= stocked_server.laser_height < slab["maxZ"]
    assert slab["maxZ"] - slab["minZ"] == pytest.approx(localization["parameters"]["resolution"], abs=1e-6)
    assert drawn_fraction(pixels) > 0.03

    navigation = stocked_server.maps["navigation"]
    hook, _ = open_view(browser, f"{stocked_server.url}/maps/{navigation['id']}", "view3d-navigation-band")
    (band,) = hook["slabs"]
    assert band["kind"] == "navigation"
    assert band["minZ"] == pytest.approx(navigation["parameters"]["min_z"], abs=1e-6)
    assert band["maxZ"] == pytest.approx(navigation["parameters"]["max_z"], abs=1e-6)


def test_without_webgl_the_page_says_so(stocked_server, playwright):
    launched = playwright.chromium.launch(executable_path=CHROMIUM, headless=True,
                                          args=["--no-sandbox", "--disable-3d-apis"])
    try:
        hook, pixels = open_view(launched, f"{stocked_server.url}/environments/demo-hospital-room",
                                 "view3d-no-webgl")
    finally:
        launched.close()
    assert hook["webgl"] is False and pixels is None
    assert "no WebGL" in hook["status"]


def test_the_voxel_route_is_compact_and_cached(stocked_server):
    from kb.mapping.voxels import decode_voxels
    import gzip

    octomap_id = json.loads(stocked_server.get("/api/environments/geb079"))["octomap"]["id"]
    status, headers, body = stocked_server.request("GET", f"/api/maps/{octomap_id}/voxels?max_boxes=5000",
                                                   headers={"Accept-Encoding": "gzip"})
    assert status == 200 and headers["Content-Encoding"] == "gzip"
    voxels = decode_voxels(gzip.decompress(body))
    assert 0 < voxels["occupied"] <= 5000 and voxels["free"] == 0 and voxels["depth"] < 16
    status, _, _ = stocked_server.request("GET", f"/api/maps/{octomap_id}/voxels?max_boxes=5000",
                                          headers={"If-None-Match": headers["ETag"]})
    assert status == 304
    status, _, body = stocked_server.request("GET", f"/api/maps/{octomap_id}/voxels?max_boxes=0")
    assert status == 400
