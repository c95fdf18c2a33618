"""The JSON API for robots: environments, robots, map requests, map downloads.

Each view only adapts a data function of ``kb/`` to HTTP; the web pages call the same
functions. Writes that store what a caller sends need ``Authorization: Bearer TOKEN``;
reads, and map requests that only name stored resources, are public.
"""

from __future__ import annotations

import functools
import gzip
import json

from flask import Blueprint, Response, jsonify, request, url_for

from kb.service.environments import (add_octomap_revision, attach_semantic_map,
                                     environment_facts, environment_record, is_current,
                                     list_environments, list_revisions, merge_octomap_update,
                                     register_environment, upload_occupancy_map)
from kb.service.events import event_stream
from kb.service.remaking import job_progress
from kb.service.webhooks import (create_subscription, delete_subscription, list_deliveries,
                                 list_subscriptions, subscription_record)
from kb.errors import BadInput, UnsupportedMediaType
from kb.mapping.scans import SensorModel
from kb.robot.xacro_expansion import parse_xacro_arguments
from kb.service.maps import open_map_file, read_map
from kb.service.scans import ScanFile, insert_environment_scans
from kb.service.voxels import voxel_views
from kb.service.robots import list_robots, register_robot, robot_record
from kb.service.requests import MapRequest, map_service
from server.app import current_kb

api = Blueprint("api", __name__, url_prefix="/api")

#: Downloads never change under their URL (their id is a content hash), so caches may
#: keep them for a year without asking again.
IMMUTABLE = "public, max-age=31536000, immutable"


def requires_token(view):
    """Refuse the request (401, or 403 for a revoked token) without a valid bearer token."""
    @functools.wraps(view)
    def guarded(*args, **kwargs):
        token_name()
        return view(*args, **kwargs)
    return guarded


def token_name() -> str:
    """The name of the request's token (checked again: cheap, and never stale)."""
    return current_kb().tokens.authenticate(request.headers.get("Authorization"))


def _upload(name: str, *, required: bool = True) -> tuple[bytes | None, str | None]:
    """The bytes and file name of multipart field ``name``."""
    if request.mimetype != "multipart/form-data":
        raise UnsupportedMediaType("send this request as multipart/form-data")
    stored = request.files.get(name)
    if stored is None:
        if name in request.form:
            return request.form[name].encode("utf-8"), None
        if required:
            raise BadInput(f"the multipart field {name!r} (a file) is missing", code="missing_file")
        return None, None
    return stored.read(), stored.filename


def _turtle_wanted() -> bool:
    best = request.accept_mimetypes.best_match(["application/json", "text/turtle"])
    return best == "text/turtle"


def _turtle(iri: str) -> Response:
    return Response(current_kb().graph_turtle(iri), mimetype="text/turtle")


# -- environments ------------------------------------------------------------------

@api.get("/environments")
def environments():
    return jsonify(list_environments(current_kb()))


@api.post("/environments")
@requires_token
def create_environment():
    octomap, octomap_name = _upload("octomap", required=False)
    description, description_name = _upload("description", required=False)
    record = register_environment(
        current_kb(), request.form.get("uid", ""), octomap=octomap, octomap_name=octomap_name,
        label=request.form.get("label"), floor_height=request.form.get("floor_height", 0.0),
        description=description, description_name=description_name)
    response = jsonify(record)
    response.status_code = 201
    response.headers["Location"] = url_for("api.environment", uid=record["uid"])
    return response


@api.get("/environments/<uid>")
def environment(uid: str):
    record = environment_record(current_kb(), uid)
    return _turtle(record["iri"]) if _turtle_wanted() else jsonify(record)


@api.post("/environments/<uid>/octomaps")
@requires_token
def add_octomap(uid: str):
    octomap, name = _upload("octomap")
    return jsonify(add_octomap_revision(current_kb(), uid, octomap, name, author=token_name())), 201


@api.post("/environments/<uid>/octomap-updates")
@requires_token
def merge_octomap(uid: str):
    update, name = _upload("octomap")
    return jsonify(merge_octomap_update(current_kb(), uid, update, name, author=token_name())), 201


@api.get("/environments/<uid>/revisions")
def revisions(uid: str):
    return jsonify(list_revisions(current_kb(), uid))


@api.get("/environments/<uid>/remaking")
def remaking(uid: str):
    return jsonify(job_progress(current_kb(), environment_facts(current_kb(), uid)["iri"]))


@api.post("/environments/<uid>/scans")
@requires_token
def add_scans(uid: str):
    if request.mimetype != "multipart/form-data":
        raise UnsupportedMediaType("send scans as multipart/form-data")
    uploads = request.files.getlist("scan")
    poses = _poses(len(uploads))
    files = [ScanFile(upload.read(), upload.filename, pose) for upload, pose in zip(uploads, poses)]
    model = {name: request.form[name] for name in ("prob_hit", "prob_miss", "clamp_min", "clamp_max")
             if request.form.get(name)}
    record = insert_environment_scans(
        current_kb(), uid, files, resolution=request.form.get("resolution") or None,
        max_range=_number_field("max_range", -1.0), sensor_model=SensorModel(**model),
        author=token_name())
    return jsonify(record), 201


def _poses(count: int) -> list:
    """The ``poses`` field (or sidecar file): a JSON array with one pose (or null) per scan."""
    text, _ = _upload("poses", required=False)
    if text is None:
        return [None] * count
    try:
        poses = json.loads(text)
    except ValueError as error:
        raise BadInput(f"'poses' is not JSON: {error}", code="bad_pose") from None
    if not isinstance(poses, list) or len(poses) != count:
        raise BadInput(f"'poses' must be a JSON array of {count} entries (a pose or null per "
                       f"scan file, in order), got {str(text[:80])!r}", code="bad_pose")
    return poses


def _number_field(name: str, default: float) -> float:
    value = request.form.get(name)
    if value in (None, ""):
        return default
    try:
        return float(value)
    except ValueError:
        raise BadInput(f"{name} must be a number, got {value!r}", code=f"bad_{name}") from None


@api.post("/environments/<uid>/semantic-maps")
@requires_token
def add_semantic_map(uid: str):
    data, name = _upload("semantic_map")
    return jsonify(attach_semantic_map(current_kb(), uid, data, name)), 201


@api.post("/environments/<uid>/maps")
@requires_token
def add_occupancy_map(uid: str):
    yaml_data, _ = _upload("yaml")
    image, _ = _upload("image")
    return jsonify(upload_occupancy_map(current_kb(), uid, yaml_data, image)), 201


# -- robots ------------------------------------------------------------------------

@api.get("/robots")
def robots():
    return jsonify(list_robots(current_kb()))


def description_fields() -> dict:
    """The form fields of a description upload beside the file: a package ZIP's top ``file``
    and the xacro ``arg`` fields (``name:=value``, repeatable)."""
    return {"top_file": request.form.get("file") or None,
            "xacro_arguments": parse_xacro_arguments(request.form.getlist("arg"))}


@api.post("/robots")
@requires_token
def create_robot():
    description, name = _upload("description")
    uid = request.form.get("uid", "")
    environment = request.form.get("environment") or None
    same_layer = map_service(current_kb()).same_layer(environment) if environment else None
    register_robot(current_kb(), uid, description, name, laser=request.form.get("laser") or None,
                   same_layer=same_layer, **description_fields())
    response = jsonify(robot_record(current_kb(), uid))
    response.status_code = 201
    response.headers["Location"] = url_for("api.robot", uid=uid)
    return response


@api.get("/robots/<uid>")
def robot(uid: str):
    record = robot_record(current_kb(), uid)
    return _turtle(record["iri"]) if _turtle_wanted() else jsonify(record)


# -- map requests and maps ------------------------------------------------------------

@api.post("/map-requests")
def map_request():
    if not request.is_json:
        raise UnsupportedMediaType("send the map request as application/json")
    body = request.get_json(silent=True)
    if body is None:
        raise BadInput("the request body is not valid JSON", code="bad_json")
    parsed = MapRequest.from_json(body)
    if parsed.srdl is not None:
        # Attaching a description stores it: that is a write.
        current_kb().tokens.authenticate(request.headers.get("Authorization"))
    return jsonify(map_service(current_kb()).request(parsed))


@api.get("/maps/<map_id>")
def map_metadata(map_id: str):
    knowledge_base = current_kb()
    record = read_map(knowledge_base, map_id)
    if _turtle_wanted():
        return _turtle(record.iri)
    body = record.to_json(knowledge_base)
    environment = knowledge_base.uid_of(record.environment, "environments")
    if environment is not None:
        body["current"] = is_current(record, environment_facts(knowledge_base, environment))
    return jsonify(body)


@api.get("/maps/<map_id>/voxels")
def map_voxels(map_id: str):
    """The boxes a 3D view draws (binary, see kb.mapping.voxels), gzipped."""
    answer = voxel_views(current_kb()).answer(map_id, request.args.get("max_boxes"),
                                                request.args.get("free") in ("1", "true"))
    if request.if_none_match.contains(answer.etag):
        return _not_modified(answer.etag)
    if "gzip" in request.accept_encodings:
        response = Response(answer.gzipped, mimetype="application/octet-stream")
        response.headers["Content-Encoding"] = "gzip"
    else:
        response = Response(gzip.decompress(answer.gzipped), mimetype="application/octet-stream")
    response.headers["Vary"] = "Accept-Encoding"
    response.set_etag(answer.etag)
    response.headers["Cache-Control"] = IMMUTABLE
    response.headers["X-Voxel-Depth"] = str(answer.depth)
    return response


@api.get("/maps/<map_id>.<role>")
def map_download(map_id: str, role: str):
    knowledge_base = current_kb()
    record = read_map(knowledge_base, map_id)
    if role in record.files and request.if_none_match.contains(record.files[role].sha256):
        return _not_modified(record.files[role].sha256)
    # Streamed: a large OctoMap is sent in chunks as the blob store reads them, and the
    # WSGI server closes the reader when the response ends (even an aborted one).
    reader, stored = open_map_file(knowledge_base, record, role)
    response = Response(reader, mimetype=stored.media_type)
    response.content_length = reader.size
    response.set_etag(stored.sha256)
    response.headers["Cache-Control"] = IMMUTABLE
    response.headers["Content-Disposition"] = f'attachment; filename="{stored.file_name}"'
    return response


def _not_modified(tag: str) -> Response:
    response = Response(status=304)
    response.set_etag(tag)
    response.headers["Cache-Control"] = IMMUTABLE
    return response


# -- subscribers: webhooks and the event stream -----------------------------------------

def _json_body() -> object:
    if not request.is_json:
        raise UnsupportedMediaType("send this request as application/json")
    body = request.get_json(silent=True)
    if body is None:
        raise BadInput("the request body is not valid JSON", code="bad_json")
    return body


@api.post("/subscriptions")
def create_webhook():
    owner = token_name()
    record = create_subscription(current_kb(), _json_body(), owner)
    response = jsonify(record)
    response.status_code = 201
    response.headers["Location"] = url_for("api.webhook", subscription_id=record["id"])
    return response


@api.get("/subscriptions")
@requires_token
def webhooks():
    return jsonify(list_subscriptions(current_kb()))


@api.get("/subscriptions/<subscription_id>")
@requires_token
def webhook(subscription_id: str):
    return jsonify(subscription_record(current_kb(), subscription_id))


@api.delete("/subscriptions/<subscription_id>")
@requires_token
def remove_webhook(subscription_id: str):
    delete_subscription(current_kb(), subscription_id)
    return Response(status=204)


@api.get("/subscriptions/<subscription_id>/deliveries")
@requires_token
def deliveries(subscription_id: str):
    return jsonify(list_deliveries(current_kb(), subscription_id))


@api.get("/events")
def events():
    """Server-Sent Events of one environment (``?environment=UID``) or of all."""
    knowledge_base = current_kb()
    environment = request.args.get("environment")
    iri = environment_facts(knowledge_base, environment)["iri"] if environment else None
    after = request.headers.get("Last-Event-ID", request.args.get("last_event_id"))
    if after is not None and (len(after) > 64 or not after.replace("-", "").isdigit()):
        raise BadInput("Last-Event-ID must be an event id the server sent", code="bad_event_id")
    stream = event_stream(knowledge_base, after, iri)  # 503 here if every slot is taken
    response = Response(stream, mimetype="text/event-stream")  # closed by werkzeug: slot freed
    response.headers["Cache-Control"] = "no-cache"
    response.headers["X-Accel-Buffering"] = "no"  # nginx: pass each event on at once
    return response
