"""The robot's side against a real server on loopback: `roboearth fetch` and roboearth.client,
a package ZIP over HTTP, and a download whose bytes were changed on the way refused (by fetch,
the client and roboearth watch)."""

from __future__ import annotations

import http.server
import json
import os
import subprocess
import sys
import threading
import urllib.request

import pytest

from kb.mapping.grid import localization_map, read_map_server
from kb.mapping.octomap import octomap_from_voxels, read_octomap, write_bt
from kb.service.demo import hospital_room_voxels
from roboearth.client import Client, HashMismatch
from roboearth.watch import Watcher
from tests.conftest import REPOSITORY, shared_file
from tests.live_server import LAUNCHER, free_port, running_server
from tests.package_fixtures import pr2_package_zip
from tests.service_client import cli, multipart


def roboearth(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LAUNCHER, *args], cwd=REPOSITORY, capture_output=True,
                          text=True, env={**os.environ, "PYTHONPATH": str(REPOSITORY)}, timeout=300)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """A real server with the hospital room (0.05 m voxels) and a write token."""
    data = tmp_path_factory.mktemp("fetch-data")
    token = cli("token", "create", "fetch-test", "--data", str(data)).strip()
    occupied, free, corner = hospital_room_voxels()
    room = write_bt(octomap_from_voxels(occupied, free, 0.05, corner))
    with running_server(data, data.parent / "fetch-server.log") as server:
        body, content_type = multipart({"uid": "room", "label": "Room"}, {"octomap": ("room.bt", room)})
        request = urllib.request.Request(server.url + "/api/environments", data=body, method="POST", headers={
            "Content-Type": content_type, "Authorization": f"Bearer {token}"})
        urllib.request.urlopen(request, timeout=60).close()
        yield server.url, token, room


def test_fetch_writes_map_server_files_equal_to_the_stored_maps(service, tmp_path):
    url, token, room = service
    out = tmp_path / "maps"
    done = roboearth("fetch", "--server", url, "--environment", "room",
                     "--robot", str(shared_file("xacro/turtlebot3_description")),
                     "--file", "urdf/turtlebot3_burger.urdf.xacro",  # inside the folder
                     "--token", token, "-o", str(out))
    assert done.returncode == 0, done.stderr
    assert "base laser base_scan at 0.182 m" in done.stdout
    assert "ros2 run nav2_map_server map_server --ros-args -p yaml_filename:=" in done.stdout
    assert "rosrun map_server map_server" in done.stdout
    answer = Client(url).request_maps("room", robot=next(
        line.split()[2] for line in done.stdout.splitlines() if line.startswith("registered robot")))
    for entry in answer["maps"]:
        if entry["kind"] not in ("localization", "navigation"):
            continue
        yaml_path = out / entry["files"]["yaml"]["file_name"]
        written = read_map_server(yaml_path.read_bytes(), (out / entry["files"]["pgm"]["file_name"]).read_bytes())
        stored = read_map_server(*(urllib.request.urlopen(url + entry["links"][role], timeout=60).read()
                                   for role in ("yaml", "pgm")))
        assert (written.cells == stored.cells).all() and written.origin == stored.origin
        assert str(yaml_path) in done.stdout
        if entry["kind"] == "localization":
            # And equal to the slice made here from the OctoMap, at the burger's laser height.
            expected = localization_map(read_octomap(room), 0.182, 0.5)
            assert (written.cells == expected.cells).all()
    # A second fetch of the same package registers nothing new.
    again = roboearth("fetch", "--server", url, "--environment", "room",
                      "--robot", str(shared_file("xacro/turtlebot3_description")),
                      "--file", "turtlebot3_description/urdf/turtlebot3_burger.urdf.xacro",
                      "--token", token, "-o", str(tmp_path / "again"))
    assert again.returncode == 0 and "registered already" in again.stdout


def test_pr2_package_zip_over_http_gives_the_command_lines_box(service):
    url, token, _ = service
    record = Client(url, token=token).register_robot("pr2-package", pr2_package_zip(shared_file), "pr2.zip",
                                                     top_file="pr2_description/urdf/pr2.urdf")
    printed = json.loads(cli("robot-info", str(shared_file("urdf/pr2.urdf")), "--json", "--package-path",
                             f"pr2_description={shared_file('urdf/pr2_moveit/urdf')}"))
    assert record["bounding_box"] == printed["bounding_box"]
    assert record["laser"]["height"] == pytest.approx(0.303)
    # Its meshes were read: the box is not the frames-only box of a bare upload.
    bare = Client(url, token=token).register_robot("pr2-bare", shared_file("urdf/pr2.urdf"))
    assert bare["bounding_box"] != record["bounding_box"]


class _CorruptingProxy(http.server.BaseHTTPRequestHandler):
    """Forwards to the real server; changes one byte of every map ZIP, keeping its ETag."""

    upstream = ""

    def _forward(self, body: bytes | None) -> None:
        headers = {name: value for name, value in self.headers.items()
                   if name.lower() in ("content-type", "authorization", "accept")}
        request = urllib.request.Request(self.upstream + self.path, data=body, method=self.command, headers=headers)
        try:
            response = urllib.request.urlopen(request, timeout=60)
            status, payload, reply_headers = response.status, response.read(), response.headers
        except urllib.error.HTTPError as error:
            status, payload, reply_headers = error.code, error.read(), error.headers
        if self.path.endswith((".zip", ".bt", ".pgm")) and payload:
            payload = payload[:40] + bytes([payload[40] ^ 0xFF]) + payload[41:]
        self.send_response(status)
        for name in ("Content-Type", "ETag"):
            if reply_headers.get(name):
                self.send_header(name, reply_headers[name])
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def do_GET(self):  # noqa: N802 - http.server's name
        self._forward(None)

    def do_POST(self):  # noqa: N802
        self._forward(self.rfile.read(int(self.headers.get("Content-Length", 0))))

    def log_message(self, *args):
        pass


def test_a_download_whose_bytes_do_not_match_its_etag_is_refused_and_nothing_written(service, tmp_path):
    url, token, _ = service
    Client(url, token=token).register_robot("burger", shared_file("urdf/turtlebot3_burger.urdf"))
    handler = type("Proxy", (_CorruptingProxy,), {"upstream": url})
    proxy = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), handler)
    thread = threading.Thread(target=proxy.serve_forever, daemon=True)
    thread.start()
    try:
        proxied = f"http://127.0.0.1:{proxy.server_address[1]}"
        out = tmp_path / "maps"
        done = roboearth("fetch", "--server", proxied, "--environment", "room", "--robot", "burger", "-o", str(out))
        assert done.returncode == 1
        assert "download refused" in done.stderr and "ETag" in done.stderr
        assert not out.exists() or not any(out.iterdir())
        with pytest.raises(HashMismatch):
            Client(proxied).maps_for("room", tmp_path / "client-maps", robot="burger")
        assert not (tmp_path / "client-maps").exists()
        # roboearth watch downloads through the same client: checked the same way.
        watcher = Watcher(Client(proxied), "room", tmp_path / "watched")
        with pytest.raises(HashMismatch, match="ETag"):
            watcher.sync()
        assert not list((tmp_path / "watched").glob("octomap.*"))
    finally:
        proxy.shutdown()
        proxy.server_close()
        thread.join(timeout=10)
