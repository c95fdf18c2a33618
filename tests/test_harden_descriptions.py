"""Issue 11's attacks with descriptions, over a real server on loopback: each is refused at
its limit, the reasoning runs in a child the server kills, and the service stays responsive.

One production server (uvicorn serving ``server.asgi``, one process, as README says production runs) with the default
limits; one ``roboearth serve`` with the chain caps lifted, so that the 500-link chain
reaches the reasoner and only the child process's time and memory limits stop it.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from kb.robot.description import read_robot_description, robot_info
from kb.service.demo import DEMO_ENVIRONMENT
from tests.conftest import shared_file
from tests.live_server import (alive, assert_bounded_work_dies_with_the_server, description_children, rss_mib, running_server, seed_demo_data)
from tests.robot_fixtures import chain_urdf, nested_rdfxml, star_urdf
from tests.service_client import multipart

#: Seconds the child gets on the server with lifted caps.
TIME_LIMIT = 4


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("harden")
    token, download = seed_demo_data(root / "data")
    with running_server(root / "data", root / "server.log", production=True) as live:
        live.token, live.download = token, download
        yield live


def _request(url: str, body: bytes | None = None, headers: dict | None = None,
             timeout: float = 60) -> tuple[int, dict, bytes]:
    request = urllib.request.Request(url, data=body, headers=headers or {}, method="POST" if body else "GET")
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, dict(response.headers), response.read()
    except urllib.error.HTTPError as error:
        return error.code, dict(error.headers), error.read()


def _upload_robot(server, uid: str, data: bytes, name: str = "robot.urdf") -> tuple[int, dict]:
    body, content_type = multipart({"uid": uid}, {"description": (name, data)})
    status, _, answer = _request(server.url + "/api/robots", body,
                                 {"Content-Type": content_type, "Authorization": f"Bearer {server.token}"})
    return status, json.loads(answer)


def _refusal(answer: dict, code: str, *named: str) -> None:
    assert answer["error"]["code"] == code, answer
    for text in named:
        assert text in answer["error"]["message"], answer


def _responsive_while(server, work: threading.Thread) -> int:
    """GET /healthz and the map download until ``work`` ends; every answer must be a 200
    (within urllib's timeout: a server whose GIL is held answers none). Returns how many."""
    answered = 0
    while work.is_alive():
        for path in ("/healthz", server.download):
            status, _, _ = _request(server.url + path, timeout=5)
            assert status == 200
            answered += 1
        time.sleep(0.02)
    return answered


# -- refused at the limits, by the server with the defaults ---------------------------------

def test_the_500_link_chain_is_refused_at_the_chain_depth(server):
    data = chain_urdf(500)
    status, answer = _upload_robot(server, "chain", data)
    assert status == 413
    _refusal(answer, "chain_too_deep", "499 joints deep", "limit is 64", "ROBOEARTH_DESCRIPTION_MAX_CHAIN_DEPTH")
    assert _request(server.url + "/api/robots/chain")[0] == 404  # nothing stored


def test_the_10000_link_star_is_refused_at_the_link_count(server):
    status, answer = _upload_robot(server, "star", star_urdf(10_000))
    assert status == 413
    _refusal(answer, "too_many_links", "10000 links", "limit is 1000", "ROBOEARTH_DESCRIPTION_MAX_LINKS")


@pytest.mark.parametrize("levels", [16_000, 100_000])
def test_deep_rdfxml_is_refused_by_the_depth_cap_on_every_door(server, levels):
    data = nested_rdfxml(levels)
    status, answer = _upload_robot(server, f"deep-{levels}", data, "deep.owl")
    assert status == 413
    _refusal(answer, "xml_too_deep", "more than 64 deep", "ROBOEARTH_DESCRIPTION_MAX_XML_DEPTH")
    # The public validation page, no token needed.
    body, content_type = multipart({}, {"description": ("deep.owl", data)})
    status, _, page = _request(server.url + "/validate", body, {"Content-Type": content_type})
    assert status == 413 and b"more than 64 deep" in page
    # An environment's description.
    body, content_type = multipart({"uid": f"deep-{levels}"}, {"description": ("deep.owl", data)})
    status, _, answer = _request(server.url + "/api/environments", body,
                                 {"Content-Type": content_type, "Authorization": f"Bearer {server.token}"})
    assert status == 413
    _refusal(json.loads(answer), "xml_too_deep")


def test_an_attached_srdl_in_a_map_request_is_bounded_too(server):
    payload = json.dumps({"environment": DEMO_ENVIRONMENT, "srdl": chain_urdf(500).decode()}).encode()
    status, _, answer = _request(server.url + "/api/map-requests", payload,
                                 {"Content-Type": "application/json", "Authorization": f"Bearer {server.token}"})
    assert status == 413
    _refusal(json.loads(answer), "chain_too_deep")


def test_a_laser_at_1e308_m_is_refused(server):
    from tests.robot_fixtures import urdf

    hostile = urdf(["base", "base_laser"], [{"name": "j", "parent": "base", "child": "base_laser",
                                             "xyz": "0 0 1e308"}])
    status, answer = _upload_robot(server, "far", hostile)
    assert status == 400
    _refusal(answer, "bad_urdf", "beyond 1000")


def test_the_pr2_registers_with_the_same_laser_and_box(server):
    data = shared_file("srdl/knowrob_indigo/PR2.owl").read_bytes()
    expected = robot_info(read_robot_description(data, "PR2.owl"))  # in this process, no limits on the way
    status, answer = _upload_robot(server, "pr2", data, "PR2.owl")
    assert status == 201, answer
    assert answer["laser"] == {"link": expected.laser.link, "iri": expected.laser.iri,
                               "height": expected.laser.height}
    assert answer["laser"]["height"] == pytest.approx(0.303, abs=1e-3)
    assert answer["bounding_box"] == {"min": list(expected.bounding_box_min),
                                      "max": list(expected.bounding_box_max)}
    assert len(answer["chain"]) > 0  # the reasoner's closure walked the chain to the laser


# -- past the caps, the child is killed and the server never stops answering -------------

UNCAPPED = {"ROBOEARTH_DESCRIPTION_MAX_CHAIN_DEPTH": "100000",
            "ROBOEARTH_DESCRIPTION_MAX_CHAIN_CLOSURE": "100000000",
            "ROBOEARTH_DESCRIPTION_TIME_LIMIT": str(TIME_LIMIT),
            "ROBOEARTH_DESCRIPTION_MEMORY_LIMIT": "400"}


def _uncapped_server(root: Path):
    token, download = seed_demo_data(root / "data")
    with running_server(root / "data", root / "serve.log", environment=UNCAPPED) as live:
        live.token, live.download = token, download
        yield live


@pytest.fixture(scope="module")
def uncapped(tmp_path_factory):
    yield from _uncapped_server(tmp_path_factory.mktemp("uncapped"))


@pytest.fixture
def doomed(tmp_path):
    """A server of its own, for a test that kills it."""
    yield from _uncapped_server(tmp_path)


def _work_children(server) -> list[int]:
    return description_children(server.pid)


def test_past_the_caps_the_chain_is_stopped_in_its_child_and_the_server_answers(uncapped):
    outcome: dict = {}
    peak = [0.0]

    def upload():
        outcome["status"], outcome["answer"] = _upload_robot(uncapped, "chain", chain_urdf(500))

    work = threading.Thread(target=upload)
    work.start()

    def watch():
        while work.is_alive():
            peak[0] = max(peak[0], rss_mib(uncapped.pid))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch)
    watcher.start()
    answered = _responsive_while(uncapped, work)
    work.join()
    watcher.join()
    assert outcome["status"] == 413
    assert outcome["answer"]["error"]["code"] in ("time_limit", "memory_limit"), outcome
    assert answered >= 4, "the upload ended before the server was asked anything"
    assert peak[0] < 300, f"the server process itself grew to {peak[0]:.0f} MiB"
    assert not _work_children(uncapped)


def test_the_work_stops_when_the_client_has_gone(uncapped):
    body, content_type = multipart({"uid": "chain"}, {"description": ("chain.urdf", chain_urdf(500))})
    request = (f"POST /api/robots HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
               f"Authorization: Bearer {uncapped.token}\r\nContent-Length: {len(body)}\r\n\r\n").encode() + body
    host, port = urllib.parse.urlsplit(uncapped.url).netloc.split(":")
    with socket.create_connection((host, int(port))) as client:
        client.sendall(request)
        deadline = time.monotonic() + 10
        while not _work_children(uncapped) and time.monotonic() < deadline:
            time.sleep(0.02)
        working = _work_children(uncapped)
        assert working, "the upload never reached a child process"
    # The client is gone; the child ends at the time limit at the latest.
    deadline = time.monotonic() + TIME_LIMIT + 5
    while any(alive(pid) for pid in working) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(pid) for pid in working)
    assert _request(uncapped.url + "/healthz")[0] == 200


def test_the_child_dies_with_a_killed_server(doomed):
    assert_bounded_work_dies_with_the_server(doomed, lambda: _upload_robot_quietly(doomed))


def _upload_robot_quietly(server) -> None:
    try:
        _upload_robot(server, "chain", chain_urdf(500))
    except (OSError, ValueError):
        pass  # the server was killed under the request
