"""Each error code, caused the way a caller would cause it, asserted by name with a message
that names the problem; nothing is stored by a refused write.

Codes answered over HTTP are checked in the rendered body (``{"error": {"code", "message"}}``)
and status; codes of the library and the command line, on the exception.
"""

from __future__ import annotations

import io
import os
import signal
import threading
import time

import numpy as np
import pytest

from kb.errors import BadInput, Conflict, CorruptData, RoboEarthError
from kb.knowledge import KnowledgeBase
from kb.mapping.grid import band_layers
from kb.mapping.octomap import octomap_from_voxels, write_bt
from kb.robot.description import description_format
from kb.robot.kinematics import link_pose
from kb.robot.urdf import read_urdf
from kb.service.demo import DEMO_URDF
from kb.settings import Settings
from server.app import create_app
from tests.robot_fixtures import MOBILE
from tests.test_api import auth, request_maps, room_bt, stocked, token, upload_environment, upload_robot  # noqa: F401

ENDLESS = ("SELECT (COUNT(*) AS ?c) WHERE { "
           + " ".join(f"VALUES ?{v} {{ {' '.join(str(n) for n in range(100))} }}" for v in "vwxyz") + " }")


def refused(response, status: int, code: str, *named: str) -> dict:
    """The error body of ``response``, checked: status, code, and each of ``named`` in its message."""
    body = response.get_json()
    assert response.status_code == status, body
    assert body["error"]["code"] == code, body
    for word in named:
        assert word in body["error"]["message"], body
    return body["error"]


def multipart(client, path, auth, **fields):
    data = {name: (io.BytesIO(value), f"{name}.bin") if isinstance(value, bytes) else value
            for name, value in fields.items()}
    return client.post(path, data=data, headers=auth, content_type="multipart/form-data")


# -- the SPARQL endpoint ---------------------------------------------------------------

def test_a_query_body_in_another_charset_is_415_bad_charset(client):
    response = client.post("/sparql", data="ASK {}".encode("latin-1"),
                           content_type="application/sparql-query; charset=latin-1")
    refused(response, 415, "bad_charset", "latin-1")


def test_a_query_body_that_is_not_utf8_is_bad_encoding(client):
    response = client.post("/sparql", data=b"ASK { \xff }", content_type="application/sparql-query")
    refused(response, 400, "bad_encoding", "UTF-8")


def test_a_query_string_that_is_not_utf8_is_bad_encoding(client):
    # A raw byte in the URL (werkzeug's own reading raised UnicodeDecodeError: a 500).
    response = client.get("/sparql", environ_overrides={"QUERY_STRING": "query=ASK%7B%7D&x=\xff"})
    refused(response, 400, "bad_encoding", "UTF-8")
    events = client.get("/api/events", environ_overrides={"QUERY_STRING": "environment=\xff"})
    refused(events, 400, "bad_encoding", "query string")


def test_two_queries_in_one_request_are_multiple_queries(client):
    refused(client.get("/sparql?query=ASK%7B%7D&query=ASK%7B%7D"), 400, "multiple_queries", "got 2")
    both = client.post("/sparql?query=ASK%7B%7D", data=b"ASK {}", content_type="application/sparql-query")
    refused(both, 400, "multiple_queries", "not both")


def test_an_answer_the_chosen_format_cannot_hold_is_query_failed(client):
    # JSON-LD has no RDF 1.2 triple terms: the writer fails, and the caller is told why.
    query = "CONSTRUCT { <urn:s> <urn:p> ?t } WHERE { BIND(<<( <urn:a> <urn:b> <urn:c> )>> AS ?t) }"
    response = client.get("/sparql", query_string={"query": query}, headers={"Accept": "application/ld+json"})
    refused(response, 400, "query_failed", "JSON-LD")


def test_a_named_query_refuses_a_parameter_it_does_not_declare(knowledge_base):
    with pytest.raises(BadInput) as caught:
        knowledge_base.run("environments", colour="red")
    assert caught.value.code == "unknown_parameter"
    assert "colour" in caught.value.message and "environment" in caught.value.message


def test_a_query_worker_killed_under_a_query_is_query_worker_failed(tmp_path):
    knowledge_base = KnowledgeBase(Settings.load(
        {"data": str(tmp_path / "data"), "query_time_limit": 20.0, "query_workers": 1}, environ={}))
    try:
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")
        (worker,) = knowledge_base._worker_pool().worker_pids()
        killer = threading.Timer(1.0, os.kill, (worker, signal.SIGKILL))
        killer.start()
        started = time.monotonic()
        with pytest.raises(RoboEarthError) as caught:
            knowledge_base.public_answer(ENDLESS)
        killer.join()
        assert caught.value.code == "query_worker_failed" and caught.value.status == 500
        assert "worker" in caught.value.message
        assert time.monotonic() - started < 10
        assert knowledge_base.public_answer("ASK {}").body.endswith(b"true}")  # replaced
    finally:
        knowledge_base.close()


# -- environments ----------------------------------------------------------------------

def test_an_environment_uid_that_is_taken_is_environment_exists(stocked, auth, room_bt, knowledge_base):
    before = sorted(knowledge_base.store.graph_names())
    refused(upload_environment(stocked, auth, room_bt, label="Another"), 409, "environment_exists", "'room'")
    assert sorted(knowledge_base.store.graph_names()) == before


@pytest.mark.parametrize("floor_height", ["high", "inf", "20000"])
def test_a_floor_height_that_is_not_metres_is_bad_floor_height(client, auth, room_bt, knowledge_base, floor_height):
    response = upload_environment(client, auth, room_bt, floor_height=floor_height)
    refused(response, 400, "bad_floor_height", "floor_height", floor_height)
    assert knowledge_base.store.graph_names() == []


def test_a_robot_upload_without_its_description_is_missing_file(client, auth):
    response = client.post("/api/robots", data={"uid": "r"}, headers=auth, content_type="multipart/form-data")
    refused(response, 400, "missing_file", "'description'")


def test_an_empty_octomap_file_is_empty_upload(client, auth, knowledge_base):
    refused(upload_environment(client, auth, b""), 400, "empty_upload", "empty")
    assert knowledge_base.store.graph_names() == []


def test_an_octomap_claiming_too_many_nodes_is_octomap_too_large(client, auth, knowledge_base):
    claim = b"# Octomap OcTree binary file\nid OcTree\nsize 999999999999\nres 0.05\ndata\n" + b"\x00" * 64
    refused(upload_environment(client, auth, claim), 400, "octomap_too_large", "999999999999")
    assert knowledge_base.store.graph_names() == []


def test_an_octomap_without_a_resolution_is_bad_octomap(client, auth, knowledge_base):
    headless = b"# Octomap OcTree binary file\nid OcTree\nsize 1\ndata\n\x00\x00"
    refused(upload_environment(client, auth, headless), 400, "bad_octomap", "'res'")
    assert knowledge_base.store.graph_names() == []


def test_a_semantic_map_without_the_individual_is_not_a_semantic_map(stocked, auth, knowledge_base):
    before = sorted(knowledge_base.store.graph_names())
    turtle = b"@prefix ex: <http://example.org/> .\nex:kitchen a ex:Room .\n"
    response = multipart(stocked, "/api/environments/room/semantic-maps", auth, semantic_map=turtle)
    refused(response, 400, "not_a_semantic_map", "SemanticEnvironmentMap")
    assert sorted(knowledge_base.store.graph_names()) == before


def test_an_uploaded_map_with_a_bad_resolution_is_bad_map(stocked, auth, knowledge_base):
    before = sorted(knowledge_base.store.graph_names())
    pgm = b"P5\n2 2\n255\n" + bytes([0, 254, 205, 0])
    response = multipart(stocked, "/api/environments/room/maps", auth,
                         yaml=b"image: map.pgm\nresolution: -1\norigin: [0, 0, 0]\n", image=pgm)
    refused(response, 400, "bad_map", "resolution")
    assert sorted(knowledge_base.store.graph_names()) == before


def test_an_uploaded_map_of_too_many_pixels_is_grid_too_large(stocked, auth):
    giant = b"P5\n100000 100000\n255\n" + bytes(16)
    response = multipart(stocked, "/api/environments/room/maps", auth,
                         yaml=b"image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\n"
                              b"occupied_thresh: 0.65\nfree_thresh: 0.196\n", image=giant)
    refused(response, 400, "grid_too_large", "100000 x 100000")


# -- robots ----------------------------------------------------------------------------

def test_an_xml_document_that_is_neither_urdf_nor_rdf_is_bad_description(client, auth, knowledge_base):
    response = upload_robot(client, auth, b"<?xml version='1.0'?><html><body/></html>", name="page.xml")
    refused(response, 400, "bad_description", "<html>")
    with pytest.raises(BadInput) as caught:
        description_format(b"<?xml version='1.0'?>")
    assert caught.value.code == "bad_description"
    assert knowledge_base.store.graph_names() == []


def test_a_urdf_joint_of_an_unknown_type_is_bad_urdf(client, auth, knowledge_base):
    urdf = DEMO_URDF.replace('type="fixed"', 'type="hinge"', 1).encode()
    refused(upload_robot(client, auth, urdf), 400, "bad_urdf", "'hinge'")
    assert knowledge_base.store.graph_names() == []


def test_rdf_that_describes_no_robot_is_bad_srdl(client, auth, knowledge_base):
    turtle = b"@prefix ex: <http://example.org/> .\nex:chair a ex:Furniture .\n"
    refused(upload_robot(client, auth, turtle, name="chair.ttl"), 400, "bad_srdl", "UrdfLink")
    assert knowledge_base.store.graph_names() == []


def test_a_joint_without_a_pose_on_the_chain_is_joint_without_pose():
    model = read_urdf(MOBILE)
    joint = model.chain("base_laser_link")[-1]
    joint.origin = None
    with pytest.raises(BadInput) as caught:
        link_pose(model, "base_laser_link", {})
    assert caught.value.code == "joint_without_pose"
    assert repr(joint.name) in caught.value.message


# -- map requests ----------------------------------------------------------------------

def test_a_field_of_the_wrong_type_is_bad_field(stocked):
    refused(request_maps(stocked, environment=5, robot="rover"), 400, "bad_field", "environment must be a string")


def test_an_environment_query_that_binds_no_environment_is_bad_environment_query(stocked):
    response = request_maps(stocked, environment_query="ASK { ?s ?p ?o }", robot="rover")
    refused(response, 400, "bad_environment_query", "?environment")


def test_an_environment_query_matching_two_is_ambiguous_and_none_is_no_environment(stocked, auth, room_bt):
    assert upload_environment(stocked, auth, room_bt, uid="room2").status_code == 201
    query = ("PREFIX re: <http://www.roboearth.org/kb/mapservice#> "
             "SELECT ?environment WHERE { ?environment a re:Environment }")
    error = refused(request_maps(stocked, environment_query=query, robot="rover"), 409,
                    "ambiguous_environment", "room, room2")
    assert error["details"] == {"matched": ["room", "room2"]}
    none = query.replace("}", '. ?environment re:uid "none" }')
    refused(request_maps(stocked, environment_query=none, robot="rover"), 409, "no_environment", "no environment")


def test_an_environment_without_an_octomap_is_no_octomap(client, auth, knowledge_base):
    description = b"@prefix ex: <http://example.org/> .\nex:ward a ex:Room .\n"
    response = client.post("/api/environments", headers=auth, content_type="multipart/form-data",
                           data={"uid": "ward", "description": (io.BytesIO(description), "ward.ttl")})
    assert response.status_code == 201, response.get_json()
    assert upload_robot(client, auth, DEMO_URDF.encode()).status_code == 201
    before = sorted(knowledge_base.store.graph_names())
    error = refused(request_maps(client, environment="ward", robot="rover"), 409, "no_octomap", "'ward'")
    assert "/api/environments/ward/octomaps" in error["message"]
    assert sorted(knowledge_base.store.graph_names()) == before


def test_an_octomap_without_leaves_is_empty_octomap(client, auth):
    nothing = np.zeros((2, 2, 2), bool)
    empty = write_bt(octomap_from_voxels(nothing, nothing, 0.05, (0, 0, 0)))
    assert upload_environment(client, auth, empty).status_code == 201
    assert upload_robot(client, auth, DEMO_URDF.encode()).status_code == 201
    refused(request_maps(client, environment="room", robot="rover"), 400, "empty_octomap", "no leaves")


def test_a_laser_the_robot_does_not_have_is_unknown_laser(stocked):
    response = request_maps(stocked, environment="room", robot="rover", laser="no_such_scanner")
    refused(response, 400, "unknown_laser", "'no_such_scanner'", "base_laser_link")


def test_a_ground_clearance_above_the_robot_is_empty_band(tmp_path, room_bt):
    settings = Settings.load({"data": str(tmp_path / "data"), "ground_clearance": 1.5}, environ={})
    knowledge_base = KnowledgeBase(settings, in_memory=True)
    try:
        client = create_app({"KNOWLEDGE_BASE": knowledge_base, "TESTING": True}).test_client()
        auth = {"Authorization": f"Bearer {knowledge_base.tokens.create('t')}"}
        assert upload_environment(client, auth, room_bt).status_code == 201
        assert upload_robot(client, auth, DEMO_URDF.encode()).status_code == 201
        refused(request_maps(client, environment="room", robot="rover"), 400, "empty_band", "ground clearance 1.5")
    finally:
        knowledge_base.close()


def test_a_band_upside_down_is_bad_input_naming_both_bounds():
    with pytest.raises(BadInput) as caught:
        band_layers(1.0, 0.5, 0.05)
    assert caught.value.code == "bad_input"
    assert caught.value.message == "min_z must be below max_z, got min_z=1.0, max_z=0.5"


def test_a_body_that_is_not_json_is_bad_json(stocked):
    response = stocked.post("/api/map-requests", data=b"{not json", content_type="application/json")
    refused(response, 400, "bad_json", "JSON")


# -- stored data, settings, tokens, the store ------------------------------------------

def test_a_damaged_stored_file_is_corrupt_data(stocked, knowledge_base):
    answer = request_maps(stocked, environment="room", robot="rover").get_json()
    localization = next(entry for entry in answer["maps"] if entry["kind"] == "localization")
    sha = localization["files"]["png"]["sha256"]
    path = knowledge_base.blobs.path(sha)
    path.write_bytes(path.read_bytes()[:-1] + b"\x00")
    refused(stocked.get(localization["links"]["png"]), 500, "corrupt_data", sha)
    with pytest.raises(CorruptData) as caught:
        knowledge_base.blobs.get(sha)
    assert caught.value.code == "corrupt_data"


def test_an_unreadable_token_file_is_bad_token_file(client, knowledge_base, room_bt, token):
    knowledge_base.tokens.path.write_text("{ half a json")
    refused(upload_environment(client, {"Authorization": f"Bearer {token}"}, room_bt), 500, "bad_token_file",
            "tokens.json")


def test_a_token_name_taken_twice_is_token_exists(knowledge_base):
    knowledge_base.tokens.create("robot-1")
    with pytest.raises(Conflict) as caught:
        knowledge_base.tokens.create("robot-1")
    assert caught.value.code == "token_exists" and "'robot-1'" in caught.value.message


def test_settings_name_a_bad_value_and_an_unknown_name():
    with pytest.raises(BadInput) as caught:
        Settings.load(environ={"ROBOEARTH_QUERY_TIME_LIMIT": "soon"})
    assert caught.value.code == "bad_setting" and "ROBOEARTH_QUERY_TIME_LIMIT='soon'" in caught.value.message
    with pytest.raises(BadInput) as caught:
        Settings.load({"colour": "red"}, environ={})
    assert caught.value.code == "unknown_setting" and "'colour'" in caught.value.message


def test_a_store_another_handle_holds_is_store_unavailable(tmp_path):
    settings = Settings.load({"data": str(tmp_path / "data")}, environ={})
    holder = KnowledgeBase(settings)
    try:
        with pytest.raises(RoboEarthError) as caught:
            KnowledgeBase(settings)
        assert caught.value.code == "store_unavailable" and caught.value.status == 503
        assert str(tmp_path / "data" / "store") in caught.value.message
    finally:
        holder.close()


def test_an_unexpected_failure_is_internal_error_without_its_details(knowledge_base, monkeypatch):
    import server.api

    def broken(_):
        raise RuntimeError("secret detail of the failure")

    monkeypatch.setattr(server.api, "list_environments", broken)
    client = create_app({"KNOWLEDGE_BASE": knowledge_base}).test_client()
    error = refused(client.get("/api/environments"), 500, "internal_error", "server log")
    assert "secret" not in error["message"]


@pytest.mark.parametrize("spare, accepted", [(0, True), (-1, False)])
def test_the_upload_limit_admits_a_file_of_exactly_its_size(tmp_path, room_bt, spare, accepted):
    from kb.errors import PayloadTooLarge
    from kb.service.environments import register_environment

    limit = len(room_bt) + spare
    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path), "max_upload_bytes": limit}, environ={}),
                                   in_memory=True)
    try:
        if accepted:
            assert register_environment(knowledge_base, "room", octomap=room_bt)["octomap"] is not None
        else:
            with pytest.raises(PayloadTooLarge) as caught:
                register_environment(knowledge_base, "room", octomap=room_bt)
            assert caught.value.code == "payload_too_large"
            assert f"{len(room_bt)} bytes; the limit is {limit} bytes" in caught.value.message
            assert knowledge_base.store.graph_names() == []
    finally:
        knowledge_base.close()


def test_a_method_a_route_does_not_take_is_method_not_allowed_with_allow(client):
    response = client.delete("/api/environments")
    refused(response, 405, "method_not_allowed", "method")
    assert {"GET", "POST"} <= {method.strip() for method in response.headers["Allow"].split(",")}


# -- scans, voxels, xacro, package ZIPs, S3 (the parts that came with issues 11-15) -----

def _code_of(call) -> tuple[str, str]:
    with pytest.raises(RoboEarthError) as caught:
        call()
    return caught.value.code, caught.value.message


def test_scan_and_voxel_refusals_name_their_value():
    from kb.mapping.scans import encode_octomap, insert_scans, scan_update
    from kb.mapping.voxels import voxel_cut

    solid = np.ones((2, 2, 2), bool)
    octomap = octomap_from_voxels(solid, ~solid, 0.1, (0, 0, 0))
    code, message = _code_of(lambda: encode_octomap(octomap, "png"))
    assert code == "bad_format" and "'png'" in message
    code, message = _code_of(lambda: voxel_cut(octomap, 0))
    assert code == "bad_max_boxes" and "got 0" in message
    code, message = _code_of(lambda: insert_scans([], "fine"))
    assert code == "bad_resolution" and "'fine'" in message
    points = np.array([[5.0, 0.0, 0.0]])
    code, message = _code_of(lambda: scan_update(points, np.zeros(3), 0.05, max_voxels=10))
    assert code == "too_many_voxels" and "ROBOEARTH_SCAN_MAX_VOXELS" in message


def test_a_scan_file_over_the_point_cap_is_too_many_points():
    from kb.mapping.scan_files import read_scan_file

    text = b"".join(b"%d 0 0\n" % n for n in range(1, 12))
    code, message = _code_of(lambda: read_scan_file(text, name="cloud.xyz", max_points=10, max_bytes=1 << 20))
    assert code == "too_many_points" and "10 points" in message


def test_xacro_refusals(tmp_path):
    from kb.robot.xacro_expansion import expand_xacro, parse_xacro_arguments

    code, message = _code_of(lambda: parse_xacro_arguments(["no-value"]))
    assert code == "bad_xacro_argument" and "'no-value'" in message

    def robot(expression: str):
        path = tmp_path / "robot.urdf.xacro"
        path.write_text('<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro">'
                        f'<link name="${{{expression}}}"/></robot>')
        return lambda: expand_xacro(path)

    code, message = _code_of(robot("'%s' % 1"))
    assert code == "xacro_refused" and "'%'" in message
    code, message = _code_of(robot("'a' * 10**8"))
    assert code == "xacro_too_large" and "the limit is" in message


def _zip(*entries) -> bytes:
    import zipfile

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for info, data in entries:
            archive.writestr(info, data)
    return buffer.getvalue()


def test_package_zip_refusals(tmp_path):
    import zipfile

    from kb.robot.packages import PackageLimits, extract_package_zip

    def refused_zip(data, limits=PackageLimits()):
        return _code_of(lambda: extract_package_zip(data, tmp_path / "unpacked", limits))

    code, message = refused_zip(_zip(("a.urdf", b"x"), ("b.urdf", b"y")), PackageLimits(max_files=1))
    assert code == "zip_too_many_files" and "2 entries" in message
    code, message = refused_zip(_zip(("../escape.urdf", b"x")))
    assert code == "zip_path_outside" and "'../escape.urdf'" in message
    link = zipfile.ZipInfo("link.urdf")
    link.external_attr = 0o120777 << 16
    code, message = refused_zip(_zip((link, b"/etc/passwd")))
    assert code == "zip_link" and "'link.urdf'" in message
    plain = bytearray(_zip(("locked.urdf", b"x")))
    central = plain.index(b"PK\x01\x02")  # the central directory's entry: its flag word at +8
    plain[central + 8] |= 0x1                # writestr clears the flag; a forged archive need not
    code, message = refused_zip(bytes(plain))
    assert code == "zip_encrypted" and "'locked.urdf'" in message
    code, message = refused_zip(_zip(("zeros.stl", bytes(4 << 20))))
    assert code == "zip_ratio" and "'zeros.stl'" in message
    assert not (tmp_path / "unpacked").exists() or not any((tmp_path / "unpacked").rglob("*.urdf"))


def test_an_unreachable_s3_store_is_storage_unavailable(monkeypatch):
    from kb.blobs.s3 import S3BlobStore
    from tests.live_server import free_port

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    store = S3BlobStore("maps", endpoint_url=f"http://127.0.0.1:{free_port()}")
    code, message = _code_of(lambda: store.get("0" * 64))
    assert code == "storage_unavailable" and "cannot be used" in message


def test_bounded_work_that_fails_or_finds_no_free_child_is_named():
    from kb.bounded import BoundedRunner

    runner = BoundedRunner(time_limit=30.0, memory_limit_mib=0, concurrency=1, what="the test work")
    code, message = _code_of(lambda: runner.run(int, "not a number"))
    assert code == "bounded_work_failed" and "ValueError" in message
    busy = BoundedRunner(time_limit=0.2, memory_limit_mib=0, concurrency=1, what="the test work")
    assert busy._slots.acquire()  # the one child slot taken, as a running job takes it
    code, message = _code_of(lambda: busy.run(int, "1"))
    assert code == "busy" and "busy with the test work" in message


# -- revisions, fusion, events, webhooks (issue 13) ------------------------------------

def test_a_subscription_to_an_unknown_event_is_bad_events(knowledge_base):
    from kb.service.webhooks import create_subscription

    code, message = _code_of(lambda: create_subscription(
        knowledge_base, {"url": "https://8.8.8.8/", "events": ["map.deleted"]}, "me"))
    assert code == "bad_events" and "non-empty list of" in message


def test_an_event_id_the_server_never_sent_is_bad_event_id(client):
    refused(client.get("/api/events", headers={"Last-Event-ID": "not-an-id"}), 400, "bad_event_id", "Last-Event-ID")


def test_overlapping_cubes_in_an_update_are_overlapping_leaves():
    from kb.mapping.fusion import fuse_log_odds

    solid = np.ones((2, 2, 2), bool)
    tree = octomap_from_voxels(solid, ~solid, 0.1, (0, 0, 0))
    origin = np.array([[0, 0, 0], [0, 0, 0]], np.int64)
    code, message = _code_of(lambda: fuse_log_odds(tree, origin, np.array([2, 1]), np.array([0.4, 0.4], np.float32)))
    assert code == "overlapping_leaves" and "overlap" in message


def _unchanged(tree):
    """A fusion that changes nothing (module level: it runs in a bounded child, so it pickles)."""
    return tree, 0


def test_a_revision_that_keeps_losing_the_race_is_busy_environment(stocked, knowledge_base, monkeypatch):
    import kb.service.environments as environments

    monkeypatch.setattr(environments, "_commit_revision", lambda *args, **kwargs: None)  # another always won
    code, message = _code_of(lambda: environments.merge_into_current(
        knowledge_base, "room", _unchanged, "update.ot", author=None, change="test"))
    assert code == "busy_environment" and "send it again" in message
