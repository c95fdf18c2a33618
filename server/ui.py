"""The web pages for people: the same data functions as the API, rendered as HTML."""

from __future__ import annotations

from flask import Blueprint, Response, render_template, request, url_for
from rdflib import URIRef
from rdflib.namespace import RDFS

from kb.service.environments import environment_record, list_environments
from kb.errors import BadInput, NotFound, RoboEarthError
from kb.mapping.grid import CHANGE_RGB, difference_png, read_map_server
from kb.service.descriptions import validate_upload
from kb.service.maps import map_file, read_map
from kb.service.robots import list_robots, robot_record
from kb.service.requests import MapRequest, map_service
from kb.service.voxels import octomap_record_of
from kb.vocab import PREFIXES
from server.app import current_kb

ui = Blueprint("ui", __name__)


@ui.app_template_filter("measure")
def measure(value):
    """Numbers as people read them: at most four decimals, no float noise."""
    if isinstance(value, float):
        return f"{value:.4f}".rstrip("0").rstrip(".") if value == value else "NaN"
    return "" if value is None else value


#: What each change colour means, for every legend (the colours are CHANGE_RGB's).
CHANGE_LABELS = {"newly_occupied": "newly occupied", "newly_free": "newly free",
                 "now_unknown": "changed to unknown"}


@ui.app_template_global()
def change_legend() -> list[tuple[str, str, str]]:
    """(name, label, CSS colour) of each kind of change, in the PNGs' colours."""
    return [(name, CHANGE_LABELS[name], "#%02x%02x%02x" % rgb) for name, rgb in CHANGE_RGB.items()]


@ui.get("/")
def home():
    knowledge_base = current_kb()
    rows = knowledge_base.run("maps")  # newest first
    latest = [read_map(knowledge_base, map_id).to_json(knowledge_base)
              for map_id in (knowledge_base.uid_of(str(row["map"]), "maps") for row in rows.rows[:10])
              if map_id is not None]
    counts = {"environments": len(list_environments(knowledge_base)),
              "robots": len(list_robots(knowledge_base)), "maps": len(rows)}
    return render_template("home.html", counts=counts, latest=latest)


@ui.get("/environments")
def environments():
    return render_template("environments.html", environments=list_environments(current_kb()))


@ui.get("/environments/<uid>")
def environment(uid: str):
    record = environment_record(current_kb(), uid)
    extent = record["octomap"]["parameters"].get("extent") if record["octomap"] else None
    view = {"voxels": url_for("api.map_voxels", map_id=record["octomap"]["id"]), "slabs": []} \
        if record["octomap"] else None
    return render_template("environment.html", record=record, extent=extent, view=view,
                           turtle=current_kb().graph_turtle(record["iri"]))


@ui.get("/robots")
def robots():
    return render_template("robots.html", robots=list_robots(current_kb()))


@ui.get("/robots/<uid>")
def robot(uid: str):
    return render_template("robot.html", record=robot_record(current_kb(), uid))


@ui.get("/maps/<map_id>")
def map_page(map_id: str):
    knowledge_base = current_kb()
    record = read_map(knowledge_base, map_id)
    derived = []
    for source in record.derived_from:
        for kind, endpoint in (("maps", "ui.map_page"), ("robots", "ui.robot"), ("environments", "ui.environment")):
            uid = knowledge_base.uid_of(source, kind)
            if uid is not None:
                key = "map_id" if kind == "maps" else "uid"
                derived.append({"href": url_for(endpoint, **{key: uid}), "label": f"{kind[:-1]} {uid[:16]}"})
    agent = next((str(o) for s, p, o in knowledge_base.run("map-provenance", map=URIRef(record.iri))
                  if p == RDFS.label), None)
    return render_template("map.html", record=record.to_json(knowledge_base),
                           provenance={"derived_from": derived, "agent": agent},
                           view=_view3d(knowledge_base, record))


def _view3d(knowledge_base, record) -> dict | None:
    """What the 3D view of a map page draws: its OctoMap, and for a generated map the
    slab of heights it was cut from (the laser's layer, or the body's band)."""
    try:
        octomap_record_of(knowledge_base, record)
    except NotFound:
        return None
    slabs = []
    if record.kind in ("localization", "navigation") and "min_z" in record.parameters:
        robots = [knowledge_base.uid_of(robot, "robots") or robot for robot in record.robots]
        what = "laser plane" if record.kind == "localization" else "body band"
        slabs.append({"kind": record.kind, "min_z": record.parameters["min_z"],
                      "max_z": record.parameters["max_z"], "robots": robots,
                      "label": f"The {what} of {', '.join(robots) or 'the robots served'}: "
                               f"{record.parameters['min_z']:.3f} to {record.parameters['max_z']:.3f} m"})
    return {"voxels": url_for("api.map_voxels", map_id=record.id), "slabs": slabs}


@ui.route("/request", methods=["GET", "POST"])
def map_request():
    knowledge_base = current_kb()
    environments, robots_ = list_environments(knowledge_base), list_robots(knowledge_base)
    source = request.form if request.method == "POST" else request.args
    chosen = {"environment": source.get("environment", environments[0]["uid"] if environments else ""),
              "robot": source.get("robot", robots_[0]["uid"] if robots_ else ""),
              "joints": source.get("joints", "")}
    context = {"environments": environments, "robots": robots_, "chosen": chosen, "answer": None, "error": None}
    if request.method == "POST":
        try:
            answer = map_service(knowledge_base).request(MapRequest.from_json({
                "environment": chosen["environment"], "robot": chosen["robot"],
                "joint_positions": _joint_lines(chosen["joints"])}))
        except RoboEarthError as error:
            context["error"] = error.message
        else:
            maps = {entry["kind"]: entry for entry in answer["maps"]}
            _, count = _difference(maps["localization"]["id"], maps["navigation"]["id"])
            context.update(answer=answer, localization=maps["localization"], navigation=maps["navigation"],
                           only_navigation=count)
    return render_template("request.html", **context)


def _joint_lines(text: str) -> dict[str, float]:
    positions = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        name, separator, value = line.partition("=")
        try:
            positions[name.strip()] = float(value)
        except ValueError:
            raise BadInput(f"joint positions, line {number}: write name=value, got {line!r}",
                           code="bad_joint") from None
        if not separator:
            raise BadInput(f"joint positions, line {number}: write name=value, got {line!r}", code="bad_joint")
    return positions


def _grid(map_id: str):
    knowledge_base = current_kb()
    record = read_map(knowledge_base, map_id)
    yaml_bytes, _ = map_file(knowledge_base, record, "yaml")
    image, _ = map_file(knowledge_base, record, "pgm")
    return read_map_server(yaml_bytes, image)


def _difference(localization: str, navigation: str) -> tuple[bytes, int]:
    return difference_png(_grid(localization), _grid(navigation))


@ui.get("/difference/<localization>/<navigation>.png")
def difference_image(localization: str, navigation: str):
    image, _ = _difference(localization, navigation)
    response = Response(image, mimetype="image/png")
    response.headers["Cache-Control"] = "public, max-age=31536000, immutable"
    return response


@ui.get("/query")
def query():
    knowledge_base = current_kb()
    text = request.args.get("query", "")
    result, error = None, None
    if text.strip():
        try:
            result = _table(knowledge_base.public_query(text))
        except RoboEarthError as failure:
            error = failure.message
    return render_template("query.html", text=text, result=result, error=error,
                           examples=list(knowledge_base.queries.values()), prefixes=PREFIXES)


def _table(answer) -> dict:
    """A query answer as rows of cells, IRIs of our resources linked to their pages."""
    if isinstance(answer, bool):
        return {"boolean": answer, "columns": [], "rows": []}
    if isinstance(answer, list):
        columns = ["subject", "predicate", "object"]
        rows = [[_cell(term) for term in triple] for triple in answer]
    else:
        columns = answer.variables
        rows = [[_cell(row.get(name)) for name in columns] for row in answer]
    return {"boolean": None, "columns": columns, "rows": rows}


def _cell(term) -> dict:
    if term is None:
        return {"text": "", "href": None}
    text = str(term)
    knowledge_base = current_kb()
    for kind, endpoint, key in (("environments", "ui.environment", "uid"), ("robots", "ui.robot", "uid"),
                                ("maps", "ui.map_page", "map_id")):
        uid = knowledge_base.uid_of(text, kind)
        if uid is not None:
            return {"text": text, "href": url_for(endpoint, **{key: uid})}
    if isinstance(term, URIRef) and text.startswith(("http://", "https://")):
        return {"text": text, "href": text}
    return {"text": text, "href": None}


@ui.route("/validate", methods=["GET", "POST"])
def validate():
    report, error, status = None, None, 200
    if request.method == "POST":
        upload = request.files.get("description")
        if upload is None or not upload.filename:
            error, status = "choose a file to validate", 400
        else:
            try:
                from server.api import description_fields

                report = validate_upload(current_kb(), upload.read(), upload.filename,
                                         **description_fields()).to_json()
            except RoboEarthError as failure:
                # The page says why, with the status the API would answer (413 at a limit).
                error, status = failure.message, failure.status
    return render_template("validate.html", report=report, error=error), status
