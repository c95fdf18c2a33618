"""``roboearth watch``: a robot's local copy of an environment's maps, kept current.

It waits on the service's event stream (``GET /api/events?environment=UID``, resumed
with ``Last-Event-ID`` after any disconnection, the last id kept in the folder) and, at
start and after each event, brings the folder in line with the environment: the
current OctoMap as ``octomap.bt``/``octomap.ot``, and each current localization and
navigation map as ``{kind}-{first layer}-{last layer}.yaml`` (a stable name a robot's
``map_server`` can point at) with its image ``{map id}.pgm``, older images removed. It
prints one line per change. Standard library only: it runs on a robot.
"""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

STATE_FILE = ".roboearth-watch.json"


class Watcher:
    """Keeps ``folder`` current with environment ``environment`` of the service at ``server``."""

    def __init__(self, server: str, environment: str, folder: Path, *, robot: str | None = None,
                 say: Callable[[str], None] = print, timeout: float = 30.0) -> None:
        self.server = server.rstrip("/")
        self.environment = environment
        self.folder = Path(folder)
        self.robot = robot
        self.say = say
        self.timeout = timeout
        self.folder.mkdir(parents=True, exist_ok=True)
        self.state = self._load_state()

    # -- the folder ----------------------------------------------------------------------

    def _load_state(self) -> dict:
        try:
            return json.loads((self.folder / STATE_FILE).read_text())
        except (OSError, ValueError):
            return {"last_event_id": None, "files": {}}

    def _save_state(self) -> None:
        temporary = self.folder / (STATE_FILE + ".tmp")
        temporary.write_text(json.dumps(self.state, sort_keys=True))
        os.replace(temporary, self.folder / STATE_FILE)

    def _write(self, name: str, data: bytes) -> None:
        temporary = self.folder / (name + ".tmp")
        temporary.write_bytes(data)
        os.replace(temporary, self.folder / name)  # a reader sees the old file or the new

    def _get(self, path: str) -> bytes:
        with urllib.request.urlopen(self.server + path, timeout=self.timeout) as answer:
            return answer.read()

    def sync(self) -> list[str]:
        """Bring the folder in line with the environment; return the lines printed."""
        record = json.loads(self._get(f"/api/environments/{urllib.parse.quote(self.environment)}"))
        printed = []
        files = self.state.setdefault("files", {})
        octomap = record.get("octomap")
        if octomap and files.get("octomap") != octomap["id"]:
            role = "ot" if "ot" in octomap["files"] else "bt"
            self._write(f"octomap.{role}", self._get(octomap["links"][role]))
            other = self.folder / f"octomap.{'bt' if role == 'ot' else 'ot'}"
            other.unlink(missing_ok=True)
            revision = next((r for r in record.get("revisions", []) if r["id"] == octomap["id"]), {})
            detail = f"{revision.get('change', 'upload')}"
            if revision.get("author"):
                detail += f" by {revision['author']}"
            if revision.get("changed_voxels") is not None:
                detail += f", {revision['changed_voxels']} voxels changed"
            printed.append(f"octomap: revision {octomap['id']} ({detail}) -> {self.folder / f'octomap.{role}'}")
            files["octomap"] = octomap["id"]
        for entry in record.get("maps", []):
            if entry["kind"] not in ("localization", "navigation") or not entry.get("current"):
                continue
            if self.robot is not None and self.robot not in entry.get("robots", []):
                continue
            parameters = entry["parameters"]
            name = f"{entry['kind']}-{parameters['first_layer']}-{parameters['last_layer']}"
            if files.get(name) == entry["id"]:
                continue
            self._write(f"{entry['id']}.pgm", self._get(entry["links"]["pgm"]))
            self._write(f"{name}.yaml", self._get(entry["links"]["yaml"]))
            previous = files.get(name)
            if previous and previous != entry["id"]:
                (self.folder / f"{previous}.pgm").unlink(missing_ok=True)
            changes = entry.get("changes")
            summary = (f"+{changes['newly_occupied']} occupied, +{changes['newly_free']} free, "
                       f"{changes['now_unknown']} now unknown" if changes else "new")
            printed.append(f"{entry['kind']} map {entry['id']} ({summary}) -> {self.folder / (name + '.yaml')}")
            files[name] = entry["id"]
        self._save_state()
        for line in printed:
            self.say(line)
        return printed

    # -- the event stream ------------------------------------------------------------------

    def events(self) -> Iterator[dict]:
        """The stream's events from the last one seen, reconnecting when it ends."""
        delay = 0.5
        while True:
            query = urllib.parse.urlencode({"environment": self.environment})
            request = urllib.request.Request(f"{self.server}/api/events?{query}",
                                             headers={"Accept": "text/event-stream"})
            if self.state.get("last_event_id"):
                request.add_header("Last-Event-ID", self.state["last_event_id"])
            try:
                with urllib.request.urlopen(request, timeout=self.timeout) as stream:
                    delay = 0.5
                    yield from _parse_events(stream)
            except (OSError, urllib.error.URLError) as error:
                self.say(f"event stream: {error}; reconnecting in {delay:.1f} s")
                time.sleep(delay)
                delay = min(delay * 2, 30.0)

    def run(self, max_events: int | None = None) -> None:
        """Sync, then sync after each event (stopping after ``max_events`` if given)."""
        if self.state.get("last_event_id") is None:
            self.state["last_event_id"] = self._latest_event_id()
        self.sync()
        seen = 0
        for event in self.events():
            self.state["last_event_id"] = event["id"]
            self.say(f"event {event['type']} {event['id']}")
            self.sync()
            seen += 1
            if max_events is not None and seen >= max_events:
                return

    def _latest_event_id(self) -> str | None:
        # The stream's first comment names where it starts; reading it costs one connect.
        query = urllib.parse.urlencode({"environment": self.environment})
        with urllib.request.urlopen(f"{self.server}/api/events?{query}", timeout=self.timeout) as stream:
            for raw in stream:
                line = raw.decode("utf-8").rstrip("\n")
                if line.startswith(": events after "):
                    start = line[len(": events after "):]
                    return None if start == "the first" else start
        return None


def _parse_events(stream) -> Iterator[dict]:
    """Server-Sent Events, as the WHATWG parsing rules read them (id, event, data lines)."""
    event: dict = {}
    data: list[str] = []
    for raw in stream:
        line = raw.decode("utf-8").rstrip("\r\n")
        if not line:
            if data and "id" in event:
                yield {"id": event["id"], "type": event.get("event", "message"), "data": "\n".join(data)}
            event, data = {}, []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if field == "data":
            data.append(value)
        elif field in ("id", "event"):
            event[field] = value
