"""Map requests in the knowledge base's terms: generation, exact reuse, concurrency, errors."""

from __future__ import annotations

import threading

import pytest

from rdflib import Literal, URIRef
from rdflib.namespace import RDFS

from kb.errors import BadInput, Conflict, NotFound
from kb.knowledge import KnowledgeBase
from kb.mapping.octomap import octomap_from_voxels, write_bt
from kb.service.demo import DEMO_URDF, hospital_room_voxels
from kb.service.environments import (add_octomap_revision, attach_semantic_map, environment_record,
                                     register_environment, upload_occupancy_map)
from kb.service.maps import map_file, read_map
from kb.service.requests import MapRequest, map_service
from kb.service.robots import register_robot
from kb.settings import Settings
from kb.vocab import RE
from tests.conftest import shared_file
from tests.octomap_reference import assert_same_map, map_server_cells, octomap_leaves, reference_map
from tests.robots_for_tests import mobile_robot_urdf


def room_with_pillar(pillar: bool = False) -> bytes:
    """The demo room as a .bt; with ``pillar``, a 0.2 m square pillar at x, y 2.0-2.2 m up to 2 m."""
    occupied, free, corner = hospital_room_voxels()
    if pillar:
        occupied[44:48, 44:48, 1:41] = True
        free &= ~occupied
    return write_bt(octomap_from_voxels(occupied, free, 0.05, corner))


@pytest.fixture
def room_bt() -> bytes:
    return room_with_pillar()


def saved(tmp_path, name: str, data: bytes):
    """``data`` as a file, for pyoctomap to read."""
    path = tmp_path / name
    path.write_bytes(data)
    return path


def stored_map(knowledge_base, map_id: str):
    """The cells and origin of a stored 2D map, read from its files as map_server would."""
    record = read_map(knowledge_base, map_id)
    return map_server_cells(map_file(knowledge_base, record, "yaml")[0], map_file(knowledge_base, record, "pgm")[0])


@pytest.fixture
def stocked(knowledge_base, room_bt):
    register_environment(knowledge_base, "room", octomap=room_bt, label="Room", floor_height=0.0)
    register_robot(knowledge_base, "rover", DEMO_URDF.encode(), "rover.urdf")
    return knowledge_base


def ask(knowledge_base, **fields):
    return map_service(knowledge_base).request(MapRequest.from_json(fields))


def by_kind(answer):
    return {entry["kind"]: entry for entry in answer["maps"]}


def test_a_first_request_generates_both_maps_and_a_second_reuses_them(stocked):
    first = by_kind(ask(stocked, environment="room", robot="rover"))
    assert first["octomap"]["generated"] is False
    assert first["localization"]["generated"] is True and first["navigation"]["generated"] is True
    again = by_kind(ask(stocked, environment="room", robot="rover"))
    assert again["localization"]["generated"] is False and again["navigation"]["generated"] is False
    assert again["localization"]["id"] == first["localization"]["id"]
    assert len([m for m in environment_record(stocked, "room")["maps"] if m["kind"] != "octomap"]) == 2


def test_the_maps_follow_the_extraction_rules(stocked, room_bt, tmp_path):
    answer = ask(stocked, environment="room", robot="rover")
    maps = by_kind(answer)
    leaves = octomap_leaves(saved(tmp_path, "room.bt", room_bt))
    assert answer["laser"]["height"] == pytest.approx(0.25)
    # 0.25 m / 0.05 m: layer 5.
    assert (maps["localization"]["parameters"]["first_layer"], maps["localization"]["parameters"]["last_layer"]) == (5, 5)
    assert_same_map(stored_map(stocked, maps["localization"]["id"]), reference_map(leaves, 5, 5))
    # The rover's body spans 0.02 m (its base) to 1.02 m (its mast); the band starts
    # 0.05 m of clearance above the bottom: [0.07, 1.02) covers layers 1 to 20.
    navigation = read_map(stocked, maps["navigation"]["id"])
    assert (navigation.parameters["first_layer"], navigation.parameters["last_layer"]) == (1, 20)
    assert_same_map(stored_map(stocked, maps["navigation"]["id"]), reference_map(leaves, 1, 20))


# A robot of 0.27 m laser and a body from 0 m to 1.0 m, on floors at several heights,
# with several ground clearances. Worked by hand, resolution 0.05 m:
#   laser layer = floor((floor + 0.27) / 0.05);
#   band [floor + 0 + clearance, floor + 1.0): layers floor(bottom / 0.05) .. ceil(top / 0.05) - 1.
@pytest.mark.parametrize("floor_height, clearance, laser_layer, first, last", [
    (0.0, 0.05, 5, 1, 19),      # 0.27 -> 5.4;  [0.05, 1.00) -> 1 .. 20 - 1
    (0.40, 0.05, 13, 9, 27),    # 0.67 -> 13.4; [0.45, 1.40) -> 9 .. 28 - 1
    (0.40, 0.12, 13, 10, 27),   # 0.67 -> 13.4; [0.52, 1.40) -> 10 .. 28 - 1
    (-0.30, 0.20, -1, -2, 13),  # -0.03 -> -0.6; [-0.10, 0.70) -> -2 .. 14 - 1
])
def test_floor_height_and_ground_clearance_move_the_layers_as_worked_by_hand(
        tmp_path, room_bt, floor_height, clearance, laser_layer, first, last):
    settings = Settings.load({"data": str(tmp_path / "data"), "ground_clearance": clearance}, environ={})
    knowledge_base = KnowledgeBase(settings, in_memory=True)
    try:
        register_environment(knowledge_base, "room", octomap=room_bt, floor_height=floor_height)
        register_robot(knowledge_base, "hand", mobile_robot_urdf("hand", 0.27, 1.0), "hand.urdf")
        maps = by_kind(ask(knowledge_base, environment="room", robot="hand"))
        local, navigation = maps["localization"]["parameters"], maps["navigation"]["parameters"]
        assert (local["first_layer"], local["last_layer"]) == (laser_layer, laser_layer)
        assert (navigation["first_layer"], navigation["last_layer"]) == (first, last)
        assert navigation["floor_height"] == pytest.approx(floor_height)
        assert navigation["ground_clearance"] == pytest.approx(clearance)
        leaves = octomap_leaves(saved(tmp_path, "room.bt", room_bt))
        assert_same_map(stored_map(knowledge_base, maps["localization"]["id"]),
                        reference_map(leaves, laser_layer, laser_layer))
        assert_same_map(stored_map(knowledge_base, maps["navigation"]["id"]), reference_map(leaves, first, last))
    finally:
        knowledge_base.close()


def test_a_new_revision_becomes_current_and_the_maps_follow_it(stocked, tmp_path):
    before = by_kind(ask(stocked, environment="room", robot="rover"))
    pillared = room_with_pillar(pillar=True)
    record = add_octomap_revision(stocked, "room", pillared, "pillared.bt")
    assert record["octomap"]["id"] != before["octomap"]["id"]
    after = by_kind(ask(stocked, environment="room", robot="rover"))
    assert after["octomap"]["id"] == record["octomap"]["id"]
    for kind in ("localization", "navigation"):
        assert after[kind]["id"] != before[kind]["id"] and after[kind]["generated"] is True
        assert read_map(stocked, after[kind]["id"]).derived_from == sorted(
            [stocked.iri("maps", record["octomap"]["id"]), stocked.iri("robots", "rover")])
    leaves = octomap_leaves(saved(tmp_path, "pillared.bt", pillared))
    assert_same_map(stored_map(stocked, after["localization"]["id"]), reference_map(leaves, 5, 5))
    assert_same_map(stored_map(stocked, after["navigation"]["id"]), reference_map(leaves, 1, 20))
    cells, origin = stored_map(stocked, after["localization"]["id"])
    row, column = round((2.1 - origin[1]) / 0.05), round((2.1 - origin[0]) / 0.05)
    assert cells[row, column] == 100 and stored_map(stocked, before["localization"]["id"])[0][row, column] == 0
    # The earlier revision's maps stay, and the next request reuses the new ones.
    listed = {entry["id"] for entry in environment_record(stocked, "room")["maps"]}
    assert {before["localization"]["id"], after["localization"]["id"], before["octomap"]["id"]} <= listed
    assert all(entry["generated"] is False for entry in ask(stocked, environment="room", robot="rover")["maps"])


def _new_revision(knowledge_base):
    add_octomap_revision(knowledge_base, "room", room_with_pillar(pillar=True))
    return lambda answer: by_kind(answer)["octomap"]["id"] == environment_record(knowledge_base, "room")["octomap"]["id"]


def _semantic_map(knowledge_base):
    attach_semantic_map(knowledge_base, "room", shared_file("environments/ias_hospital_room.owl").read_bytes())
    return lambda answer: "semantic" in by_kind(answer)


def _uploaded_map(knowledge_base):
    folder = shared_file("maps/turtlebot3_world_nav2/map.yaml").parent
    upload_occupancy_map(knowledge_base, "room", (folder / "map.yaml").read_bytes(), (folder / "map.pgm").read_bytes())
    return lambda answer: "occupancy" in by_kind(answer)


def _robot_replaced(knowledge_base):
    register_robot(knowledge_base, "rover", mobile_robot_urdf("rover", 0.6, 1.5), "rover.urdf", replace=True)
    return lambda answer: answer["laser"]["height"] == pytest.approx(0.6)


def _floor_raised_by_update(knowledge_base):
    environment = knowledge_base.iri("environments", "room")
    knowledge_base.store.update(
        f"PREFIX re: <{RE}> DELETE {{ GRAPH <{environment}> {{ <{environment}> re:floorHeight ?h }} }} "
        f"INSERT {{ GRAPH <{environment}> {{ <{environment}> re:floorHeight 0.5 }} }} "
        f"WHERE {{ GRAPH <{environment}> {{ <{environment}> re:floorHeight ?h }} }}")
    return lambda answer: by_kind(answer)["localization"]["parameters"]["first_layer"] == 15  # (0.5 + 0.25) / 0.05


def _semantic_map_dropped(knowledge_base):
    dropped = by_kind(ask(knowledge_base, environment="room", robot="other"))["semantic"]["id"]
    knowledge_base.store.drop_graph(knowledge_base.iri("maps", dropped))
    return lambda answer: "semantic" not in by_kind(answer)


@pytest.mark.parametrize("write", [_new_revision, _semantic_map, _uploaded_map, _robot_replaced,
                                   _floor_raised_by_update, _semantic_map_dropped],
                         ids=lambda write: write.__name__.strip("_"))
def test_every_kind_of_write_makes_the_kept_answers_stale(stocked, write):
    register_robot(stocked, "other", mobile_robot_urdf("other", 0.4, 1.2), "other.urdf")
    if write is _semantic_map_dropped:
        _semantic_map(stocked)
    first = ask(stocked, environment="room", robot="rover")
    assert ask(stocked, environment="room", robot="rover") == {**first, "maps": [
        {**entry, "generated": False} for entry in first["maps"]]}  # kept, as it was
    holds = write(stocked)
    assert not holds(first), "the write does not change the answer: the test would prove nothing"
    assert holds(ask(stocked, environment="room", robot="rover"))


def test_the_navigation_map_shows_the_table_top_the_laser_cannot_see(stocked):
    maps = by_kind(ask(stocked, environment="room", robot="rover"))
    (local, origin), (nav, _) = (stored_map(stocked, maps[kind]["id"]) for kind in ("localization", "navigation"))
    # The table top spans x 5.0–6.2, y 2.0–2.8; its middle has no leg.
    column = round((5.6 - origin[0]) / 0.05)
    row = round((2.4 - origin[1]) / 0.05)
    assert local[row, column] == 0
    assert nav[row, column] == 100


def test_a_robot_whose_laser_is_in_the_same_voxel_layer_gets_the_same_localization_map(stocked):
    register_robot(stocked, "low", mobile_robot_urdf("low", 0.27, 1.0), "low.urdf")
    first = by_kind(ask(stocked, environment="room", robot="rover"))      # laser 0.25 m: layer 5
    second = by_kind(ask(stocked, environment="room", robot="low"))       # laser 0.27 m: layer 5
    assert second["localization"]["id"] == first["localization"]["id"]
    assert second["localization"]["generated"] is False
    assert second["navigation"]["id"] != first["navigation"]["id"]
    assert second["navigation"]["generated"] is True
    record = read_map(stocked, first["localization"]["id"])
    assert sorted(record.robots) == sorted([stocked.iri("robots", "rover"), stocked.iri("robots", "low")])


def test_concurrent_identical_requests_make_one_generation(stocked):
    answers, errors = [], []

    def request():
        try:
            answers.append(ask(stocked, environment="room", robot="rover"))
        except Exception as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=request) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    generated = [entry for answer in answers for entry in answer["maps"] if entry["generated"]]
    assert len(generated) == 2
    ids = {tuple(sorted(entry["id"] for entry in answer["maps"])) for answer in answers}
    assert len(ids) == 1


def test_joint_positions_change_the_navigation_band(stocked):
    ask(stocked, environment="room", robot="rover")  # makes the maps
    low = by_kind(ask(stocked, environment="room", robot="rover"))  # answered afresh, and kept
    raised = by_kind(ask(stocked, environment="room", robot="rover", joint_positions={"tray_lift_joint": 0.3}))
    assert raised["localization"]["id"] == low["localization"]["id"]
    assert raised["navigation"]["parameters"]["last_layer"] > low["navigation"]["parameters"]["last_layer"]
    again = by_kind(ask(stocked, environment="room", robot="rover", joint_positions={"tray_lift_joint": 0.3}))
    assert again["navigation"]["id"] == raised["navigation"]["id"] and again["navigation"]["generated"] is False
    assert by_kind(ask(stocked, environment="room", robot="rover"))["navigation"]["id"] == low["navigation"]["id"]
    with pytest.raises(BadInput) as caught:
        ask(stocked, environment="room", robot="rover", joint_positions={"tray_lift_joint": 2.0})
    assert caught.value.code == "joint_out_of_limits" and "tray_lift_joint" in caught.value.message


def test_an_environment_query_must_match_exactly_one(stocked, room_bt):
    register_environment(stocked, "room2", octomap=room_bt, label="Second room")
    query = ("PREFIX re: <http://www.roboearth.org/kb/mapservice#> "
             "SELECT ?environment WHERE { ?environment a re:Environment }")
    with pytest.raises(Conflict) as caught:
        ask(stocked, environment_query=query, robot="rover")
    assert caught.value.details == {"matched": ["room", "room2"]}
    one = query.replace("}", '. ?environment re:uid "room2" }')
    assert ask(stocked, environment_query=one, robot="rover")["environment"] == "room2"
    with pytest.raises(Conflict):
        ask(stocked, environment_query=query.replace("}", '. ?environment re:uid "none" }'), robot="rover")


@pytest.mark.parametrize("body, code", [
    ([], "bad_request_body"),
    ({"robot": "rover"}, "bad_environment"),
    ({"environment": "room", "environment_query": "SELECT * {}", "robot": "rover"}, "bad_environment"),
    ({"environment": "room"}, "bad_robot"),
    ({"environment": 'x" } ; DROP ALL ; #', "robot": "rover"}, "bad_uid"),
    ({"environment": "room", "robot": "rover", "joint_positions": {"j": "high"}}, "bad_joint"),
    ({"environment": "room", "robot": "rover", "joint_positions": {"j": float("nan")}}, "bad_joint"),
    ({"environment": "room", "robot": "rover", "colour": "red"}, "unknown_field"),
])
def test_a_malformed_request_names_its_problem(body, code):
    with pytest.raises(BadInput) as caught:
        MapRequest.from_json(body)
    assert caught.value.code == code


def test_unknown_environment_or_robot_is_not_found(stocked):
    with pytest.raises(NotFound):
        ask(stocked, environment="elsewhere", robot="rover")
    with pytest.raises(NotFound):
        ask(stocked, environment="room", robot="nobody")


def test_a_hostile_laser_name_is_an_error_not_a_query(stocked):
    before = sorted(stocked.store.graph_names())
    with pytest.raises(BadInput):
        ask(stocked, environment="room", robot="rover", laser='x" } ; DROP ALL ; #')
    assert sorted(stocked.store.graph_names()) == before


def test_an_attached_srdl_is_stored_so_the_next_request_can_name_it(stocked):
    from kb.robot.urdf import urdf_to_srdl

    srdl, _ = urdf_to_srdl(mobile_robot_urdf("tall", 0.4, 1.8))
    answer = ask(stocked, environment="room", srdl=srdl.decode())
    uid = answer["robot"]
    assert answer["laser"]["height"] == pytest.approx(0.4)
    again = ask(stocked, environment="room", robot=uid)
    assert all(entry["generated"] is False for entry in again["maps"])


def test_named_queries_list_an_environments_maps_with_their_robots_and_a_maps_provenance(stocked):
    from rdflib import URIRef
    from rdflib.namespace import PROV

    maps = by_kind(ask(stocked, environment="room", robot="rover"))
    rows = stocked.run("environment-maps", environment=URIRef(stocked.iri("environments", "room")))
    served = {str(row["kind"]): str(row.get("robots", "")) for row in rows}
    assert served["localization"] == stocked.iri("robots", "rover")
    assert served["octomap"] == ""
    provenance = stocked.run("map-provenance", map=URIRef(stocked.iri("maps", maps["navigation"]["id"])))
    sources = {str(o) for s, p, o in provenance if p == PROV.wasDerivedFrom}
    assert sources == {stocked.iri("maps", maps["octomap"]["id"]), stocked.iri("robots", "rover")}
    assert any(p == PROV.wasAssociatedWith for s, p, o in provenance)
    assert any(p == PROV.generatedAtTime for s, p, o in provenance)


def test_a_runaway_environment_query_is_stopped_like_any_public_query(tmp_path):
    import time

    from kb.errors import QueryTimeout
    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings

    hundred = " ".join(str(n) for n in range(100))
    # Counting a cross product of five 100-value tables: 10^10 rows, no memory, no data.
    endless = ("SELECT ?environment WHERE { { SELECT (COUNT(*) AS ?c) WHERE { "
               + " ".join(f"VALUES ?{v} {{ {hundred} }}" for v in "vwxyz")
               + " } } BIND(<http://localhost:5000/kb/environments/none> AS ?environment) }")
    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path / "data"), "query_time_limit": 1.0},
                                                 environ={}))
    try:
        started = time.monotonic()
        with pytest.raises(QueryTimeout):
            ask(knowledge_base, environment_query=endless, robot="rover")
        assert time.monotonic() - started < 3.0
    finally:
        knowledge_base.close()


def test_two_concurrent_registrations_of_one_uid_store_one_and_refuse_the_other(knowledge_base, room_bt):
    outcomes = []

    def register(label):
        try:
            register_environment(knowledge_base, "twice", octomap=room_bt, label=label)
            outcomes.append("stored")
        except Conflict:
            outcomes.append("conflict")

    threads = [threading.Thread(target=register, args=(f"copy {n}",)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["conflict"] * 3 + ["stored"]
    assert len(knowledge_base.run("environments")) == 1


def test_a_restart_with_another_threshold_makes_maps_of_its_own_and_keeps_the_earlier_ones(tmp_path, room_bt):
    from kb.store import OxigraphStore

    store = OxigraphStore(None)
    default, low = (KnowledgeBase(Settings.load({"data": str(tmp_path / "data"), "occupancy_threshold": threshold},
                                                environ={}), store=store) for threshold in (0.5, 0.1))
    try:
        register_environment(default, "room", octomap=room_bt)
        register_robot(default, "rover", DEMO_URDF.encode(), "rover.urdf")
        before = by_kind(ask(default, environment="room", robot="rover"))["localization"]
        after = by_kind(ask(low, environment="room", robot="rover"))["localization"]
        assert after["id"] != before["id"] and after["generated"] is True
        assert read_map(default, before["id"]).parameters["threshold"] == 0.5
        assert read_map(low, after["id"]).parameters["threshold"] == 0.1
        # At 0.1 the free leaves (p = 0.12 in a .bt) count as occupied too.
        leaves = octomap_leaves(saved(tmp_path, "room.bt", room_bt))
        assert_same_map(stored_map(default, before["id"]), reference_map(leaves, 5, 5))
        assert_same_map(stored_map(low, after["id"]), reference_map(leaves, 5, 5, threshold=0.1))
    finally:
        default.close()


GRAPH = "http://example.org/graphs/one"
THING = URIRef("http://example.org/thing")


@pytest.mark.parametrize("write", [
    lambda store: store.add_to_graph(GRAPH, [(THING, RDFS.label, Literal("added"))]),
    lambda store: store.replace_graph(GRAPH, [(THING, RDFS.label, Literal("replaced"))]),
    lambda store: store.replace_graphs({GRAPH: [(THING, RDFS.label, Literal("one"))], GRAPH + "2": []}),
    lambda store: store.drop_graph(GRAPH),
    lambda store: store.update(f"INSERT DATA {{ GRAPH <{GRAPH}> {{ <{THING}> <{RDFS.label}> 'updated' }} }}"),
], ids=["add_to_graph", "replace_graph", "replace_graphs", "drop_graph", "update"])
def test_every_kind_of_write_moves_the_generation_kept_answers_key_on(write):
    from kb.store import OxigraphStore

    store = OxigraphStore()
    store.replace_graph(GRAPH, [(THING, RDFS.label, Literal("old"))])
    before = store.generation
    write(store)
    assert store.generation > before
    failing = store.generation
    with pytest.raises(RuntimeError):  # a write that fails may still have begun: caches must not trust it
        store.update(f"DROP GRAPH <{GRAPH}absent>")
    assert store.generation > failing
