"""The whole flow over a real server on loopback: geb079 and KnowRob's PR2, reuse, restarts, crashes."""

from __future__ import annotations

import json
import signal
import socket
import time

import pytest

from tests.conftest import shared_file
from tests.service_client import ServiceServer, cli, multipart
from tests.robots_for_tests import mobile_robot_urdf


@pytest.fixture
def data(tmp_path):
    return tmp_path / "data"


@pytest.fixture
def store_env(store_kind, engine_servers):
    """The environment of a service whose store is of each kind (a server is emptied first)."""
    if store_kind == "embedded":
        return {}
    engine = engine_servers(store_kind)
    from kb.store.sparql_http import SparqlHttpStore
    from tests import engines

    store = SparqlHttpStore(engine.query_url, engine.update_url)
    engines.clear(store)
    store.close()
    return {"ROBOEARTH_STORE": engine.query_url, "ROBOEARTH_STORE_UPDATE": engine.update_url}


@pytest.fixture
def token(data):
    return cli("token", "create", "e2e", "--data", str(data)).strip()


def by_kind(answer):
    return {entry["kind"]: entry for entry in answer["maps"]}


def test_geb079_and_the_pr2_end_to_end(data, token, tmp_path, store_env, store_kind):
    if store_kind == "virtuoso":
        pytest.xfail("Virtuoso's SPARQL compiler runs out of memory (SP030) on the PR2's one-request "
                     "write of ~9,400 triples (kb/store/sparql_http.py's table)")
    geb079 = shared_file("octomaps/geb079.bt").read_bytes()
    pr2 = shared_file("srdl/knowrob_indigo/PR2.owl").read_bytes()
    with ServiceServer(data, env=store_env) as server:
        status, body = server.upload("/api/environments", {"uid": "geb079", "label": "FR-079 corridor"},
                                     {"octomap": ("geb079.bt", geb079)}, token)
        assert status == 201, body
        status, body = server.upload("/api/robots", {"uid": "pr2"}, {"description": ("PR2.owl", pr2)}, token)
        assert status == 201, body

        status, first = server.json("POST", "/api/map-requests", {"environment": "geb079", "robot": "pr2"})
        assert status == 200, first
        maps = by_kind(first)
        assert first["laser"]["height"] == pytest.approx(0.303, abs=1e-6)
        assert maps["localization"]["generated"] and maps["navigation"]["generated"]

        # The same maps as `roboearth extract` makes for the same parameters.
        local_pgm = server.get(maps["localization"]["links"]["pgm"])
        cli("extract", str(shared_file("octomaps/geb079.bt")), "--height", "0.303",
            "-o", str(tmp_path / "local"))
        assert (tmp_path / "local.pgm").read_bytes() == local_pgm
        band = maps["navigation"]["parameters"]
        nav_pgm = server.get(maps["navigation"]["links"]["pgm"])
        cli("extract", str(shared_file("octomaps/geb079.bt")), "--min-z", repr(band["min_z"]),
            "--max-z", repr(band["max_z"]), "-o", str(tmp_path / "nav"))
        assert (tmp_path / "nav.pgm").read_bytes() == nav_pgm

        status, again = server.json("POST", "/api/map-requests", {"environment": "geb079", "robot": "pr2"})
        assert [entry["generated"] for entry in again["maps"]] == [False] * len(again["maps"])

        # 2 cm lower laser: the same 8 cm voxel layer as 0.303 m; a shorter body.
        lower = mobile_robot_urdf("lower", 0.283, 1.2)
        status, body = server.upload("/api/robots", {"uid": "lower"}, {"description": ("lower.urdf", lower)}, token)
        assert status == 201, body
        status, second = server.json("POST", "/api/map-requests", {"environment": "geb079", "robot": "lower"})
        assert status == 200, second
        second_maps = by_kind(second)
        assert second_maps["localization"]["id"] == maps["localization"]["id"]
        assert second_maps["localization"]["generated"] is False
        assert second_maps["navigation"]["id"] != maps["navigation"]["id"]
        assert second_maps["navigation"]["generated"] is True

    with ServiceServer(data, env=store_env) as server:
        status, after = server.json("POST", "/api/map-requests", {"environment": "geb079", "robot": "lower"})
        assert status == 200
        assert {e["id"] for e in after["maps"]} == {e["id"] for e in second["maps"]}
        assert all(entry["generated"] is False for entry in after["maps"])
        listing = json.loads(server.get("/api/environments/geb079"))["maps"]
        localization = next(m for m in listing if m["id"] == maps["localization"]["id"])
        assert sorted(localization["robots"]) == ["lower", "pr2"]


def test_killing_the_server_in_the_middle_of_an_upload_stores_nothing(data, token, store_env):
    geb079 = shared_file("octomaps/geb079.bt").read_bytes()
    server = ServiceServer(data, env=store_env).start()
    try:
        body, content_type = multipart({"uid": "half"}, {"octomap": ("geb079.bt", geb079)})
        connection = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        head = (f"POST /api/environments HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
                f"Authorization: Bearer {token}\r\nContent-Length: {len(body)}\r\n\r\n").encode()
        connection.sendall(head + body[: len(body) // 2])
        time.sleep(0.3)
        server.stop(signal.SIGKILL)
        connection.close()
    finally:
        server.stop()
    with ServiceServer(data, env=store_env) as server:
        assert json.loads(server.get("/api/environments")) == []
        status, body = server.upload("/api/environments", {"uid": "half"}, {"octomap": ("geb079.bt", geb079)},
                                     token)
        assert status == 201, body
    with ServiceServer(data, env=store_env) as server:
        record = json.loads(server.get("/api/environments/half"))
        assert record["octomap"]["parameters"]["leaves"] > 0
