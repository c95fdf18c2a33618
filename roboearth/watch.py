"""``roboearth watch``: a robot's local copy of an environment's maps, kept current.

It waits on the service's event stream (:meth:`roboearth.client.Client.events`, resumed
with ``Last-Event-ID`` after any disconnection, the last id kept in the folder) and, at
start and after each event, brings the folder in line with the environment: the
current OctoMap as ``octomap.bt``/``octomap.ot``, and each current localization and
navigation map as ``{kind}-{first layer}-{last layer}.yaml`` (a stable name a robot's
``map_server`` can point at) with its image ``{map id}.pgm``, older images removed. Every
download is checked against its sha256 (:meth:`~roboearth.client.Client.download`) before
it replaces a file. It prints one line per change. Standard library only: it runs on a robot.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from roboearth.client import Client

STATE_FILE = ".roboearth-watch.json"


class Watcher:
    """Keeps ``folder`` current with environment ``environment`` of the service ``client`` talks to."""

    def __init__(self, client: Client, environment: str, folder: Path, *, robot: str | None = None,
                 say: Callable[[str], None] = print) -> None:
        self.client = client
        self.environment = environment
        self.folder = Path(folder)
        self.robot = robot
        self.say = say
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

    def _fetch(self, entry: dict, role: str, name: str) -> None:
        """Download one file of a map, checked, and put it in place of ``name`` at once."""
        data = self.client.download(entry, role)
        temporary = self.folder / (name + ".tmp")
        temporary.write_bytes(data)
        os.replace(temporary, self.folder / name)  # a reader sees the old file or the new

    def sync(self) -> list[str]:
        """Bring the folder in line with the environment; return the lines printed."""
        record = self.client.environment(self.environment)
        printed = []
        files = self.state.setdefault("files", {})
        octomap = record.get("octomap")
        if octomap and files.get("octomap") != octomap["id"]:
            role = "ot" if "ot" in octomap["files"] else "bt"
            self._fetch(octomap, role, f"octomap.{role}")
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
            self._fetch(entry, "pgm", f"{entry['id']}.pgm")
            self._fetch(entry, "yaml", f"{name}.yaml")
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

    def run(self, max_events: int | None = None) -> None:
        """Sync, then sync after each event (stopping after ``max_events`` if given)."""
        if self.state.get("last_event_id") is None:
            self.state["last_event_id"] = self.client.latest_event_id(self.environment)
        self.sync()
        seen = 0
        for event in self.client.events(self.environment, self.state["last_event_id"], on_reconnect=self.say):
            self.state["last_event_id"] = event.id
            self.say(f"event {event.type} {event.id}")
            self.sync()
            seen += 1
            if max_events is not None and seen >= max_events:
                return
