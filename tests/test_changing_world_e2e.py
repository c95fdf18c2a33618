"""A changing world over a real server: updates merged leaf for leaf as octomap does,
maps remade for the robots served, webhooks signed and retried, an event stream that
resumes, a local copy kept current, and a SIGKILL mid-merge that changes nothing."""

from __future__ import annotations

import hashlib
import hmac
import http.server
import json
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

from kb.mapping.octomap import OctoMap, octomap_from_voxels, read_octomap, write_bt
from kb.service.demo import DEMO_URDF, hospital_room_voxels
from tests.conftest import REPOSITORY, shared_file
from tests.live_server import LAUNCHER
from tests.octomap_reference import assert_same_leaves, reference_fusion
from tests.service_client import ServiceServer, cli, multipart

FAST = {"ROBOEARTH_WEBHOOK_ALLOW_PRIVATE": "1", "ROBOEARTH_WEBHOOK_RETRY_BASE": "0.2",
        "ROBOEARTH_EVENT_POLL_INTERVAL": "0.05", "ROBOEARTH_SSE_MAX_CLIENTS": "3",
        "ROBOEARTH_QUERY_WORKERS": "0"}


@pytest.fixture
def data(tmp_path):
    return tmp_path / "data"


@pytest.fixture
def token(data):
    return cli("token", "create", "robot-7", "--data", str(data)).strip()


def wait_for(condition, timeout=30.0, what="the condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def part_bt(octomap: OctoMap, rows: np.ndarray) -> bytes:
    return write_bt(OctoMap(octomap.resolution, "OcTree", octomap.origin[rows], octomap.size[rows],
                            octomap.log_odds[rows]))


def test_split_parts_merged_over_http_equal_octomaps_fusion(data, token):
    path = shared_file("octomaps/fr_078_tidyup.bt")
    original = read_octomap(path.read_bytes())
    order = np.argsort(original.origin[:, 0], kind="stable")  # x slabs: what robots saw
    parts = np.array_split(order, 2)
    empty = write_bt(OctoMap(original.resolution, "OcTree", np.zeros((0, 3)), np.zeros(0), np.zeros(0)))
    with ServiceServer(data, env=FAST) as server:
        for uid, start in (("empty", empty), ("original", path.read_bytes())):
            status, body = server.upload("/api/environments", {"uid": uid}, {"octomap": ("start.bt", start)}, token)
            assert status == 201, body
            for rows in parts:
                status, revision = server.upload(f"/api/environments/{uid}/octomap-updates", {},
                                                 {"octomap": ("part.bt", part_bt(original, rows))}, token)
                assert status == 201, revision
                assert revision["current"] and revision["author"] == "robot-7"
            merged = read_octomap(server.get(f"/api/maps/{revision['id']}.ot"))
            reference = reference_fusion(original.resolution,
                                         [(original.origin[r], original.size[r], original.log_odds[r]) for r in parts],
                                         start=None if uid == "empty" else path).sorted()
            assert_same_leaves(merged, reference)
            revisions = json.loads(server.get(f"/api/environments/{uid}/revisions"))
            # Into the original, the second part changes nothing: the same bytes, no new revision.
            assert len(revisions) == (3 if uid == "empty" else 2) and revisions[0]["id"] == revision["id"]
            assert revisions[0]["revision_of"] == revisions[1]["id"]
        coarse = write_bt(OctoMap(0.1, "OcTree", [[0, 0, 0]], [1], [1.0]))
        status, body = server.upload("/api/environments/empty/octomap-updates", {},
                                     {"octomap": ("coarse.bt", coarse)}, token)
        assert status == 400 and body["error"]["code"] == "resolution_mismatch"


class Receiver:
    """A webhook receiver on loopback that records every delivery; it can fail the first
    ``failures`` attempts of each event with 500."""

    def __init__(self, failures: int = 0) -> None:
        self.received: list[dict] = []
        self.attempts: dict[str, int] = {}
        self.failures = failures
        receiver = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers["Content-Length"]))
                event = json.loads(body)
                receiver.attempts[event["id"]] = receiver.attempts.get(event["id"], 0) + 1
                if receiver.attempts[event["id"]] <= receiver.failures:
                    self.send_response(500)
                    self.end_headers()
                    return
                receiver.received.append({"body": body, "headers": dict(self.headers), "event": event})
                self.send_response(204)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class EventClient:
    """An SSE client in a thread: raw HTTP on a socket, recording (id, type, data)."""

    def __init__(self, port: int, path: str, last_event_id: str | None = None) -> None:
        self.events: list[tuple[str, str, dict]] = []
        self.socket = socket.create_connection(("127.0.0.1", port), timeout=30)
        extra = f"Last-Event-ID: {last_event_id}\r\n" if last_event_id else ""
        self.socket.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n{extra}\r\n".encode())
        self.started = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()
        assert self.started.wait(10), "the event stream did not start"

    def _read(self) -> None:
        buffer = b""
        try:
            while True:
                chunk = self.socket.recv(65536)
                if not chunk:
                    return
                buffer += chunk
                if b": events after" in buffer:
                    self.started.set()
                while b"\n\n" in buffer:
                    block, buffer = buffer.split(b"\n\n", 1)
                    fields = {}
                    for line in block.decode().splitlines():
                        name, _, value = line.partition(": ")
                        fields[name.split("\r\n")[-1]] = value
                    if "id" in fields and "data" in fields:
                        self.events.append((fields["id"], fields["event"], json.loads(fields["data"])))
        except OSError:
            return

    def close(self) -> None:
        self.socket.close()


def test_a_revision_remakes_maps_and_every_subscriber_hears_of_it(data, token, tmp_path):
    occupied, free, corner = hospital_room_voxels()
    room = write_bt(octomap_from_voxels(occupied, free, 0.05, corner))
    box = np.zeros_like(occupied)
    box[80:90, 60:70, 2:12] = True
    update = write_bt(octomap_from_voxels(box, np.zeros_like(box), 0.05, corner))
    auth = {"Authorization": f"Bearer {token}"}
    good, flaky = Receiver(), Receiver(failures=2)
    try:
        with ServiceServer(data, env=FAST) as server:
            assert server.upload("/api/environments", {"uid": "room"}, {"octomap": ("room.bt", room)}, token)[0] == 201
            assert server.upload("/api/robots", {"uid": "rover"}, {"description": ("rover.urdf", DEMO_URDF.encode())},
                                 token)[0] == 201
            status, before = server.json("POST", "/api/map-requests", {"environment": "room", "robot": "rover"})
            old = {m["kind"]: m for m in before["maps"]}
            secrets = {}
            for receiver in (good, flaky):
                status, subscription = server.json("POST", "/api/subscriptions",
                                                   {"url": receiver.url, "environment": "room"}, auth)
                assert status == 201, subscription
                secrets[receiver.url] = (subscription["id"], subscription["secret"])
            stream = EventClient(server.port, "/api/events?environment=room")
            watcher = subprocess.Popen(
                [sys.executable, "-c", LAUNCHER, "watch", "--server", server.url, "--environment", "room",
                 "-o", str(tmp_path / "robot"), "--robot", "rover", "--max-events", "5"],
                cwd=REPOSITORY, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            wait_for(lambda: (tmp_path / "robot" / "octomap.bt").exists(), what="the watcher's first sync")

            status, revision = server.upload("/api/environments/room/octomap-updates", {},
                                             {"octomap": ("box.bt", update)}, token)
            assert status == 201, revision
            wait_for(lambda: json.loads(server.get("/api/environments/room/remaking"))["counts"]["done"] == 2,
                     what="both maps remade")
            status, after = server.json("POST", "/api/map-requests", {"environment": "room", "robot": "rover"})
            new = {m["kind"]: m for m in after["maps"]}
            assert new["octomap"]["id"] == revision["id"]
            for kind in ("localization", "navigation"):
                assert new[kind]["generated"] is False and new[kind]["supersedes"] == old[kind]["id"]
                record = json.loads(server.get(f"/api/maps/{old[kind]['id']}"))
                assert record["superseded_by"] == new[kind]["id"] and record["current"] is False
                assert server.get(f"/api/maps/{old[kind]['id']}.pgm")  # still downloadable
            assert server.get(new["localization"]["links"]["changes"]).startswith(b"\x89PNG")
            assert new["localization"]["changes"]["newly_occupied"] > 0

            expected = {"octomap.revised": 1, "map.generated": 2, "map.superseded": 2}
            wait_for(lambda: len(stream.events) == 5, what="five events on the stream")
            assert {t: [e[1] for e in stream.events].count(t) for t in expected} == expected
            for receiver in (good, flaky):
                wait_for(lambda: len(receiver.received) == 5, what=f"five deliveries to {receiver.url}")
                subscription_id, secret = secrets[receiver.url]
                assert sorted(r["event"]["id"] for r in receiver.received) == sorted(e[0] for e in stream.events)
                for delivery in receiver.received:
                    signed = "sha256=" + hmac.new(secret.encode(), delivery["body"], hashlib.sha256).hexdigest()
                    assert hmac.compare_digest(delivery["headers"]["X-RoboEarth-Signature"], signed)
                    assert delivery["headers"]["X-RoboEarth-Event"] == delivery["event"]["type"]
                status, _, body = server.request("GET", f"/api/subscriptions/{subscription_id}/deliveries",
                                                 headers=auth)
                listed = json.loads(body)
                assert [d["state"] for d in listed] == ["delivered"] * 5
                assert {d["attempts"] for d in listed} == ({1} if receiver is good else {3})

            # A client that saw only the first event resumes with Last-Event-ID, misses nothing.
            first = stream.events[0][0]
            stream.close()
            resumed = EventClient(server.port, "/api/events?environment=room", last_event_id=first)
            wait_for(lambda: len(resumed.events) == 4, what="the resumed stream's four events")
            assert [e[0] for e in resumed.events] == [e[0] for e in stream.events[1:]]
            resumed.close()

            output, _ = watcher.communicate(timeout=60)
            assert watcher.returncode == 0, output
            assert "octomap: revision " + revision["id"] in output
            assert output.count("map ") >= 2
            yaml_files = sorted(p.name for p in (tmp_path / "robot").glob("*.yaml"))
            assert len(yaml_files) == 2
            for kind in ("localization", "navigation"):
                assert (tmp_path / "robot" / f"{new[kind]['id']}.pgm").read_bytes() == server.get(new[kind]["links"]["pgm"])
                assert not (tmp_path / "robot" / f"{old[kind]['id']}.pgm").exists()
    finally:
        good.close()
        flaky.close()


def test_event_streams_are_bounded_and_never_starve_the_server(data):
    with ServiceServer(data, env=FAST) as server:
        streams = [EventClient(server.port, "/api/events") for _ in range(3)]
        try:
            status, _, body = server.request("GET", "/api/events")
            assert status == 503 and json.loads(body)["error"]["code"] == "too_many_streams"
            assert json.loads(server.get("/healthz"))["status"] == "ok"
        finally:
            for stream in streams:
                stream.close()
        # A closed stream gives its slot back (found at its next heartbeat).
        wait_for(lambda: server.request("GET", "/healthz")[0] == 200 and _stream_opens(server), timeout=20,
                 what="a free stream slot")


def _stream_opens(server) -> bool:
    connection = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    try:
        connection.sendall(b"GET /api/events HTTP/1.1\r\nHost: x\r\n\r\n")
        return connection.recv(64).startswith(b"HTTP/1.1 200")
    finally:
        connection.close()


def test_a_sigkill_during_a_merge_leaves_the_old_revision_current(data, token):
    campus = shared_file("octomaps/fr_078_tidyup.bt").read_bytes()
    decoded = read_octomap(campus)
    rows = np.random.default_rng(3).choice(decoded.leaf_count, decoded.leaf_count // 2, replace=False)
    flipped = OctoMap(decoded.resolution, "OcTree", decoded.origin[rows], decoded.size[rows], -decoded.log_odds[rows])
    update = write_bt(flipped)
    server = ServiceServer(data, env=FAST).start()
    try:
        status, body = server.upload("/api/environments", {"uid": "campus"}, {"octomap": ("campus.bt", campus)}, token)
        assert status == 201, body
        before = json.loads(server.get("/api/environments/campus"))
        payload, content_type = multipart({}, {"octomap": ("update.bt", update)})
        connection = socket.create_connection(("127.0.0.1", server.port), timeout=30)
        connection.sendall((f"POST /api/environments/campus/octomap-updates HTTP/1.1\r\nHost: x\r\n"
                            f"Content-Type: {content_type}\r\nAuthorization: Bearer {token}\r\n"
                            f"Content-Length: {len(payload)}\r\n\r\n").encode() + payload)
        time.sleep(0.4)  # the upload is read and the merge is under way (it takes seconds)
        connection.setblocking(False)
        with pytest.raises(BlockingIOError):
            connection.recv(1)  # no answer yet: the merge had not finished
        server.stop(signal.SIGKILL)
        connection.close()
    finally:
        server.stop()
    with ServiceServer(data, env=FAST) as server:
        after = json.loads(server.get("/api/environments/campus"))
        assert after["octomap"]["id"] == before["octomap"]["id"]
        assert len(after["revisions"]) == 1 and after["remaking"]["counts"]["pending"] == 0
        assert [m["id"] for m in after["maps"]] == [m["id"] for m in before["maps"]]
        query = urllib.request.quote("SELECT (COUNT(*) AS ?n) WHERE { GRAPH ?g { ?e a <http://www.roboearth.org/kb/mapservice#Event> } }")
        answer = json.loads(server.get(f"/sparql?query={query}", headers={"Accept": "application/sparql-results+json"}))
        assert answer["results"]["bindings"][0]["n"]["value"] == "0"
