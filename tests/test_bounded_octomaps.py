"""OctoMap work (decoding an upload, fusing an update, inserting scans) runs in a bounded
child over a real server: the server keeps answering while it runs, a child past its time
or memory limit is stopped with 413 and nothing stored, and no child outlives the server."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from pathlib import Path

import pytest

from kb.mapping.octomap import read_octomap, write_bt
from tests.conftest import shared_file
from tests.live_server import (assert_bounded_work_dies_with_the_server, description_children, running_server)
from tests.service_client import multipart


def _request(url: str, body: bytes | None = None, headers: dict | None = None,
             timeout: float = 120) -> tuple[int, bytes]:
    request = urllib.request.Request(url, data=body, headers=headers or {}, method="POST" if body else "GET")
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def _seed_campus(data_dir: Path) -> str:
    """fr_campus as environment ``campus`` in ``data_dir``; returns a write token."""
    from kb.knowledge import KnowledgeBase
    from kb.service.environments import register_environment
    from kb.settings import Settings

    knowledge_base = KnowledgeBase(Settings.load({"data": str(data_dir)}, environ={}))
    try:
        register_environment(knowledge_base, "campus", octomap=shared_file("octomaps/fr_campus.bt").read_bytes())
        return knowledge_base.tokens.create("tester")
    finally:
        knowledge_base.close()


def _current(server) -> str:
    status, answer = _request(server.url + "/api/environments/campus")
    assert status == 200
    return json.loads(answer)["octomap"]["id"]


def _merge(server, update: bytes) -> tuple[int, dict]:
    body, content_type = multipart({}, {"octomap": ("update.bt", update)})
    status, answer = _request(server.url + "/api/environments/campus/octomap-updates", body,
                              {"Content-Type": content_type, "Authorization": f"Bearer {server.token}"})
    return status, json.loads(answer)


@pytest.fixture(scope="module")
def campus_update() -> bytes:
    """A tenth of fr_campus's leaves, seen the other way: fused, they change the map."""
    import numpy as np

    from kb.mapping.octomap import OctoMap

    tree = read_octomap(shared_file("octomaps/fr_campus.bt").read_bytes())
    rows = np.sort(np.random.default_rng(13).choice(tree.leaf_count, tree.leaf_count // 10, replace=False))
    return write_bt(OctoMap(resolution=tree.resolution, tree_type=tree.tree_type, origin=tree.origin[rows],
                            size=tree.size[rows], log_odds=-tree.log_odds[rows]))


@contextmanager
def _server(root: Path, environment: dict | None = None):
    token = _seed_campus(root / "data")
    with running_server(root / "data", root / "serve.log", environment=environment) as live:
        live.token = token
        yield live


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with _server(tmp_path_factory.mktemp("octomaps")) as live:
        yield live


def test_the_server_answers_while_an_update_is_fused(server, campus_update):
    before = _current(server)
    outcome: dict = {}
    work = threading.Thread(target=lambda: outcome.update(zip(("status", "answer"), _merge(server, campus_update))))
    work.start()
    answered = 0
    while work.is_alive():
        status, _ = _request(server.url + "/healthz", timeout=5)  # a held GIL answers none
        assert status == 200
        answered += 1
        time.sleep(0.02)
    work.join()
    assert outcome["status"] == 201, outcome
    assert outcome["answer"]["revision_of"] == before and outcome["answer"]["changed_voxels"] > 0
    assert _current(server) == outcome["answer"]["id"]
    assert answered >= 3, "the fusion ended before the server was asked anything"
    assert not description_children(server.pid)  # the child has ended


@pytest.mark.parametrize("limits, code, setting", [
    ({"ROBOEARTH_OCTOMAP_TIME_LIMIT": "0.5"}, "time_limit", "ROBOEARTH_OCTOMAP_TIME_LIMIT"),
    ({"ROBOEARTH_OCTOMAP_MEMORY_LIMIT": "60"}, "memory_limit", "ROBOEARTH_OCTOMAP_MEMORY_LIMIT"),
])
def test_a_fusion_past_a_limit_is_refused_and_nothing_is_stored(tmp_path, campus_update, limits, code, setting):
    with _server(tmp_path, limits) as tight:
        before = _current(tight)
        status, answer = _merge(tight, campus_update)
        assert status == 413, answer
        assert answer["error"]["code"] == code and setting in answer["error"]["message"], answer
        assert _current(tight) == before  # the old revision stays current
        status, revisions = _request(tight.url + "/api/environments/campus/revisions")
        assert [entry["id"] for entry in json.loads(revisions)] == [before]
        assert not description_children(tight.pid)


def test_the_fusing_child_dies_with_a_killed_server(tmp_path, campus_update):
    with _server(tmp_path) as doomed:
        assert_bounded_work_dies_with_the_server(doomed, lambda: _merge_quietly(doomed, campus_update))


def _merge_quietly(server, update: bytes) -> None:
    try:
        _merge(server, update)
    except (OSError, ValueError):
        pass  # the server was killed under the request
