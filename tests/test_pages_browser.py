"""The web pages in a real headless Chromium (Debian's), against a real demo server.

Every page loads without console errors, map previews render, an example query runs, the
request form shows both maps, and the validation page reports on a broken file.
Screenshots of the main pages go to tests/screenshots/ (named in README.md).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from tests.conftest import REPOSITORY
from tests.service_client import ServiceServer

CHROMIUM = os.environ.get("ROBOEARTH_CHROMIUM", "/usr/bin/chromium")
SCREENSHOTS = REPOSITORY / "tests" / "screenshots"

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists() and os.environ.get("ROBOEARTH_REQUIRE_SHARED") != "1",
    reason=f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run installs it)")


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    data = tmp_path_factory.mktemp("browser") / "data"
    with ServiceServer(data, "--demo") as server:
        yield server


@pytest.fixture(scope="module")
def browser():
    playwright_api = pytest.importorskip("playwright.sync_api")
    with playwright_api.sync_playwright() as playwright:
        launched = playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True,
            args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"])
        yield launched
        launched.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    opened = context.new_page()
    opened.console_errors = []
    opened.on("console", lambda message: message.type == "error" and opened.console_errors.append(message.text))
    opened.on("pageerror", lambda error: opened.console_errors.append(str(error)))
    yield opened
    context.close()


def visit(page, url: str, shot: str | None = None):
    response = page.goto(url, wait_until="load")
    assert response is not None and response.status == 200, f"{url}: {response and response.status}"
    if shot:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / f"{shot}.png"), full_page=True)
    assert page.console_errors == [], f"{url}: {page.console_errors}"


def images_render(page) -> list[int]:
    return page.eval_on_selector_all("img.preview", "images => images.map(i => i.complete ? i.naturalWidth : 0)")


def test_the_request_form_shows_both_maps_for_the_demo_robot(demo_server, page):
    visit(page, demo_server.url + "/request")
    page.select_option("#environment", "demo-hospital-room")
    page.select_option("#robot", "demo-rover")
    page.click("button[type=submit]")
    page.wait_for_load_state("load")
    assert page.locator("img.preview").count() == 3
    widths = images_render(page)
    assert len(widths) == 3 and all(width > 0 for width in widths)
    assert "localization map" in page.inner_text("main") and "navigation map" in page.inner_text("main")
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "request.png"), full_page=True)
    assert page.console_errors == []


def test_every_page_loads_and_its_previews_render(demo_server, page):
    visit(page, demo_server.url + "/request")
    page.click("button[type=submit]")  # make sure the demo maps exist
    page.wait_for_load_state("load")
    visit(page, demo_server.url + "/", "home")
    visit(page, demo_server.url + "/environments", "environments")
    visit(page, demo_server.url + "/environments/demo-hospital-room", "environment")
    widths = images_render(page)
    assert widths and all(width > 0 for width in widths)
    map_link = page.locator("div.card h3 a").first.get_attribute("href")
    visit(page, demo_server.url + "/robots", "robots")
    visit(page, demo_server.url + "/robots/demo-rover", "robot")
    assert "base_laser_link" in page.inner_text("main")
    visit(page, demo_server.url + map_link, "map")
    assert all(width > 0 for width in images_render(page))
    assert page.locator("a", has_text=".zip").count() == 1


def test_an_example_query_runs_and_shows_rows(demo_server, page):
    visit(page, demo_server.url + "/query")
    assert page.locator(".CodeMirror").count() == 1, "the editor did not load"
    page.click("a.example >> text=environments")
    page.wait_for_load_state("load")
    assert page.locator("#results tr").count() >= 2
    assert page.locator("#results a", has_text="demo-hospital-room").count() >= 1
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "query.png"), full_page=True)
    assert page.console_errors == []


def test_the_validation_page_reports_on_a_broken_file(demo_server, page, tmp_path):
    broken = tmp_path / "cycle.urdf"
    broken.write_text("""<robot name="loop">
  <link name="a"/><link name="b"/>
  <joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>
  <joint name="ba" type="fixed"><parent link="b"/><child link="a"/></joint>
</robot>""")
    visit(page, demo_server.url + "/validate")
    page.set_input_files("#description", str(broken))
    page.click("button[type=submit]")
    page.wait_for_load_state("load")
    text = page.inner_text("main")
    assert "error" in text.lower() and "cycle" in text.lower()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "validate.png"), full_page=True)
    assert page.console_errors == []


def test_the_environment_page_changes_live_when_a_revision_arrives(demo_server, page):
    import json

    import numpy as np

    from kb.mapping.octomap import octomap_from_voxels, write_bt
    from kb.service.demo import hospital_room_voxels
    from tests.service_client import cli

    token = cli("token", "create", "browser-test", "--data", str(demo_server.data)).strip()
    status, _ = demo_server.json("POST", "/api/map-requests",
                                 {"environment": "demo-hospital-room", "robot": "demo-rover"})
    assert status == 200
    visit(page, demo_server.url + "/environments/demo-hospital-room")
    occupied, free, corner = hospital_room_voxels()
    box = np.zeros_like(occupied)
    box[70:80, 50:60, 2:12] = True
    update = write_bt(octomap_from_voxels(box, np.zeros_like(box), 0.05, corner))
    status, revision = demo_server.upload("/api/environments/demo-hospital-room/octomap-updates", {},
                                          {"octomap": ("box.bt", update)}, token)
    assert status == 201, revision
    page.wait_for_selector("#live-events li.octomap-revised", timeout=15000)
    assert revision["id"][:12] in page.inner_text("#live-events")
    page.wait_for_selector("#live-events li.map-generated", timeout=30000)
    page.wait_for_function("document.getElementById('remaking').textContent.includes('done 2')",
                           timeout=30000)
    page.wait_for_function(f"document.getElementById('octomap').textContent.includes('{revision['id'][:12]}')",
                           timeout=15000)
    page.wait_for_function("document.querySelectorAll('#revisions tr').length === 3", timeout=15000)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "environment-live.png"), full_page=True)
    assert page.console_errors == []
    # The new map's page shows its changes with the legend's three colours.
    record = json.loads(demo_server.get("/api/environments/demo-hospital-room"))
    remade = next(m for m in record["maps"] if m.get("changes") and m["kind"] == "localization")
    visit(page, demo_server.url + f"/maps/{remade['id']}", "map-changes")
    assert page.eval_on_selector("#changes", "image => image.complete && image.naturalWidth") > 0
    assert page.locator(".changes-legend span").count() == 3
    visit(page, demo_server.url + f"/maps/{remade['supersedes']}")
    assert page.locator("#superseded").count() == 1


def teardown_module(module):
    # Keep the folder small: only the latest run's screenshots.
    if SCREENSHOTS.exists() and not any(SCREENSHOTS.iterdir()):
        shutil.rmtree(SCREENSHOTS)
