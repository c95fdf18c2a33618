"""Map requests in the knowledge base's terms: generation, exact reuse, concurrency, errors."""

from __future__ import annotations

import threading

import pytest

from kb.service.demo import DEMO_URDF, hospital_room_voxels
from kb.service.environments import environment_record, register_environment
from kb.errors import BadInput, Conflict, NotFound
from kb.mapping.grid import localization_map, navigation_map, to_pgm
from kb.service.maps import map_file, read_map
from kb.mapping.octomap import octomap_from_voxels, read_octomap, write_bt
from kb.service.robots import register_robot
from kb.service.requests import MapRequest, map_service
from tests.robots_for_tests import mobile_robot_urdf


@pytest.fixture
def room_bt() -> bytes:
    occupied, free, corner = hospital_room_voxels()
    return write_bt(octomap_from_voxels(occupied, free, 0.05, corner))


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


def test_the_maps_follow_the_extraction_rules(stocked, room_bt):
    answer = ask(stocked, environment="room", robot="rover")
    maps = by_kind(answer)
    octomap = read_octomap(room_bt)
    laser = answer["laser"]["height"]
    assert laser == pytest.approx(0.25)
    record = read_map(stocked, maps["localization"]["id"])
    pgm, _ = map_file(stocked, record, "pgm")
    assert pgm == to_pgm(localization_map(octomap, laser))
    navigation = read_map(stocked, maps["navigation"]["id"])
    # The rover's body spans 0.02 m (its base) to 1.02 m (its mast); the band starts
    # 0.05 m of clearance above the bottom: [0.07, 1.02) covers layers 1 to 20.
    assert (navigation.parameters["first_layer"], navigation.parameters["last_layer"]) == (1, 20)
    pgm, _ = map_file(stocked, navigation, "pgm")
    assert pgm == to_pgm(navigation_map(octomap, 0.07, 1.02))


def test_the_navigation_map_shows_the_table_top_the_laser_cannot_see(stocked):
    maps = by_kind(ask(stocked, environment="room", robot="rover"))
    localization = read_map(stocked, maps["localization"]["id"])
    navigation = read_map(stocked, maps["navigation"]["id"])
    from kb.mapping.grid import read_map_server

    def grid(record):
        yaml_bytes, _ = map_file(stocked, record, "yaml")
        image, _ = map_file(stocked, record, "pgm")
        return read_map_server(yaml_bytes, image)

    local, nav = grid(localization), grid(navigation)
    # The table top spans x 5.0–6.2, y 2.0–2.8; its middle has no leg.
    column = int(round((5.6 - local.origin[0]) / local.resolution))
    row = int(round((2.4 - local.origin[1]) / local.resolution))
    assert local.cells[row, column] == 0
    assert nav.cells[row, column] == 100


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
    low = by_kind(ask(stocked, environment="room", robot="rover"))
    raised = by_kind(ask(stocked, environment="room", robot="rover", joint_positions={"tray_lift_joint": 0.3}))
    assert raised["localization"]["id"] == low["localization"]["id"]
    assert raised["navigation"]["parameters"]["last_layer"] > low["navigation"]["parameters"]["last_layer"]
    with pytest.raises(BadInput):
        ask(stocked, environment="room", robot="rover", joint_positions={"tray_lift_joint": 2.0})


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
