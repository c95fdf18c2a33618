"""The robot's side of the RoboEarth map service: a small HTTP client (standard library only).

A robot registers (or attaches) its description, asks for the maps of an environment and
downloads them, each checked against the sha256 the service gives as its ``ETag`` and in
the map's metadata, then unpacked so that ROS ``map_server`` loads them::

    from roboearth.client import Client

    client = Client("http://localhost:5000", token="...")
    client.register_robot("my-robot", Path("robot_description.zip"), top_file="urdf/robot.urdf.xacro")
    fetched = client.maps_for("geb079", robot="my-robot", directory=Path("maps"))
    print(fetched.localization.yaml)      # maps/ID.yaml, with maps/ID.pgm beside it

Nothing here imports the knowledge base or Flask: a robot installs this file's package and
talks HTTP.
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Client", "ServiceError", "HashMismatch", "FetchedMap", "FetchedMaps", "Event", "package_zip",
           "top_in_folder_zip"]

_CHUNK = 64 * 1024
#: Map kinds ``maps_for`` downloads for map_server.
GRID_KINDS = ("localization", "navigation")


class ServiceError(Exception):
    """The service refused a request: its HTTP status and its ``{"error": {"code", "message"}}``."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


class HashMismatch(Exception):
    """A download whose bytes do not have the sha256 the service stated; nothing was written."""


@dataclass(frozen=True)
class FetchedMap:
    """One map on disk: its id, kind, the YAML map_server loads and its image."""

    id: str
    kind: str
    yaml: Path
    image: Path


@dataclass(frozen=True)
class FetchedMaps:
    """The maps of one request on disk, and the service's answer."""

    answer: dict
    maps: list[FetchedMap] = field(default_factory=list)

    def of_kind(self, kind: str) -> FetchedMap | None:
        return next((entry for entry in self.maps if entry.kind == kind), None)

    @property
    def localization(self) -> FetchedMap | None:
        return self.of_kind("localization")

    @property
    def navigation(self) -> FetchedMap | None:
        return self.of_kind("navigation")


@dataclass(frozen=True)
class Event:
    """One event of the service's stream: its id (they sort in order), type and JSON data."""

    id: str
    type: str
    data: str

    def json(self) -> dict:
        return json.loads(self.data)


def _terminal_progress(label: str, done: int, total: int | None) -> None:
    """A progress line on standard error, rewritten in place."""
    if total:
        width = 30
        filled = int(width * done / total)
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done * 100 // total:3d}% "
                         f"{done / 1e6:.1f} MB")
    else:
        sys.stderr.write(f"\r{label} {done / 1e6:.1f} MB")
    if total is not None and done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


class Client:
    """Talks to one RoboEarth map service.

    Parameters
    ----------
    server:
        Its base URL, e.g. ``http://localhost:5000``.
    token:
        A write token (``roboearth token create``), sent as ``Authorization: Bearer``;
        needed to register or attach a description.
    progress:
        Called as ``progress(label, bytes_done, bytes_total_or_None)`` while downloading;
        ``None``: a bar on standard error when it is a terminal, else nothing.
    """

    def __init__(self, server: str, *, token: str | None = None, timeout: float = 120.0,
                 progress: Callable[[str, int, int | None], None] | None = None) -> None:
        self.server = server.rstrip("/")
        self.token = token
        self.timeout = timeout
        if progress is None and sys.stderr.isatty():
            progress = _terminal_progress
        self.progress = progress

    # -- requests ---------------------------------------------------------------------------

    def _open(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None,
              headers: Mapping[str, str] | None = None):
        request = urllib.request.Request(self.server + path, data=body, method=method)
        if content_type:
            request.add_header("Content-Type", content_type)
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        request.add_header("Accept", "application/json")
        for name, value in (headers or {}).items():
            request.add_header(name, value)
        try:
            return urllib.request.urlopen(request, timeout=self.timeout)  # noqa: S310 - the caller's server
        except urllib.error.HTTPError as error:
            raise _service_error(error) from None

    def _json(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None) -> dict:
        with self._open(method, path, body, content_type) as response:
            return json.loads(response.read().decode("utf-8"))

    def register_robot(self, uid: str, description: bytes | Path, filename: str | None = None, *,
                       top_file: str | None = None, xacro_arguments: Mapping[str, str] | None = None,
                       laser: str | None = None, environment: str | None = None) -> dict:
        """Register a robot (``POST /api/robots``) and return its record.

        ``description`` is a file's bytes or path: a URDF, xacro, SRDL, or a ZIP of its
        description package(s) whose top file is ``top_file`` (a folder is zipped with
        :func:`package_zip`). Raises :class:`ServiceError` (409 ``robot_exists`` if the uid
        is taken).
        """
        if isinstance(description, Path):
            if description.is_dir():
                filename = filename or description.name + ".zip"
                top_file = top_in_folder_zip(description, top_file)
                description = package_zip(description)
            else:
                filename = filename or description.name
                description = description.read_bytes()
        fields: list[tuple[str, str]] = [("uid", uid)]
        if top_file:
            fields.append(("file", top_file))
        fields += [("arg", f"{name}:={value}") for name, value in (xacro_arguments or {}).items()]
        if laser:
            fields.append(("laser", laser))
        if environment:
            fields.append(("environment", environment))
        body, content_type = _multipart(fields, [("description", filename or "description", description)])
        return self._json("POST", "/api/robots", body, content_type)

    def robot(self, uid: str) -> dict:
        """A registered robot's record (``GET /api/robots/{uid}``)."""
        return self._json("GET", "/api/robots/" + urllib.parse.quote(uid, safe=""))

    def request_maps(self, environment: str, *, robot: str | None = None, srdl: str | None = None,
                     laser: str | None = None, joint_positions: Mapping[str, float] | None = None) -> dict:
        """The service's answer to a map request (``POST /api/map-requests``): every map of the
        environment that suits the robot, made if missing."""
        body = {"environment": environment}
        if robot is not None:
            body["robot"] = robot
        if srdl is not None:
            body["srdl"] = srdl
        if laser is not None:
            body["laser"] = laser
        if joint_positions:
            body["joint_positions"] = {name: float(value) for name, value in joint_positions.items()}
        return self._json("POST", "/api/map-requests", json.dumps(body).encode("utf-8"), "application/json")

    def environment(self, uid: str) -> dict:
        """An environment's record (``GET /api/environments/{uid}``): its current OctoMap,
        revisions and maps."""
        return self._json("GET", "/api/environments/" + urllib.parse.quote(uid, safe=""))

    # -- the event stream -------------------------------------------------------------------

    def _event_stream(self, environment: str | None, last_event_id: str | None):
        query = "?" + urllib.parse.urlencode({"environment": environment}) if environment else ""
        headers = {"Accept": "text/event-stream"}
        if last_event_id:
            headers["Last-Event-ID"] = last_event_id
        return self._open("GET", "/api/events" + query, headers=headers)

    def latest_event_id(self, environment: str | None = None) -> str | None:
        """The id of the newest event so far (``None``: none yet): where a stream opened now
        starts, as its first comment names it."""
        with self._event_stream(environment, None) as stream:
            for raw in stream:
                line = raw.decode("utf-8").rstrip("\r\n")
                if line.startswith(": events after "):
                    start = line[len(": events after "):]
                    return None if start == "the first" else start
        return None

    def events(self, environment: str | None = None, last_event_id: str | None = None, *,
               on_reconnect: Callable[[str], None] | None = None) -> Iterator[Event]:
        """The service's events (``GET /api/events``, of one environment if given) after
        ``last_event_id``, forever: when the stream ends or fails it is reopened with
        ``Last-Event-ID`` set to the last event yielded, so none is missed or repeated.

        ``on_reconnect(message)`` hears each failure before the wait (0.5 s, doubling to
        30 s). A refusal other than a 5xx (an unknown environment) raises :class:`ServiceError`.
        """
        delay = 0.5
        while True:
            try:
                with self._event_stream(environment, last_event_id) as stream:
                    delay = 0.5
                    for event in _parse_events(stream):
                        last_event_id = event.id
                        yield event
                failure = "the stream ended"
            except ServiceError as error:
                if error.status < 500:
                    raise
                failure = str(error)
            except OSError as error:
                failure = str(error)
            if on_reconnect is not None:
                on_reconnect(f"event stream: {failure}; reconnecting in {delay:.1f} s")
            time.sleep(delay)
            delay = min(delay * 2, 30.0)

    # -- downloads --------------------------------------------------------------------------

    def download(self, map_entry: Mapping, role: str = "zip") -> bytes:
        """The bytes of one file of a map (an entry of a map request's ``maps``), checked.

        Raises
        ------
        HashMismatch
            Their sha256 is not the ``ETag`` the service sent, or not the one the map's
            metadata lists.
        ServiceError
            The service refused.
        """
        expected = (map_entry.get("files", {}).get(role) or {}).get("sha256")
        path = map_entry.get("links", {}).get(role) or f"/api/maps/{map_entry['id']}.{role}"
        digest = hashlib.sha256()
        buffer = io.BytesIO()
        with self._open("GET", path) as response:
            etag = (response.headers.get("ETag") or "").strip().removeprefix("W/").strip('"')
            total = response.headers.get("Content-Length")
            total = int(total) if total and total.isdigit() else None
            label = f"{map_entry.get('kind', 'map')} {role}"
            while chunk := response.read(_CHUNK):
                digest.update(chunk)
                buffer.write(chunk)
                if self.progress is not None:
                    self.progress(label, buffer.tell(), total)
        actual = digest.hexdigest()
        for source, stated in (("its ETag", etag), ("the map's metadata", expected)):
            if stated and stated != actual:
                raise HashMismatch(f"{path}: the download's sha256 is {actual}, but {source} says {stated}; "
                                   "nothing was written")
        if not etag and not expected:
            raise HashMismatch(f"{path}: the service stated no sha256 to check the download against")
        return buffer.getvalue()

    def save_map(self, map_entry: Mapping, directory: Path) -> FetchedMap:
        """Download a 2D map's ZIP, check it and its members, and unpack the YAML and image
        into ``directory`` (written only once every hash matched)."""
        archive = zipfile.ZipFile(io.BytesIO(self.download(map_entry, "zip")))
        files = map_entry.get("files", {})
        members = {}
        for role in ("yaml", "pgm", "png"):
            stated = files.get(role)
            if stated is None or stated.get("file_name") not in archive.namelist():
                continue
            data = archive.read(stated["file_name"])
            if hashlib.sha256(data).hexdigest() != stated["sha256"]:
                raise HashMismatch(f"{stated['file_name']} in the ZIP of map {map_entry['id']} does not "
                                   "have the sha256 the map's metadata lists; nothing was written")
            members[role] = (stated["file_name"], data)
        if "yaml" not in members or not ({"pgm", "png"} & set(members)):
            raise HashMismatch(f"the ZIP of map {map_entry['id']} lacks its YAML or its image")
        directory.mkdir(parents=True, exist_ok=True)
        written = {}
        for role, (name, data) in members.items():
            target = directory / Path(name).name
            partial = target.with_name(target.name + ".part")
            partial.write_bytes(data)
            partial.replace(target)
            written[role] = target
        return FetchedMap(str(map_entry["id"]), str(map_entry.get("kind")), written["yaml"],
                          written.get("pgm") or written["png"])

    def maps_for(self, environment: str, directory: Path, *, robot: str | None = None,
                 srdl: str | None = None, laser: str | None = None,
                 joint_positions: Mapping[str, float] | None = None,
                 kinds: Iterable[str] = GRID_KINDS) -> FetchedMaps:
        """Ask for the maps of ``environment`` for a robot and save its 2D maps of ``kinds``
        into ``directory``, checked, ready for map_server."""
        answer = self.request_maps(environment, robot=robot, srdl=srdl, laser=laser,
                                   joint_positions=joint_positions)
        wanted = set(kinds)
        saved = [self.save_map(entry, Path(directory)) for entry in answer.get("maps", [])
                 if entry.get("kind") in wanted and "zip" in entry.get("files", {})]
        return FetchedMaps(answer, saved)


def top_in_folder_zip(folder: Path, top_file: str | None) -> str | None:
    """The top file's path in :func:`package_zip` of ``folder`` (whose paths start with the
    folder's name), given it relative to the folder or already so."""
    name = Path(folder).name
    if top_file is None or top_file.startswith(name + "/"):
        return top_file
    return f"{name}/{top_file.lstrip('/')}"


def package_zip(folder: Path) -> bytes:
    """A folder of description packages as a ZIP (paths under the folder's name; no links).

    The same files give the same bytes (fixed dates), so a uid minted from its hash is stable.
    """
    folder = Path(folder)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(folder.rglob("*")):
            if path.is_file() and not path.is_symlink():
                info = zipfile.ZipInfo(f"{folder.name}/{path.relative_to(folder).as_posix()}",
                                       date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                archive.writestr(info, path.read_bytes())
    return buffer.getvalue()


def _parse_events(stream: Iterable[bytes]) -> Iterator[Event]:
    """Server-Sent Events, as the WHATWG parsing rules read them (id, event, data lines);
    only events with an id (the service gives each one)."""
    fields: dict[str, str] = {}
    data: list[str] = []
    for raw in stream:
        line = raw.decode("utf-8").rstrip("\r\n")
        if not line:
            if data and "id" in fields:
                yield Event(fields["id"], fields.get("event", "message"), "\n".join(data))
            fields, data = {}, []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "data":
            data.append(value)
        elif name in ("id", "event"):
            fields[name] = value


def _multipart(fields: list[tuple[str, str]], files: list[tuple[str, str, bytes]]) -> tuple[bytes, str]:
    boundary = "roboearth-" + uuid.uuid4().hex
    parts = []
    for name, value in fields:
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
                     + value.encode("utf-8") + b"\r\n")
    for name, file_name, data in files:
        safe = file_name.replace('"', "_").replace("\r", "_").replace("\n", "_")
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{safe}"\r\n'
                     "Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def _service_error(error: urllib.error.HTTPError) -> ServiceError:
    try:
        body = json.loads(error.read().decode("utf-8"))["error"]
        return ServiceError(error.code, str(body.get("code", "error")), str(body.get("message", "")))
    except (ValueError, KeyError, TypeError, AttributeError):
        return ServiceError(error.code, "http_error", str(error.reason))
