"""The HTTP API over Flask's client: uploads, auth, downloads, errors, the OpenAPI document."""

from __future__ import annotations

import io
import zipfile

import pytest
import yaml

from kb.blobs import CHUNK_BYTES
from kb.service.demo import DEMO_URDF, hospital_room_voxels
from kb.mapping.octomap import octomap_from_voxels, write_bt
from tests.conftest import shared_file
from tests.service_client import multipart


@pytest.fixture
def token(knowledge_base):
    return knowledge_base.tokens.create("tester")


@pytest.fixture
def auth(token):
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def room_bt() -> bytes:
    occupied, free, corner = hospital_room_voxels()
    return write_bt(octomap_from_voxels(occupied, free, 0.05, corner))


def upload_environment(client, auth, octomap: bytes, uid="room", **fields):
    data = {"uid": uid, "label": "A room", "floor_height": "0.0", **fields}
    if octomap is not None:
        data["octomap"] = (io.BytesIO(octomap), "room.bt")
    return client.post("/api/environments", data=data, headers=auth, content_type="multipart/form-data")


def upload_robot(client, auth, description: bytes, uid="rover", name="rover.urdf"):
    return client.post("/api/robots", data={"uid": uid, "description": (io.BytesIO(description), name)},
                       headers=auth, content_type="multipart/form-data")


@pytest.fixture
def stocked(client, auth, room_bt):
    assert upload_environment(client, auth, room_bt).status_code == 201
    assert upload_robot(client, auth, DEMO_URDF.encode()).status_code == 201
    return client


def request_maps(client, **body):
    return client.post("/api/map-requests", json=body)


# -- writes need a token ----------------------------------------------------------------

def test_writes_without_a_token_are_unauthorized(client, room_bt):
    response = upload_environment(client, {}, room_bt)
    assert response.status_code == 401
    assert response.get_json()["error"]["code"] == "unauthorized"
    assert client.get("/api/environments").get_json() == []


def test_a_revoked_token_is_forbidden(client, knowledge_base, token, room_bt):
    knowledge_base.tokens.revoke("tester")
    response = upload_environment(client, {"Authorization": f"Bearer {token}"}, room_bt)
    assert response.status_code == 403
    assert response.get_json()["error"]["code"] == "token_revoked"


def test_a_wrong_token_is_unauthorized(client, room_bt):
    response = upload_environment(client, {"Authorization": "Bearer not-a-token"}, room_bt)
    assert response.status_code == 401


# -- environments ----------------------------------------------------------------------

def test_an_uploaded_environment_is_listed_with_its_octomap(stocked):
    listed = stocked.get("/api/environments").get_json()
    assert [e["uid"] for e in listed] == ["room"]
    record = stocked.get("/api/environments/room").get_json()
    assert record["label"] == "A room"
    assert record["octomap"]["parameters"]["resolution"] == pytest.approx(0.05)
    assert record["octomap"]["parameters"]["leaves"] > 0
    turtle = stocked.get("/api/environments/room", headers={"Accept": "text/turtle"})
    assert turtle.mimetype == "text/turtle" and b"re:Environment" in turtle.data


@pytest.mark.parametrize("mangle, named", [
    (lambda data: data[: len(data) // 2], "truncated"),
    (lambda data: data + b"\x00trailing", "9 bytes after its last node"),
    (lambda data: b"# Octomap OcTree binary file\nid OcTree\nsize 10\nres -1\ndata\n" + data[200:],
     "resolution must be from 0.001 to 100 metres, got -1.0"),
    (lambda data: b"not an octomap at all", "not an OctoMap file"),
])
def test_a_corrupted_octomap_upload_is_refused_and_nothing_is_stored(client, auth, room_bt, knowledge_base,
                                                                     mangle, named):
    response = upload_environment(client, auth, mangle(room_bt))
    assert response.status_code == 400
    error = response.get_json()["error"]
    assert error["code"] == "bad_octomap" and named in error["message"], error
    assert knowledge_base.store.graph_names() == []


def test_an_upload_over_the_size_limit_is_413_and_nothing_is_stored(tmp_path, room_bt):
    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings
    from server.app import create_app

    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path), "max_upload_bytes": 1000}, environ={}),
                                   in_memory=True)
    token = knowledge_base.tokens.create("t")
    client = create_app({"KNOWLEDGE_BASE": knowledge_base}).test_client()
    response = upload_environment(client, {"Authorization": f"Bearer {token}"}, room_bt)
    assert response.status_code == 413
    assert response.get_json()["error"]["code"] == "payload_too_large"
    assert knowledge_base.store.graph_names() == []


def test_an_existing_uid_is_a_conflict(stocked, auth, room_bt):
    response = upload_environment(stocked, auth, room_bt)
    assert response.status_code == 409
    assert response.get_json()["error"]["code"] == "environment_exists"


@pytest.mark.parametrize("uid", ['x" } ; DROP ALL ; #', "../etc", "a b", ""])
def test_a_hostile_uid_is_refused(client, auth, room_bt, knowledge_base, uid):
    response = upload_environment(client, auth, room_bt, uid=uid)
    assert response.status_code == 400
    assert knowledge_base.store.graph_names() == []


def test_roboearths_environment_files_import_and_sparql_finds_the_room_by_number(client, auth, knowledge_base):
    description = shared_file("environments/ias_hospital_room_octomap.owl").read_bytes()
    response = client.post("/api/environments", headers=auth, content_type="multipart/form-data",
                           data={"uid": "ias-hospital-room", "label": "IAS hospital room",
                                 "description": (io.BytesIO(description), "ias_hospital_room_octomap.owl")})
    assert response.status_code == 201, response.get_json()
    rows = knowledge_base.run("room-by-number", roomNumber="3001")
    assert [knowledge_base.uid_of(str(r["environment"]), "environments") for r in rows] == ["ias-hospital-room"]
    assert str(rows.rows[0]["floorNumber"]) == "3"
    assert str(rows.rows[0]["street"]) == "Karlstrasse"


def test_a_semantic_map_attaches_and_comes_back_in_map_answers(stocked, auth):
    semantic = shared_file("environments/ias_hospital_room.owl").read_bytes()
    response = stocked.post("/api/environments/room/semantic-maps", headers=auth,
                            content_type="multipart/form-data",
                            data={"semantic_map": (io.BytesIO(semantic), "ias_hospital_room.owl")})
    assert response.status_code == 201, response.get_json()
    answer = request_maps(stocked, environment="room", robot="rover").get_json()
    assert "semantic" in {entry["kind"] for entry in answer["maps"]}


def test_an_uploaded_map_server_map_is_validated_and_served(stocked, auth):
    folder = shared_file("maps/turtlebot3_world_nav2/map.yaml").parent
    response = stocked.post("/api/environments/room/maps", headers=auth, content_type="multipart/form-data",
                            data={"yaml": (io.BytesIO((folder / "map.yaml").read_bytes()), "map.yaml"),
                                  "image": (io.BytesIO((folder / "map.pgm").read_bytes()), "map.pgm")})
    assert response.status_code == 201, response.get_json()
    assert response.get_json()["parameters"]["width"] == 384
    broken = stocked.post("/api/environments/room/maps", headers=auth, content_type="multipart/form-data",
                          data={"yaml": (io.BytesIO(b"image: x.pgm\nresolution: -1\n"), "map.yaml"),
                                "image": (io.BytesIO((folder / "map.pgm").read_bytes()), "map.pgm")})
    assert broken.status_code == 400


# -- map requests and downloads ---------------------------------------------------------

def test_a_map_request_answers_the_maps_and_their_links(stocked):
    response = request_maps(stocked, environment="room", robot="rover")
    assert response.status_code == 200, response.get_json()
    answer = response.get_json()
    assert answer["environment"] == "room" and answer["robot"] == "rover"
    kinds = [entry["kind"] for entry in answer["maps"]]
    assert kinds[:3] == ["octomap", "localization", "navigation"]
    for entry in answer["maps"][1:3]:
        assert set(entry["links"]) >= {"self", "pgm", "yaml", "png", "zip"}


def test_every_answer_says_the_application_s_own_time(stocked):
    # W3C Server-Timing, which benchmarks/scale.py reads as the server time of a request.
    for response in (request_maps(stocked, environment="room", robot="rover"),
                     request_maps(stocked, environment="nowhere", robot="rover"), stocked.get("/healthz")):
        name, duration = response.headers["Server-Timing"].split(";dur=")
        assert name == "app" and float(duration) >= 0


def test_downloads_carry_their_hash_and_are_immutable(stocked):
    answer = request_maps(stocked, environment="room", robot="rover").get_json()
    localization = next(e for e in answer["maps"] if e["kind"] == "localization")
    for role in ("pgm", "yaml", "png", "zip"):
        response = stocked.get(localization["links"][role])
        assert response.status_code == 200
        assert response.headers["Cache-Control"] == "public, max-age=31536000, immutable"
        etag = response.headers["ETag"].strip('"')
        import hashlib

        assert etag == hashlib.sha256(response.data).hexdigest()
        again = stocked.get(localization["links"][role], headers={"If-None-Match": f'"{etag}"'})
        assert again.status_code == 304 and again.data == b""


def test_a_large_octomap_download_streams_in_chunks(client, auth):
    campus = shared_file("octomaps/fr_campus.bt").read_bytes()
    assert len(campus) > 2 * CHUNK_BYTES - 1
    # Sent as bytes: the test client would spool a large file to a temporary file it never closes.
    body, content_type = multipart({"uid": "campus"}, {"octomap": ("fr_campus.bt", campus)})
    created = client.post("/api/environments", data=body, content_type=content_type, headers=auth)
    assert created.status_code == 201, created.get_json()
    link = created.get_json()["octomap"]["links"]["bt"]
    response = client.get(link, buffered=False)
    assert response.is_streamed and response.content_length == len(campus)
    chunks = list(response.response)  # as the WSGI server sends them, never the file whole
    response.close()
    assert len(chunks) >= 2 and max(map(len, chunks)) <= CHUNK_BYTES
    assert b"".join(chunks) == campus
    head = client.head(link)
    head.close()  # as a WSGI server does: the reader is closed unread (no file left open)
    assert head.status_code == 200 and head.content_length == len(campus) and head.data == b""


def test_the_zip_unpacks_into_a_yaml_and_the_image_it_names(stocked):
    answer = request_maps(stocked, environment="room", robot="rover").get_json()
    navigation = next(e for e in answer["maps"] if e["kind"] == "navigation")
    archive = zipfile.ZipFile(io.BytesIO(stocked.get(navigation["links"]["zip"]).data))
    names = archive.namelist()
    (yaml_name,) = [n for n in names if n.endswith(".yaml")]
    document = yaml.safe_load(archive.read(yaml_name))
    assert document["image"] in names
    assert archive.read(document["image"]) == stocked.get(navigation["links"]["pgm"]).data


@pytest.mark.parametrize("body, status, code, named", [
    (b"{not json", 400, "bad_json", "not valid JSON"),
    (b'{"environment": "nowhere", "robot": "rover"}', 404, "not_found", "'nowhere'"),
    (b'{"environment": "room", "robot": "nobody"}', 404, "not_found", "'nobody'"),
    (b'{"environment_query": "SELECT ?environment WHERE { ?environment ?p ?o } ; DROP ALL", "robot": "rover"}',
     400, "sparql_syntax", "syntax error"),
    (b'{"environment_query": "DROP ALL", "robot": "rover"}', 400, "update_refused", "read-only"),
])
def test_bad_map_requests_get_the_right_status(stocked, knowledge_base, body, status, code, named):
    before = sorted(knowledge_base.store.graph_names())
    response = stocked.post("/api/map-requests", data=body, content_type="application/json")
    assert response.status_code == status
    error = response.get_json()["error"]
    assert error["code"] == code and named in error["message"], error
    assert sorted(knowledge_base.store.graph_names()) == before


def test_an_environment_query_matching_two_lists_them(stocked, auth, room_bt):
    assert upload_environment(stocked, auth, room_bt, uid="room2").status_code == 201
    response = request_maps(stocked, robot="rover", environment_query=(
        "PREFIX re: <http://www.roboearth.org/kb/mapservice#> "
        "SELECT ?environment WHERE { ?environment a re:Environment }"))
    assert response.status_code == 409
    assert response.get_json()["error"]["details"]["matched"] == ["room", "room2"]


def test_attaching_an_srdl_to_a_map_request_needs_a_token(stocked):
    response = request_maps(stocked, environment="room", srdl="<rdf:RDF/>")
    assert response.status_code == 401


def test_an_unknown_map_is_404(client):
    assert client.get("/api/maps/0123abcd").status_code == 404
    assert client.get("/api/maps/0123abcd.pgm").status_code == 404


# -- the OpenAPI document -----------------------------------------------------------------

def test_the_openapi_document_describes_every_route(app, client):
    document = client.get("/openapi.json").get_json()
    assert document["openapi"].startswith("3.1")
    described = set(document["paths"])
    missing = []
    for rule in app.url_map.iter_rules():
        if rule.endpoint == "static" or rule.endpoint.startswith("ui."):
            continue
        path = rule.rule.replace("<", "{").replace(">", "}")
        path = path.replace("{path:", "{").replace("{int:", "{")
        if path not in described:
            missing.append(path)
    assert missing == []


def test_a_robot_uid_that_is_taken_is_a_conflict(stocked, auth):
    response = upload_robot(stocked, auth, DEMO_URDF.encode())
    assert response.status_code == 409
    assert response.get_json()["error"]["code"] == "robot_exists"


def test_a_robot_with_two_lasers_registers_when_the_upload_names_one(client, auth):
    two = DEMO_URDF.replace('<link name="tray_link">', '''<link name="front_laser_link">
    <collision><geometry><box size="0.05 0.05 0.05"/></geometry></collision>
  </link>
  <joint name="front_laser_joint" type="fixed">
    <parent link="base_link"/><child link="front_laser_link"/><origin xyz="0.2 0 0.4"/>
  </joint>
  <link name="tray_link">''')
    assert upload_robot(client, auth, two.encode(), uid="two").status_code == 400
    response = client.post("/api/robots", headers=auth, content_type="multipart/form-data",
                           data={"uid": "two", "laser": "base_laser_link",
                                 "description": (io.BytesIO(two.encode()), "two.urdf")})
    assert response.status_code == 201, response.get_json()
    assert response.get_json()["laser"]["link"] == "base_laser_link"


def test_a_description_may_not_speak_for_the_services_own_resources(client, auth, room_bt, knowledge_base):
    environment = knowledge_base.iri("environments", "room")
    forged = (f'<{environment}> <http://www.roboearth.org/kb/mapservice#floorHeight> '
              f'"9.0"^^<http://www.w3.org/2001/XMLSchema#double> .\n'
              f'<http://example.org/room> <http://www.w3.org/2000/01/rdf-schema#label> "Room 1" .\n').encode()
    response = client.post("/api/environments", headers=auth, content_type="multipart/form-data",
                           data={"uid": "room", "floor_height": "0.25", "octomap": (io.BytesIO(room_bt), "room.bt"),
                                 "description": (io.BytesIO(forged), "room.ttl")})
    assert response.status_code == 201, response.get_json()
    assert response.get_json()["floor_height"] == 0.25
    assert [e["floor_height"] for e in client.get("/api/environments").get_json()] == [0.25]


def test_a_token_revoked_within_one_clock_tick_is_refused_at_once(client, knowledge_base, room_bt):
    token = knowledge_base.tokens.create("quick")
    assert knowledge_base.tokens.authenticate(f"Bearer {token}") == "quick"
    knowledge_base.tokens.revoke("quick")  # the same mtime tick, more often than not
    response = upload_environment(client, {"Authorization": f"Bearer {token}"}, room_bt)
    assert response.status_code == 403


def test_a_description_with_relative_iris_and_no_base_keeps_its_triples(client, auth, knowledge_base):
    relative = b"""<?xml version="1.0"?>
<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"
         xmlns:knowrob="http://ias.cs.tum.edu/kb/knowrob.owl#">
  <knowrob:HospitalRoom rdf:about="#Room1"><knowrob:roomNumber>4711</knowrob:roomNumber></knowrob:HospitalRoom>
</rdf:RDF>"""
    response = client.post("/api/environments", headers=auth, content_type="multipart/form-data",
                           data={"uid": "ward", "description": (io.BytesIO(relative), "ward.owl")})
    assert response.status_code == 201, response.get_json()
    rows = knowledge_base.run("room-by-number", roomNumber="4711")
    assert [knowledge_base.uid_of(str(r["environment"]), "environments") for r in rows] == ["ward"]


def test_a_new_octomap_revision_becomes_current_and_map_requests_follow_it(stocked, auth, knowledge_base):
    from tests.test_service import room_with_pillar

    before = {e["kind"]: e for e in request_maps(stocked, environment="room", robot="rover").get_json()["maps"]}
    response = stocked.post("/api/environments/room/octomaps", headers=auth, content_type="multipart/form-data",
                            data={"octomap": (io.BytesIO(room_with_pillar(pillar=True)), "pillared.bt")})
    assert response.status_code == 201, response.get_json()
    current = response.get_json()["octomap"]
    assert current["id"] != before["octomap"]["id"]
    assert stocked.get("/api/environments").get_json()[0]["octomap"] == current["id"]
    after = {e["kind"]: e for e in request_maps(stocked, environment="room", robot="rover").get_json()["maps"]}
    assert after["octomap"]["id"] == current["id"]
    assert after["localization"]["id"] != before["localization"]["id"] and after["localization"]["generated"]
    refused = stocked.post("/api/environments/nowhere/octomaps", headers=auth, content_type="multipart/form-data",
                           data={"octomap": (io.BytesIO(room_with_pillar()), "room.bt")})
    assert refused.status_code == 404 and refused.get_json()["error"]["code"] == "not_found"


def test_a_body_over_the_limit_is_refused_before_any_view_reads_it(tmp_path):
    # Flask's defaults hold MAX_CONTENT_LENGTH (as None): the limit must be set, not
    # defaulted, or werkzeug reads any body. /sparql reads a direct POST's body itself.
    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings
    from server.app import create_app

    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path), "max_upload_bytes": 1000}, environ={}),
                                   in_memory=True)
    app = create_app({"KNOWLEDGE_BASE": knowledge_base})
    assert app.config["MAX_CONTENT_LENGTH"] == 1000 + 64 * 1024
    body = "ASK {}" + " " * (2 * app.config["MAX_CONTENT_LENGTH"])
    response = app.test_client().post("/sparql", data=body, headers={"Content-Type": "application/sparql-query"})
    assert response.status_code == 413
    assert response.get_json()["error"]["code"] == "payload_too_large"
