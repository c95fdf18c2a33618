"""Concurrent requests over HTTP on the on-disk store: mixed robots racing a new revision.

One ``roboearth serve`` (threads) on loopback. Four robots (two of them with their
lasers in one voxel layer) ask for maps of one environment, three times each, all at
once, while a new OctoMap revision is uploaded. Every answer must be whole (its maps
derived from the revision it names), every map made once, and afterwards every robot
gets the new revision's maps; a restart serves the same maps.
"""

from __future__ import annotations

import hashlib
import json
import threading
from concurrent.futures import ThreadPoolExecutor

from rdflib import Graph
from rdflib.namespace import PROV

from kb.service.demo import DEMO_URDF, demo_octomap_bytes
from kb.tokens import TokenRegistry
from tests.octomap_reference import assert_same_map, map_server_cells, octomap_leaves, reference_map
from tests.robots_for_tests import mobile_robot_urdf
from tests.service_client import ServiceServer
from tests.test_service import room_with_pillar

ROBOTS = {"rover": DEMO_URDF.encode(),                               # laser 0.25 m: layer 5
          "twin": mobile_robot_urdf("twin", 0.27, 1.0),              # laser 0.27 m: layer 5 too
          "tall": mobile_robot_urdf("tall", 0.4, 1.8),
          "short": mobile_robot_urdf("short", 0.12, 0.6)}
ASKS_EACH = 3


def by_kind(answer):
    return {entry["kind"]: entry for entry in answer["maps"]}


def derived_from(server: ServiceServer, map_id: str) -> set[str]:
    turtle = server.get(f"/api/maps/{map_id}", headers={"Accept": "text/turtle"})
    graph = Graph().parse(data=turtle.decode(), format="turtle")
    return {str(source) for source in graph.objects(None, PROV.wasDerivedFrom)}


def test_mixed_robots_racing_a_new_revision(tmp_path):
    data = tmp_path / "data"
    token = TokenRegistry(data).create("race")
    pillared = room_with_pillar(pillar=True)
    with ServiceServer(data, env={"ROBOEARTH_QUERY_WORKERS": "0"}) as server:
        status, first = server.upload("/api/environments", {"uid": "room", "label": "Room"},
                                      {"octomap": ("room.bt", demo_octomap_bytes())}, token)
        assert status == 201, first
        old = first["octomap"]["id"]
        for uid, description in ROBOTS.items():
            status, body = server.upload("/api/robots", {"uid": uid}, {"description": (f"{uid}.urdf", description)},
                                         token)
            assert status == 201, body

        start = threading.Barrier(len(ROBOTS) * ASKS_EACH + 1)

        def ask(uid):
            start.wait()
            return uid, *server.json("POST", "/api/map-requests", {"environment": "room", "robot": uid})

        def revise():
            start.wait()
            return server.upload("/api/environments/room/octomaps", {}, {"octomap": ("pillared.bt", pillared)}, token)

        with ThreadPoolExecutor(max_workers=len(ROBOTS) * ASKS_EACH + 1) as pool:
            revision = pool.submit(revise)
            answers = list(pool.map(ask, [uid for uid in ROBOTS for _ in range(ASKS_EACH)]))
            status, revised = revision.result()
        assert status == 201, revised
        new = revised["octomap"]["id"]
        assert new != old

        made: dict[str, int] = {}
        for uid, status, answer in answers:
            assert status == 200, answer
            maps = by_kind(answer)
            assert answer["robot"] == uid and maps["octomap"]["id"] in (old, new)
            octomap_iri = maps["octomap"]["iri"]
            for kind in ("localization", "navigation"):
                assert octomap_iri in derived_from(server, maps[kind]["id"]), (uid, kind)
                if maps[kind]["generated"]:
                    made[maps[kind]["id"]] = made.get(maps[kind]["id"], 0) + 1
        assert all(count == 1 for count in made.values()), made
        same_layer = {by_kind(a)["localization"]["id"] for uid, _, a in answers
                      if uid in ("rover", "twin") and by_kind(a)["octomap"]["id"] == new}
        assert len(same_layer) <= 1

        # After the race every robot gets the new revision's maps; asked again, nothing is made.
        after = {}
        for uid in ROBOTS:
            status, answer = server.json("POST", "/api/map-requests", {"environment": "room", "robot": uid})
            assert status == 200 and by_kind(answer)["octomap"]["id"] == new
            status, again = server.json("POST", "/api/map-requests", {"environment": "room", "robot": uid})
            assert [entry["generated"] for entry in again["maps"]] == [False] * len(again["maps"])
            after[uid] = {entry["id"] for entry in again["maps"]}
        rover = by_kind(server.json("POST", "/api/map-requests", {"environment": "room", "robot": "rover"})[1])
        pillared_file = tmp_path / "pillared.bt"
        pillared_file.write_bytes(pillared)
        assert_same_map(map_server_cells(server.get(rover["localization"]["links"]["yaml"]),
                                         server.get(rover["localization"]["links"]["pgm"])),
                        reference_map(octomap_leaves(pillared_file), 5, 5))

        listing = json.loads(server.get("/api/environments/room"))["maps"]
        assert len({entry["id"] for entry in listing}) == len(listing)
        for entry in listing:
            role = "pgm" if "pgm" in entry["files"] else next(iter(entry["files"]))
            status, headers, body = server.request("GET", entry["links"][role])
            assert status == 200 and hashlib.sha256(body).hexdigest() == entry["files"][role]["sha256"]

    with ServiceServer(data, env={"ROBOEARTH_QUERY_WORKERS": "0"}) as server:
        assert json.loads(server.get("/api/environments/room"))["maps"] == listing
        for uid in ROBOTS:
            status, answer = server.json("POST", "/api/map-requests", {"environment": "room", "robot": uid})
            assert {entry["id"] for entry in answer["maps"]} == after[uid]
            assert not any(entry["generated"] for entry in answer["maps"])
