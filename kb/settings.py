"""The service's settings: one table of (name, default, help), read from ``ROBOEARTH_*``.

Every setting is listed in :data:`SETTINGS`; a test fails when one is not documented
in README.md. Values come from, in order: the defaults, the environment
(``ROBOEARTH_<NAME>`` in upper case), then explicit overrides (a test's, or the
command line's).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from kb.errors import BadInput


@dataclass(frozen=True)
class Setting:
    """One configurable value of the service."""

    name: str
    default: Any
    help: str
    parse: Callable[[str], Any]

    @property
    def env_var(self) -> str:
        return "ROBOEARTH_" + self.name.upper()


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0 or value != value or value == float("inf"):
        raise ValueError(f"expected a positive finite number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise ValueError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError(f"expected an integer >= 0, got {text!r}")
    return value


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise ValueError(f"expected a probability strictly between 0 and 1, got {text!r}")
    return value


def _share(text: str) -> float:
    value = float(text)
    if not 0.0 < value <= 1.0:
        raise ValueError(f"expected a fraction in (0, 1], got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not value >= 0 or value == float("inf"):
        raise ValueError(f"expected a finite number >= 0, got {text!r}")
    return value


def _flag(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off", ""):
        return False
    raise ValueError(f"expected true or false, got {text!r}")


def _base_iri(text: str) -> str:
    if not text.startswith(("http://", "https://")) or not text.endswith("/"):
        raise ValueError(f"expected an http(s) IRI ending in '/', got {text!r}")
    return text


def _store(text: str) -> str:
    if text != "embedded" and not text.startswith(("http://", "https://")):
        raise ValueError(f"expected 'embedded' or an http(s) URL of a SPARQL endpoint, got {text!r}")
    return text


def _endpoint_url(text: str) -> str:
    if text and not text.startswith(("http://", "https://")):
        raise ValueError(f"expected an http(s) URL, got {text!r}")
    return text


SETTINGS: tuple[Setting, ...] = (
    Setting("data", "./roboearth-data",
            "Directory of the on-disk store and its blobs.", str),
    Setting("store", "embedded",
            "Where the RDF lives: 'embedded' (the on-disk Oxigraph store under the data "
            "directory) or the URL of a SPARQL 1.1 query endpoint (Oxigraph server, Virtuoso).",
            _store),
    Setting("store_update", "",
            "URL of the SPARQL 1.1 update endpoint of a remote store (default: the query URL).",
            _endpoint_url),
    Setting("blobs", "",
            "Where files (OctoMaps, map images) are kept: a folder, or s3://BUCKET/PREFIX "
            "for S3-compatible object storage; empty for blobs/ under the data directory.", str),
    Setting("s3_endpoint_url", "",
            "URL of the S3 server for an s3:// blob store other than AWS (SeaweedFS, MinIO); "
            "credentials come from the standard AWS variables.", _endpoint_url),
    Setting("base_iri", "http://localhost:5000/kb/",
            "Base under which environment, robot and map IRIs are minted; ends in '/'.", _base_iri),
    Setting("query_time_limit", 10.0,
            "Seconds a public SPARQL query may run before it is stopped.", _positive_float),
    Setting("query_row_limit", 10000,
            "Most result rows (or triples) a public SPARQL query may return.", _positive_int),
    Setting("query_workers", max(2, usable_cpus()),
            "Worker processes that run public SPARQL queries on the on-disk store, each "
            "killed and replaced when a query passes the time limit; on a remote store, how "
            "many public queries one process sends the engine at once; 0 runs queries in the "
            "server's threads without admission, where an on-disk aggregate cannot be "
            "stopped. Default: the CPUs the server may use, at least 2 (more workers than "
            "CPUs only take turns: on two, four answered 10% fewer short queries a second "
            "than two).", _non_negative_int),
    Setting("query_memory_limit", 1024,
            "MiB by which one query may grow its worker's resident memory (over what the "
            "worker held before it) before it is stopped (checked every 0.1 s); 0 for no "
            "limit.", _non_negative_int),
    Setting("query_queue", 16,
            "Public SPARQL queries that may wait for a busy query worker; one more is refused "
            "at once with 503 and Retry-After. Under the production server (server.asgi) a "
            "query waiting on /sparql holds no thread; one from the query page holds one of "
            "web_threads (each client may hold query_client_share of the queue).",
            _non_negative_int),
    Setting("query_client_share", 0.5,
            "Fraction of the query workers, and of the queue's places, that one client (a "
            "write token, else an address) may hold at once (at least one of each).", _share),
    Setting("web_threads", 32,
            "Threads that serve the pages and the API (everything but /sparql queries) under "
            "the production server, server.asgi.", _positive_int),
    Setting("http_head_limit", 64 * 1024,
            "Largest request head (request line and headers) the production server reads, in "
            "bytes; past it the connection is answered 431 and closed.", _positive_int),
    Setting("http_head_timeout", 20.0,
            "Seconds the production server waits for a request's whole head (request line and "
            "headers) once a connection opens or a request begins; then 408 and closed.",
            _positive_float),
    Setting("http_body_timeout", 20.0,
            "Seconds the production server gives a request's body to begin arriving; each "
            "byte received adds time at http_body_min_rate. A body slower than that is "
            "answered 408 and its connection closed.", _positive_float),
    Setting("http_body_min_rate", 500,
            "Bytes per second a request's body must arrive at, on average, once its first "
            "http_body_timeout seconds are spent.", _positive_int),
    Setting("max_upload_bytes", 64 * 1024 * 1024,
            "Largest accepted upload (OctoMap, description, map image), in bytes.", _positive_int),
    Setting("description_max_xml_depth", 64,
            "Deepest element nesting an uploaded XML description (URDF, RDF/XML) may have, checked "
            "by a streaming pass before any parser builds a tree (real ones: at most 9).", _positive_int),
    Setting("description_max_triples", 100_000,
            "Most triples an uploaded description (robot or environment) may hold "
            "(KnowRob's PR2.owl: 4,415).", _positive_int),
    Setting("description_max_links", 1000,
            "Most links a robot description may have (the PR2: 95).", _positive_int),
    Setting("description_max_joints", 1000,
            "Most joints a robot description may have (the PR2: 94).", _positive_int),
    Setting("description_max_chain_depth", 64,
            "Most joints on one kinematic chain from the root link (the PR2: 15).", _positive_int),
    Setting("description_max_chain_closure", 50_000,
            "Most triples the transitive closure of the kinematic chain properties may hold, counted "
            "before reasoning (grows with links x chain depth; the PR2: 6,070).", _positive_int),
    Setting("description_time_limit", 10.0,
            "Seconds reading and reasoning over one uploaded description may take, in a child "
            "process killed past it.", _positive_float),
    Setting("description_memory_limit", 512,
            "MiB of its own memory the child process reading an uploaded description may use "
            "before it is killed (checked every 0.05 s); 0 for no limit.", _non_negative_int),
    Setting("description_workers", 2,
            "Uploaded descriptions read and reasoned over at the same time, each in a child "
            "process; further uploads wait up to the time limit, then get 503.", _positive_int),
    Setting("octomap_time_limit", 60.0,
            "Seconds the work on one OctoMap (decoding an upload; decoding the current "
            "revision, fusing an update or inserting scans into it and writing the .ot) may take, "
            "in a child process killed past it.", _positive_float),
    Setting("octomap_memory_limit", 2048,
            "MiB of its own memory the child process working on an OctoMap may use before it "
            "is killed (checked every 0.05 s); 0 for no limit.", _non_negative_int),
    Setting("octomap_workers", 2,
            "OctoMaps decoded, fused or scanned into at the same time, each in a child process; "
            "further requests wait up to the time limit, then get 503.", _positive_int),
    Setting("scan_max_points", 10_000_000,
            "Most points one scan upload (all its files) or build-octomap run may insert.",
            _positive_int),
    Setting("scan_max_voxels", 30_000_000,
            "Most voxels inserting scans may change (about 24 bytes of memory each).",
            _positive_int),
    Setting("package_max_files", 10_000,
            "Most entries an uploaded description package ZIP may hold.", _positive_int),
    Setting("package_max_bytes", 256 * 1024 * 1024,
            "Most bytes an uploaded description package ZIP may inflate to, all entries together.",
            _positive_int),
    Setting("package_max_ratio", 100.0,
            "Most times an uploaded description package ZIP (or one of its entries over 1 MiB) may "
            "inflate its compressed size: ZIP bombs are refused before they are inflated.",
            _positive_float),
    Setting("occupancy_threshold", 0.5,
            "Occupancy probability at or above which an OctoMap leaf is occupied "
            "(octomap's isNodeOccupied uses 0.5).", _probability),
    Setting("ground_clearance", 0.05,
            "Metres above the floor where a navigation map's height band starts, "
            "so that the floor itself is not an obstacle.", _non_negative_float),
    Setting("background_workers", 1,
            "Threads in each server process that remake maps after a new OctoMap revision, "
            "send webhook deliveries and drop expired events; 0 for none.", _non_negative_int),
    Setting("remake_queue_limit", 1000,
            "Most map remaking jobs kept pending; a revision's jobs beyond it are not queued "
            "(those maps are made on the next request instead).", _positive_int),
    Setting("job_lease", 300.0,
            "Seconds a claimed remaking job stays claimed; after that (its worker died) "
            "another worker takes it up.", _positive_float),
    Setting("event_retention", 86400.0,
            "Seconds events are kept in the store for Last-Event-ID resumption.", _positive_float),
    Setting("event_poll_interval", 0.25,
            "Seconds between an event stream's looks at the store for new events.", _positive_float),
    Setting("sse_max_clients", 8,
            "Most event streams (GET /api/events) one process holds open at once; more are "
            "answered 503 so that streams never take every server thread.", _positive_int),
    Setting("sse_max_seconds", 300.0,
            "Seconds an event stream stays open before the server ends it (clients reconnect "
            "with Last-Event-ID).", _positive_float),
    Setting("webhook_allow_private", False,
            "Allow webhook callbacks to loopback, link-local and private addresses (tests, "
            "closed networks); refused by default.", _flag),
    Setting("webhook_max_attempts", 6,
            "Attempts of a webhook delivery before it is marked failed.", _positive_int),
    Setting("webhook_retry_base", 2.0,
            "Seconds before a failed delivery's first retry; each later retry waits twice "
            "as long.", _positive_float),
)

_BY_NAME = {setting.name: setting for setting in SETTINGS}


class Settings(Mapping[str, Any]):
    """An immutable set of setting values, readable as ``settings.name`` or ``settings["name"]``."""

    def __init__(self, values: Mapping[str, Any]) -> None:
        unknown = set(values) - set(_BY_NAME)
        if unknown:
            raise BadInput(f"unknown setting(s): {', '.join(sorted(unknown))}", code="unknown_setting")
        self._values = {setting.name: setting.default for setting in SETTINGS}
        self._values.update(values)
        # Read as plain attributes (no __getattr__ call: the event loop reads several per
        # public query); no setting is named like a method (checked below the class).
        self.__dict__.update(self._values)

    @classmethod
    def load(cls, overrides: Mapping[str, Any] | None = None,
             environ: Mapping[str, str] | None = None) -> Settings:
        """Defaults, then ``ROBOEARTH_*`` variables from ``environ`` (``os.environ``), then ``overrides``.

        Raises
        ------
        BadInput
            A variable or override does not parse (the message names it and its value).
        """
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for setting in SETTINGS:
            if setting.env_var in environ:
                values[setting.name] = _parse(setting, environ[setting.env_var], setting.env_var)
        for name, value in (overrides or {}).items():
            if name not in _BY_NAME:
                raise BadInput(f"unknown setting {name!r}", code="unknown_setting")
            values[name] = _parse(_BY_NAME[name], value, name) if isinstance(value, str) else value
        return cls(values)

    def replace(self, **changes: Any) -> Settings:
        return Settings.load({**self._values, **changes}, environ={})

    def __setattr__(self, name: str, value: Any) -> None:
        if "_values" in self.__dict__:
            raise AttributeError(f"settings are immutable: {name!r} cannot be set")
        super().__setattr__(name, value)

    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"Settings({self._values!r})"


_SHADOWED = {setting.name for setting in SETTINGS} & set(dir(Settings))
if _SHADOWED:  # read as attributes, they would hide the methods
    raise RuntimeError(f"settings named like a method of Settings: {sorted(_SHADOWED)}")


def _parse(setting: Setting, text: str, source: str) -> Any:
    try:
        return setting.parse(text)
    except ValueError as error:
        raise BadInput(f"setting {source}={text!r} is invalid: {error}", code="bad_setting") from None
