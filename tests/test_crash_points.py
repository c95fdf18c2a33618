"""A process killed in the middle of a write, on the on-disk store, then the store reopened.

A child process opens the data directory, arms one fault and makes one write; the fault
ends the process at once (``os._exit``: no flush, no close, as a kill would) at a chosen
point: while the blobs are being written, after the blobs and before the graph commit,
or between the graphs of one write (while the second graph's triples are still being
read). The test then reopens the store and checks that nothing half-made is visible: the
graphs are exactly those before the write, every map a graph names has its files, and
the same write, made again, succeeds.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from kb.knowledge import KnowledgeBase
from kb.service.demo import DEMO_URDF, demo_octomap_bytes
from kb.service.environments import (add_octomap_revision, environment_record, list_environments,
                                     register_environment)
from kb.service.maps import MAP_CLASSES, map_file, read_map
from kb.service.requests import MapRequest, map_service
from kb.service.robots import list_robots, register_robot
from kb.settings import Settings
from tests.conftest import REPOSITORY
from tests.robots_for_tests import mobile_robot_urdf
from tests.test_service import room_with_pillar

CRASHED = 70

#: The child: arm the fault named by argv[2], make the write named by argv[3].
CHILD = f"""
import os, sys
from kb.knowledge import KnowledgeBase
from kb.settings import Settings

data, point, write = sys.argv[1:4]
knowledge_base = KnowledgeBase(Settings.load({{"data": data, "query_workers": 0}}, environ={{}}))
# The fault is armed on whatever backends the knowledge base opened.
blobs, store = type(knowledge_base.blobs), type(knowledge_base.store)

def crash(*args, **kwargs):
    os._exit({CRASHED})

def dying_triples():
    crash()
    yield

if point == "blobs":
    blobs.put_many = crash
elif point == "commit":
    store.replace_graphs = crash          # replace_graph goes through it too
elif point == "between-graphs":
    original = store.replace_graphs
    def torn(self, graphs):
        names = list(graphs)
        assert len(names) >= 2, names
        return original(self, {{**graphs, names[1]: dying_triples()}})
    store.replace_graphs = torn

if write == "environment":
    from kb.service.demo import demo_octomap_bytes
    from kb.service.environments import register_environment
    register_environment(knowledge_base, "room", octomap=demo_octomap_bytes(), label="Room")
elif write == "revision":
    from kb.service.environments import add_octomap_revision
    from tests.test_service import room_with_pillar
    add_octomap_revision(knowledge_base, "room", room_with_pillar(pillar=True))
elif write == "robot":
    from kb.service.robots import register_robot
    from tests.robots_for_tests import mobile_robot_urdf
    register_robot(knowledge_base, "tall", mobile_robot_urdf("tall", 0.4, 1.8), "tall.urdf")
elif write == "maps":
    from kb.service.requests import MapRequest, map_service
    map_service(knowledge_base).request(MapRequest.from_json({{"environment": "room", "robot": "rover"}}))
print("the write finished: the fault never fired")
"""


def on_disk(data) -> KnowledgeBase:
    return KnowledgeBase(Settings.load({"data": str(data), "query_workers": 0}, environ={}))


def crash_while_writing(data, point: str, write: str) -> None:
    done = subprocess.run([sys.executable, "-c", CHILD, str(data), point, write], cwd=REPOSITORY,
                          env={**os.environ, "PYTHONPATH": str(REPOSITORY)},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == CRASHED, done.stdout + done.stderr


def nothing_half_made(knowledge_base: KnowledgeBase) -> None:
    """Every environment's revisions, and every map graph, are whole: kind, files whose
    bytes are stored under their hash, an environment that exists."""
    environments = {entry["iri"] for entry in list_environments(knowledge_base)}
    for uid in (entry["uid"] for entry in list_environments(knowledge_base)):
        record = environment_record(knowledge_base, uid)
        if record["octomap"] is not None:
            assert record["octomap"]["id"] in {entry["id"] for entry in record["maps"]}
    for graph in knowledge_base.store.graph_names():
        map_id = knowledge_base.uid_of(graph, "maps")
        if map_id is None:
            continue
        record = read_map(knowledge_base, map_id)
        assert record.kind in MAP_CLASSES, f"map graph {graph} is a fragment: {record}"
        assert record.environment in environments
        assert record.files, f"map {map_id} names no file"
        for role in record.files:
            map_file(knowledge_base, record, role)  # NotFound or CorruptData if half-made


@pytest.fixture
def data(tmp_path):
    return tmp_path / "data"


def stock(data, *, environment: bool = True, robot: bool = True) -> list[str]:
    knowledge_base = on_disk(data)
    try:
        if environment:
            register_environment(knowledge_base, "room", octomap=demo_octomap_bytes(), label="Room")
        if robot:
            register_robot(knowledge_base, "rover", DEMO_URDF.encode(), "rover.urdf")
        return sorted(knowledge_base.store.graph_names())
    finally:
        knowledge_base.close()


@pytest.mark.parametrize("point", ["commit", "between-graphs"])
def test_an_environment_upload_killed_midway_leaves_no_environment(data, point):
    before = stock(data, environment=False)
    crash_while_writing(data, point, "environment")
    knowledge_base = on_disk(data)
    try:
        assert sorted(knowledge_base.store.graph_names()) == before
        assert list_environments(knowledge_base) == []
        nothing_half_made(knowledge_base)
        register_environment(knowledge_base, "room", octomap=demo_octomap_bytes(), label="Room")
        nothing_half_made(knowledge_base)
    finally:
        knowledge_base.close()


def test_a_revision_killed_between_its_two_graphs_leaves_the_previous_one_current(data):
    before = stock(data)
    knowledge_base = on_disk(data)
    try:
        current = environment_record(knowledge_base, "room")["octomap"]["id"]
    finally:
        knowledge_base.close()
    crash_while_writing(data, "between-graphs", "revision")
    knowledge_base = on_disk(data)
    try:
        assert sorted(knowledge_base.store.graph_names()) == before
        assert environment_record(knowledge_base, "room")["octomap"]["id"] == current
        nothing_half_made(knowledge_base)
        newer = add_octomap_revision(knowledge_base, "room", room_with_pillar(pillar=True))["octomap"]["id"]
        assert newer != current
        nothing_half_made(knowledge_base)
    finally:
        knowledge_base.close()


def test_a_robot_registration_killed_between_its_two_graphs_leaves_no_robot(data):
    before = stock(data)
    crash_while_writing(data, "between-graphs", "robot")
    knowledge_base = on_disk(data)
    try:
        assert sorted(knowledge_base.store.graph_names()) == before
        assert [robot["uid"] for robot in list_robots(knowledge_base)] == ["rover"]
        register_robot(knowledge_base, "tall", mobile_robot_urdf("tall", 0.4, 1.8), "tall.urdf")
    finally:
        knowledge_base.close()


@pytest.mark.parametrize("point", ["blobs", "commit"])
def test_map_making_killed_between_files_and_graph_leaves_no_map(data, point):
    before = stock(data)
    crash_while_writing(data, point, "maps")
    knowledge_base = on_disk(data)
    try:
        assert sorted(knowledge_base.store.graph_names()) == before
        nothing_half_made(knowledge_base)
        answer = map_service(knowledge_base).request(MapRequest.from_json({"environment": "room", "robot": "rover"}))
        made = {entry["kind"]: entry["generated"] for entry in answer["maps"]}
        assert made == {"octomap": False, "localization": True, "navigation": True}
        nothing_half_made(knowledge_base)
    finally:
        knowledge_base.close()
