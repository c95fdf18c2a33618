"""Map requests: which maps of an environment suit a robot, made once and kept as knowledge.

A request names an environment (a uid, or a read-only SPARQL query binding
``?environment``) and a robot (a stored robot's uid, or an SRDL document, stored so the
next request can name it). The service derives the robot's laser height and body band,
turns them into voxel layers of the environment's current OctoMap, asks the knowledge
base (``queries/suitable-maps.rq``) whether maps over exactly those layers exist, makes
the missing ones, and answers with every map of the environment that suits the robot.

Two robots whose lasers lie in the same voxel layer get the same localization map:
map ids are hashes of what determines a map's content, so reuse is exact.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF

from kb.service.environments import environment_facts
from kb.errors import BadInput, Conflict
from kb.mapping.grid import OccupancyGrid, band_layers, layer_index, project_layers
from kb.identifiers import check_uid
from kb.knowledge import KnowledgeBase
from kb.locks import SharedLock
from kb.literals import double, integer, now_literal
from kb.service.maps import (MapRecord, generated_map_id, map_header, read_map, software_agent,
                             store_grid_files)
from kb.mapping.octomap import OctoMap, octomap_from_voxels, read_octomap, write_bt, write_ot
from kb.robot.description import RobotInfo, robot_info
from kb.store import Triple
from kb.service.robots import load_robot_model, register_robot, robot_exists, stored_robot_info
from kb.vocab import RE

#: Kinds of map that come back with every answer for the environment, as they are.
ATTACHED_KINDS = ("occupancy", "semantic")
#: How many answers (environment, robot, laser, joint positions) are kept for reuse.
_ANSWERS_KEPT = 4096
#: How many locks serialise the making of maps (concurrent requests for one map make it once).
_MAP_LOCKS = 64


@dataclass(frozen=True)
class MapRequest:
    """A robot's request for the maps of one environment, as the API's JSON gives it."""

    environment: str | None = None
    environment_query: str | None = None
    robot: str | None = None
    srdl: str | None = None
    laser: str | None = None
    joint_positions: Mapping[str, float] = field(default_factory=dict)

    @classmethod
    def from_json(cls, body: object) -> MapRequest:
        """Validate a request body; every problem is a :class:`BadInput` naming the field."""
        if not isinstance(body, dict):
            raise BadInput("the map request must be a JSON object", code="bad_request_body")
        known = {"environment", "environment_query", "robot", "srdl", "laser", "joint_positions"}
        unknown = sorted(set(body) - known)
        if unknown:
            raise BadInput(f"unknown field(s) in the map request: {', '.join(unknown)}; "
                           f"expected some of: {', '.join(sorted(known))}", code="unknown_field")
        for name in ("environment", "environment_query", "robot", "srdl", "laser"):
            if body.get(name) is not None and not isinstance(body[name], str):
                raise BadInput(f"{name} must be a string", code="bad_field")
        if (body.get("environment") is None) == (body.get("environment_query") is None):
            raise BadInput("give exactly one of environment (a uid) and environment_query (SPARQL)",
                           code="bad_environment")
        if body.get("robot") is None and body.get("srdl") is None:
            raise BadInput("give robot (a stored robot's uid) or srdl (its description)", code="bad_robot")
        if body.get("environment") is not None:
            check_uid(body["environment"], "environment")
        if body.get("robot") is not None:
            check_uid(body["robot"], "robot")
        joints = body.get("joint_positions") or {}
        if not isinstance(joints, dict):
            raise BadInput("joint_positions must be an object of joint name to number", code="bad_joint")
        positions = {}
        for name, value in joints.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BadInput(f"joint_positions[{name!r}] must be a finite number, got {value!r}",
                               code="bad_joint")
            positions[str(name)] = float(value)
        return cls(body.get("environment"), body.get("environment_query"), body.get("robot"),
                   body.get("srdl"), body.get("laser"), positions)

    def cache_key(self, environment: str, robot: str) -> tuple:
        return (environment, robot, self.laser, tuple(sorted(self.joint_positions.items())))


@dataclass(frozen=True)
class Planned:
    kind: str
    map_id: str
    first_layer: int
    last_layer: int


class MapService:
    """Answers map requests over one knowledge base; safe to call from many threads."""

    def __init__(self, knowledge_base: KnowledgeBase) -> None:
        self.kb = knowledge_base
        # Striped (see _locks_for), taken in one order: no deadlock. They hold across the
        # processes that share the data folder (kb/locks.py), so a map is made once however
        # many processes serve the store.
        folder = Path(knowledge_base.settings.data) / "locks"
        self._map_locks = [SharedLock(folder / f"maps-{stripe:02d}.lock") for stripe in range(_MAP_LOCKS)]
        self._octomaps: OrderedDict[str, OctoMap] = OrderedDict()
        self._octomaps_lock = threading.Lock()
        self._answers: OrderedDict[tuple, tuple[int, dict]] = OrderedDict()
        self._answers_lock = threading.Lock()

    def warm(self) -> None:
        """Load the kernels maps are made with (decoding, projection) now, in a background
        thread, so that the first map a new server process makes does not wait for numba's
        imports and disk cache (0.6 to 1.4 s in ``benchmarks/scale.py``)."""
        threading.Thread(target=_load_map_kernels, name="map kernels", daemon=True).start()

    # -- the request -------------------------------------------------------------------

    def request(self, request: MapRequest) -> dict:
        """Resolve, reuse or make, and answer ``{"environment", "robot", "laser", "maps"}``.

        ``robot`` is the robot's uid (minted from the description's hash for an attached
        SRDL without one), ``laser`` the base laser used (link, IRI, height above the floor).
        An answer is kept and given again, with every map ``generated: false``, until
        anything is written to the store.

        Raises
        ------
        BadInput, NotFound, Conflict
            An unknown or ambiguous environment, an unknown robot, a robot without a
            base laser, joint positions outside their limits, an environment without an
            OctoMap.
        """
        if request.environment is not None and request.srdl is None:
            # The hot path: a robot that asked before, named by uids. No query at all.
            cached = self._cached(request.cache_key(request.environment, request.robot))
            if cached is not None:
                return cached
        environment = self.resolve_environment(request)
        robot = self.resolve_robot(request, environment)
        key = request.cache_key(environment, robot)
        cached = self._cached(key)
        if cached is not None:
            return cached
        # Read before answering: any write while this answer is made, this request's own
        # included, leaves it uncached, so the next request answers afresh (and is kept).
        generation = self.kb.generation

        facts = environment_facts(self.kb, environment)
        if facts["octomap"] is None:
            raise Conflict(f"environment {environment!r} has no OctoMap to make maps from; upload one "
                           f"with POST /api/environments/{environment}/octomaps", code="no_octomap")
        octomap_id = self.kb.uid_of(facts["octomap"], "maps")
        octomap_record = read_map(self.kb, octomap_id)
        info = self.robot_shape(robot, request)
        plan = self.plan(facts, octomap_record, info)

        answers = [octomap_record.to_json(self.kb, generated=False)]
        robot_iri = self.kb.iri("robots", robot)
        for record, generated in self._reuse_or_make(plan, facts, octomap_record, robot_iri):
            answers.append(record.to_json(self.kb, generated=generated))
        for row in self.kb.run("environment-maps", environment=URIRef(facts["iri"])):
            map_id = self.kb.uid_of(str(row["map"]), "maps")
            if str(row["kind"]) in ATTACHED_KINDS and map_id is not None:
                answers.append(read_map(self.kb, map_id).to_json(self.kb, generated=False))
        warnings = list(info.warnings)
        answer = {"environment": environment, "robot": robot,
                  "laser": {"link": info.laser.link, "iri": info.laser.iri, "height": info.laser.height},
                  "maps": answers, "warnings": warnings}
        reused = copy.deepcopy(answer)
        for entry in reused["maps"]:
            entry["generated"] = False
        with self._answers_lock:
            self._answers[key] = (generation, reused)
            self._answers.move_to_end(key)
            while len(self._answers) > _ANSWERS_KEPT:
                self._answers.popitem(last=False)
        return answer

    def _cached(self, key: tuple) -> dict | None:
        """A previous answer, if nothing has been stored since it was given."""
        with self._answers_lock:
            cached = self._answers.get(key)
        if cached is not None and cached[0] == self.kb.generation:
            return copy.deepcopy(cached[1])
        return None

    def resolve_environment(self, request: MapRequest) -> str:
        """The uid of the one environment the request names or its query matches."""
        if request.environment is not None:
            return request.environment  # request() reads its facts: NotFound if unknown
        result = self.kb.public_query(request.environment_query)
        if not hasattr(result, "variables") or "environment" not in result.variables:
            raise BadInput("environment_query must be a SELECT that binds ?environment",
                           code="bad_environment_query")
        matched: dict[str, str] = {}
        for row in result:
            value = row.get("environment")
            if not isinstance(value, URIRef):
                continue
            for owner in self.kb.run("environment-of", resource=value):
                uid = self.kb.uid_of(str(owner["environment"]), "environments")
                if uid is not None:
                    matched[uid] = str(value)
        if len(matched) != 1:
            listing = sorted(matched)
            what = "no environment" if not listing else f"{len(listing)} environments ({', '.join(listing)})"
            raise Conflict(f"environment_query matched {what}; it must match exactly one",
                           code="ambiguous_environment" if listing else "no_environment",
                           details={"matched": listing})
        return next(iter(matched))

    def same_layer(self, environment: str) -> Callable[[float, float], bool]:
        """Whether two heights above a robot's floor contact fall in one voxel layer of the
        environment's current OctoMap (its floor height counted).

        Raises
        ------
        NotFound, Conflict
            No such environment, or it has no OctoMap.
        """
        facts = environment_facts(self.kb, environment)
        if facts["octomap"] is None:
            raise Conflict(f"environment {environment!r} has no OctoMap whose layers could decide "
                           "between the robot's lasers", code="no_octomap")
        resolution = float(read_map(self.kb, self.kb.uid_of(facts["octomap"], "maps")).parameters["resolution"])
        # A partial of a module function, not a lambda: it travels to the child process
        # that reads an attached description (kb.service.descriptions).
        return functools.partial(_in_one_layer, facts["floor_height"], resolution)

    def resolve_robot(self, request: MapRequest, environment: str | None = None) -> str:
        """The uid of the stored robot, registering an attached SRDL first (with lasers in one
        voxel layer of ``environment`` standing for each other)."""
        if request.srdl is None:
            return request.robot
        data = request.srdl.encode("utf-8")
        uid = request.robot or "srdl-" + hashlib.sha256(data).hexdigest()[:16]
        if robot_exists(self.kb, uid):
            if request.robot is not None:
                raise Conflict(f"robot {uid!r} exists already; name it without srdl, or choose another uid",
                               code="robot_exists")
            return uid  # named by its content's hash: the same description, stored before
        try:
            register_robot(self.kb, uid, data, None, laser=request.laser,
                           same_layer=self.same_layer(environment) if environment is not None else None)
        except Conflict:
            if request.robot is not None:
                raise
            # A concurrent request stored the same description under the same hash uid.
        return uid

    def robot_shape(self, robot: str, request: MapRequest) -> RobotInfo:
        """The robot's laser and bounding box at the requested joint positions; its
        warnings are those noted at registration, then any new ones of this shape."""
        stored = stored_robot_info(self.kb, robot)  # the facts derived at registration
        if request.laser is None and not request.joint_positions:
            return stored
        model = load_robot_model(self.kb, robot)
        # The base laser chosen at registration (among candidates one environment decided
        # between, maybe) stays the base laser when only the joints move.
        info = robot_info(model, laser=request.laser or stored.laser.iri,
                          joint_positions=dict(request.joint_positions))
        return replace(info, warnings=stored.warnings + [
            warning for warning in info.warnings if warning not in stored.warnings])

    def plan(self, facts: dict, octomap_record: MapRecord, info: RobotInfo) -> list[Planned]:
        """The maps this robot needs, as voxel layers of the environment's OctoMap."""
        resolution = float(octomap_record.parameters["resolution"])
        threshold = self.kb.settings.occupancy_threshold
        floor = facts["floor_height"]
        laser_layer = layer_index(floor + info.laser.height, resolution)
        bottom = floor + info.bounding_box_min[2] + self.kb.settings.ground_clearance
        top = floor + info.bounding_box_max[2]
        if not top > bottom:
            raise BadInput(f"robot's body from {bottom:.3f} m to {top:.3f} m leaves no band to project "
                           f"(ground clearance {self.kb.settings.ground_clearance} m)", code="empty_band")
        first, last = band_layers(bottom, top, resolution)
        sha = octomap_record.files[octomap_role(octomap_record)].sha256
        environment = facts["iri"]
        return [
            Planned("localization", generated_map_id(environment, sha, "localization", laser_layer,
                                                      laser_layer, threshold), laser_layer, laser_layer),
            Planned("navigation", generated_map_id(environment, sha, "navigation", first, last, threshold),
                     first, last),
        ]

    # -- reuse or make -------------------------------------------------------------------

    def find_suitable(self, octomap_iri: str, kind: str, first_layer: int, last_layer: int) -> list[str]:
        """Ids of stored maps of ``kind`` over exactly these layers of this OctoMap revision."""
        rows = self.kb.run("suitable-maps", octomap=URIRef(octomap_iri), kind=Literal(kind),
                           minLayer=integer(first_layer), maxLayer=integer(last_layer),
                           threshold=double(self.kb.settings.occupancy_threshold))
        return sorted(self.kb.uid_of(str(row["map"]), "maps") for row in rows)

    def _reuse_or_make(self, plan: list[Planned], facts: dict, octomap_record: MapRecord,
                       robot_iri: str) -> list[tuple[MapRecord, bool]]:
        """Each planned map, in the plan's order, with whether this call made it.

        The maps made are committed in one write (their files first): one round trip to a
        store on a server and one change of the shared generation, however many maps the
        robot needed.
        """
        with ExitStack() as held:
            for lock in self._locks_for([planned.map_id for planned in plan]):
                held.enter_context(lock)
            kept: dict[Planned, MapRecord] = {}
            made: dict[str, list[Triple]] = {}
            for planned in plan:
                found = self.find_suitable(octomap_record.iri, planned.kind, planned.first_layer, planned.last_layer)
                if found:
                    record = kept[planned] = read_map(self.kb, found[0])
                    if robot_iri not in record.robots:
                        self.kb.store.add_to_graph(record.iri, [(URIRef(record.iri), RE.servedRobot, URIRef(robot_iri))])
                        record.robots = sorted(record.robots + [robot_iri])
                else:
                    made[self.kb.iri("maps", planned.map_id)] = self.map_graph(
                        planned, facts, octomap_record, [robot_iri])[0]
            if made:
                self.kb.store.replace_graphs(made)
            return [(kept[planned], False) if planned in kept else (read_map(self.kb, planned.map_id), True)
                    for planned in plan]

    def _locks_for(self, map_ids: list[str]) -> list[SharedLock]:
        """The locks of these maps, each once, in the one order every caller takes them in
        (so two requests that each need two maps never hold one and wait for the other's).

        Striped: a map's lock is one of a fixed few, chosen by its id (a hash), so the locks
        do not grow with the maps.
        """
        stripes = sorted({int(map_id[:8], 16) % _MAP_LOCKS for map_id in map_ids})
        return [self._map_locks[stripe] for stripe in stripes]

    def map_graph(self, planned: Planned, facts: dict, octomap_record: MapRecord,
                  robots: list[str]) -> tuple[list[Triple], OccupancyGrid]:
        """Make the map ``planned`` for ``robots`` (IRIs): its files are stored as blobs,
        and its graph's triples are returned, with the grid, for the caller to commit."""
        octomap = self.octomap(octomap_record)
        threshold = self.kb.settings.occupancy_threshold
        grid = project_layers(octomap, planned.first_layer, planned.last_layer, threshold)
        iri = URIRef(self.kb.iri("maps", planned.map_id))
        resolution = octomap.resolution
        activity = URIRef(f"{iri}#generation")
        agent, agent_triples = software_agent(self.kb)
        # Blobs first, then the graph in one transaction: a crash in between leaves an
        # unreferenced file, never a map that points at nothing.
        files = store_grid_files(self.kb, planned.map_id, grid)
        triples = map_header(self.kb, planned.map_id, planned.kind, facts["iri"]) + [
            (iri, PROV.wasDerivedFrom, URIRef(octomap_record.iri)),
            (iri, RE.minLayer, integer(planned.first_layer)),
            (iri, RE.maxLayer, integer(planned.last_layer)),
            (iri, RE.minHeight, double(planned.first_layer * resolution)),
            (iri, RE.maxHeight, double((planned.last_layer + 1) * resolution)),
            (iri, RE.occupancyThreshold, double(threshold)),
            (iri, RE.floorHeight, double(facts["floor_height"])),
            (iri, PROV.generatedAtTime, now_literal()),
            (iri, PROV.wasGeneratedBy, activity),
            (activity, RDF.type, PROV.Activity),
            (activity, RDF.type, RE.MapRequest),
            (activity, PROV.used, URIRef(octomap_record.iri)),
            (activity, PROV.wasAssociatedWith, agent),
            (activity, PROV.endedAtTime, now_literal()),
        ] + agent_triples + files
        for robot_iri in robots:
            triples += [(iri, PROV.wasDerivedFrom, URIRef(robot_iri)),
                        (iri, RE.servedRobot, URIRef(robot_iri)),
                        (activity, PROV.used, URIRef(robot_iri))]
        if planned.kind == "navigation":
            triples.append((iri, RE.groundClearance, double(self.kb.settings.ground_clearance)))
        return triples, grid

    def octomap(self, record: MapRecord) -> OctoMap:
        """The decoded OctoMap of a revision (the last few are kept decoded)."""
        sha = record.files[octomap_role(record)].sha256
        with self._octomaps_lock:
            if sha in self._octomaps:
                self._octomaps.move_to_end(sha)
                return self._octomaps[sha]
        octomap = read_octomap(self.kb.blobs.get(sha))
        with self._octomaps_lock:
            self._octomaps[sha] = octomap
            while len(self._octomaps) > 4:
                self._octomaps.popitem(last=False)
        return octomap


def octomap_role(record: MapRecord) -> str:
    """The file role of a revision's OctoMap: ``ot`` or ``bt``."""
    return "ot" if "ot" in record.files else "bt"


def map_service(knowledge_base: KnowledgeBase) -> MapService:
    """The one :class:`MapService` of ``knowledge_base``, shared by all its threads (one set
    of map locks, one set of kept answers)."""
    return knowledge_base.component(MapService)


def _in_one_layer(floor: float, resolution: float, a: float, b: float) -> bool:
    """Whether heights ``a`` and ``b`` above the floor lie in one voxel layer."""
    return layer_index(floor + a, resolution) == layer_index(floor + b, resolution)


def _load_map_kernels() -> None:
    """Decode a tree of a few voxels from .bt and .ot and project it: every kernel a map is
    made with is then compiled for the array types real work passes."""
    occupied = np.zeros((2, 2, 2), bool)
    occupied[:, :, 0] = True
    tree = octomap_from_voxels(occupied, ~occupied, 0.1)
    for data in (write_bt(tree), write_ot(tree)):
        project_layers(read_octomap(data), 0, 1, 0.5)
