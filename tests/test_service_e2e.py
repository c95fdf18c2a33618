"""The whole flow over a real server on loopback: geb079 and KnowRob's PR2, reuse, restarts, crashes."""

from __future__ import annotations

import json
import signal
import socket
import time

import pytest

from tests.conftest import shared_file
from tests.octomap_reference import assert_same_map, map_server_cells, octomap_leaves, reference_map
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

        # The maps octomap itself gives (pyoctomap), over layers worked out by hand at
        # 0.08 m: the laser at 0.303 m is layer 3; the PR2's body (KnowRob's PR2.owl, z
        # from -0.005 m to 1.464078 m) from 0.045 m with 0.05 m of clearance: layers
        # floor(0.5625) = 0 through ceil(18.3) - 1 = 18.
        leaves = octomap_leaves(shared_file("octomaps/geb079.bt"))
        assert (maps["navigation"]["parameters"]["first_layer"], maps["navigation"]["parameters"]["last_layer"]) == (0, 18)
        for kind, first, last in (("localization", 3, 3), ("navigation", 0, 18)):
            links = maps[kind]["links"]
            assert_same_map(map_server_cells(server.get(links["yaml"]), server.get(links["pgm"])),
                            reference_map(leaves, first, last))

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
        # Its body, 0 m to 1.2 m: layers 0 through ceil(15) - 1 = 14.
        links = second_maps["navigation"]["links"]
        assert_same_map(map_server_cells(server.get(links["yaml"]), server.get(links["pgm"])),
                        reference_map(leaves, 0, 14))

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
