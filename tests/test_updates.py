"""A changing world in the knowledge base's terms: updates fused into revisions, maps
remade for the robots served, with their changes, and the events that tell of it."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from kb.errors import BadInput, Conflict
from kb.knowledge import KnowledgeBase
from kb.mapping.fusion import fuse_octomaps
from kb.mapping.grid import map_changes, read_map_server
from kb.mapping.octomap import octomap_from_voxels, read_octomap, write_bt, write_ot
from kb.service.demo import DEMO_URDF, hospital_room_voxels
from kb.service.environments import (add_octomap_revision, environment_record, list_revisions,
                                     merge_octomap_update, register_environment)
from kb.service.events import events_after, latest_event_id
from kb.service.maps import map_file, read_map
from kb.service.remaking import job_progress, run_next_job
from kb.service.requests import MapRequest, map_service
from kb.service.robots import register_robot


@pytest.fixture
def room():
    occupied, free, corner = hospital_room_voxels()
    return occupied, free, corner


@pytest.fixture
def stocked(knowledge_base, room):
    occupied, free, corner = room
    register_environment(knowledge_base, "room", octomap=write_bt(octomap_from_voxels(occupied, free, 0.05, corner)))
    register_robot(knowledge_base, "rover", DEMO_URDF.encode(), "rover.urdf")
    return knowledge_base


def ask(knowledge_base, robot="rover"):
    answer = map_service(knowledge_base).request(MapRequest.from_json({"environment": "room", "robot": robot}))
    return {entry["kind"]: entry for entry in answer["maps"]}


def a_box_update(room, value=True) -> bytes:
    """An update that says: a box stands in the middle of the room, at laser height."""
    occupied, free, corner = room
    box = np.zeros_like(occupied)
    nx, ny, _ = occupied.shape
    box[nx // 2 - 4:nx // 2 + 4, ny // 2 - 4:ny // 2 + 4, 2:12] = True
    return write_bt(octomap_from_voxels(box, np.zeros_like(box), 0.05, corner))


def run_jobs(knowledge_base) -> int:
    done = 0
    while run_next_job(knowledge_base):
        done += 1
    return done


def test_an_update_is_fused_into_a_new_current_revision(stocked, room):
    before = environment_record(stocked, "room")["octomap"]
    revision = merge_octomap_update(stocked, "room", a_box_update(room), author="robot-7")
    assert revision["current"] and revision["revision_of"] == before["id"]
    assert revision["author"] == "robot-7" and revision["change"] == "update"
    assert revision["changed_voxels"] > 0
    record = environment_record(stocked, "room")
    assert record["octomap"]["id"] == revision["id"]  # the new revision became current
    assert [r["id"] for r in list_revisions(stocked, "room")] == [revision["id"], before["id"]]
    stored, _ = map_file(stocked, read_map(stocked, revision["id"]), "ot")
    original = read_octomap(map_file(stocked, read_map(stocked, before["id"]), "bt")[0])
    expected = fuse_octomaps(original, read_octomap(a_box_update(room))).octomap
    assert stored == write_ot(expected)  # .ot keeps the fused log-odds


def test_an_update_of_another_resolution_is_refused_and_nothing_changes(stocked, room):
    occupied, free, corner = room
    generation = stocked.generation
    with pytest.raises(BadInput) as error:
        merge_octomap_update(stocked, "room", write_bt(octomap_from_voxels(occupied, free, 0.1, corner)))
    assert error.value.code == "resolution_mismatch"
    assert stocked.generation == generation


def test_an_update_needs_a_map_to_merge_into(knowledge_base, room):
    register_environment(knowledge_base, "bare", description=b"@prefix x: <http://x/> . x:a x:b x:c .")
    with pytest.raises(Conflict):
        merge_octomap_update(knowledge_base, "bare", a_box_update(room))


def test_a_revision_supersedes_the_maps_and_remakes_them_for_the_robots_served(stocked, room):
    old = ask(stocked)
    revision = merge_octomap_update(stocked, "room", a_box_update(room), author="robot-7")
    progress = job_progress(stocked)
    assert progress["counts"]["pending"] == 2
    # Until remade, the old maps are no longer current; the next request would make new ones.
    listed = {m["id"]: m for m in environment_record(stocked, "room")["maps"]}
    assert listed[old["localization"]["id"]]["current"] is False
    assert run_jobs(stocked) == 2 and job_progress(stocked)["counts"]["done"] == 2
    new = ask(stocked)
    for kind in ("localization", "navigation"):
        assert new[kind]["generated"] is False  # answered without computation
        assert new[kind]["id"] != old[kind]["id"] and new[kind]["supersedes"] == old[kind]["id"]
        assert read_map(stocked, old[kind]["id"]).superseded_by == new[kind]["iri"]
        assert new[kind]["robots"] == ["rover"]
    # The box is at laser height: the localization map gained occupied cells, and the
    # counts are the cells that differ between the two grids.
    changes = new["localization"]["changes"]
    assert changes["newly_occupied"] > 0
    grids = []
    for entry in (old["localization"], new["localization"]):
        record = read_map(stocked, entry["id"])
        grids.append(read_map_server(map_file(stocked, record, "yaml")[0], map_file(stocked, record, "pgm")[0]))
    counts, png = map_changes(*grids)
    assert counts == changes
    assert map_file(stocked, read_map(stocked, new["localization"]["id"]), "changes")[0] == png
    assert json.loads(events_after(stocked)[0]["data"])["revision"] == revision["id"]


def test_events_tell_of_the_revision_and_of_each_map(stocked, room):
    ask(stocked)
    start = latest_event_id(stocked)
    revision = merge_octomap_update(stocked, "room", a_box_update(room))
    run_jobs(stocked)
    events = events_after(stocked, start, stocked.iri("environments", "room"))
    kinds = [event["type"] for event in events]
    assert kinds == ["octomap.revised"] + ["map.generated", "map.superseded"] * 2
    assert [event["id"] for event in events] == sorted(event["id"] for event in events)
    bodies = [json.loads(event["data"]) for event in events]
    assert bodies[0]["revision"] == revision["id"] and bodies[0]["remaking"] == 2
    generated = [b for b in bodies if b["type"] == "map.generated"]
    superseded = [b for b in bodies if b["type"] == "map.superseded"]
    assert {b["map"] for b in generated} == {b["superseded_by"] for b in superseded}
    assert all(set(b["changes"]) == {"newly_occupied", "newly_free", "now_unknown"} for b in generated)
    assert events_after(stocked, events[-1]["id"]) == []


def test_a_whole_new_octomap_is_a_revision_too_and_remakes_maps(stocked, room):
    occupied, free, corner = room
    ask(stocked)
    moved = np.roll(occupied, 3, axis=0) & ~free
    add_octomap_revision(stocked, "room", write_bt(octomap_from_voxels(moved, free & ~moved, 0.05, corner)),
                         author="surveyor")
    revisions = list_revisions(stocked, "room")
    assert revisions[0]["change"] == "upload" and revisions[0]["author"] == "surveyor"
    assert revisions[0]["revision_of"] == revisions[1]["id"]
    assert run_jobs(stocked) == 2


def test_pending_jobs_survive_a_restart(tmp_path, settings, room):
    occupied, free, corner = room
    on_disk = KnowledgeBase(settings)
    try:
        register_environment(on_disk, "room", octomap=write_bt(octomap_from_voxels(occupied, free, 0.05, corner)))
        register_robot(on_disk, "rover", DEMO_URDF.encode(), "rover.urdf")
        ask(on_disk)
        merge_octomap_update(on_disk, "room", a_box_update(room))
    finally:
        on_disk.close()
    reopened = KnowledgeBase(settings)
    try:
        assert job_progress(reopened)["counts"]["pending"] == 2
        assert run_jobs(reopened) == 2
        assert ask(reopened)["navigation"]["generated"] is False
    finally:
        reopened.close()


def test_the_queue_is_bounded(settings, room):
    occupied, free, corner = room
    bounded = KnowledgeBase(settings.replace(remake_queue_limit=1), in_memory=True)
    try:
        register_environment(bounded, "room", octomap=write_bt(octomap_from_voxels(occupied, free, 0.05, corner)))
        register_robot(bounded, "rover", DEMO_URDF.encode(), "rover.urdf")
        ask(bounded)
        assert merge_octomap_update(bounded, "room", a_box_update(room))["id"]
        assert job_progress(bounded)["counts"]["pending"] == 1
        # The map left out is made on the next request instead.
        assert run_jobs(bounded) == 1
        answer = ask(bounded)
        assert sum(entry["generated"] for entry in answer.values()) == 1
    finally:
        bounded.close()


def test_a_second_handle_sees_the_first_ones_events(knowledge_base, stocked, room):
    # Two KnowledgeBase handles over one store: what one writes the other reads, as two
    # processes over a remote store would.
    other = KnowledgeBase(knowledge_base.settings, store=knowledge_base.store)
    start = latest_event_id(other)
    merge_octomap_update(knowledge_base, "room", a_box_update(room))
    assert [e["type"] for e in events_after(other, start)] == ["octomap.revised"]


def test_a_changed_voxel_count_of_zero_for_an_update_that_says_nothing_new(stocked, room):
    occupied, free, corner = room
    same = write_bt(octomap_from_voxels(occupied, free, 0.05, corner))
    assert merge_octomap_update(stocked, "room", same)["changed_voxels"] == 0


def test_bad_update_bytes_are_refused(stocked):
    with pytest.raises(BadInput):
        merge_octomap_update(stocked, "room", b"not an octomap at all")




def test_an_event_stream_on_one_handle_hears_a_write_through_another_within_a_second(knowledge_base, stocked, room):
    from kb.service.events import event_stream

    other = KnowledgeBase(knowledge_base.settings.replace(event_poll_interval=0.05), store=knowledge_base.store)
    stream = iter(event_stream(other, None, other.iri("environments", "room")))
    assert next(stream).startswith("retry:")
    merge_octomap_update(knowledge_base, "room", a_box_update(room))
    written = time.monotonic()
    chunk = next(stream)
    assert time.monotonic() - written < 1.0
    assert "event: octomap.revised" in chunk
    stream.close()
