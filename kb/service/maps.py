"""Maps as knowledge: their identity, their graphs, their files, and reading them back.

Every map (an uploaded OctoMap revision, a generated localization or navigation map, an
uploaded map_server map, a semantic map) is one named graph ``<{base}maps/{id}>``. A
generated map's id is a hash of what determines its content, so two requests that need
the same map name the same map. Files are blobs named by sha256; the graph links them
with their size and media type. Blobs are written before the graph is committed, so a
crash leaves at worst an unreferenced file, never a graph that points at nothing.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from urllib.parse import urlsplit

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS, XSD

import kb
from kb.blobs import BlobReader
from kb.errors import NotFound
from kb.mapping.grid import OccupancyGrid, to_pgm, to_png, to_yaml
from kb.literals import double, integer
from kb.knowledge import KnowledgeBase
from kb.store import Triple
from kb.vocab import RE, ROBOEARTH

#: The kinds a map answer reports, and the class each kind's individuals have.
MAP_CLASSES = {
    "octomap": RE.OctoMapRevision,
    "localization": RE.LocalizationMap,
    "navigation": RE.NavigationMap,
    "occupancy": RE.UploadedOccupancyMap,
    "semantic": RE.SemanticMapRecord,
}

#: File roles: the extension a map's file is downloaded under, and its media type.
MEDIA_TYPES = {
    "pgm": "image/x-portable-graymap",
    "png": "image/png",
    "yaml": "application/yaml",
    "bt": "application/octet-stream",
    "ot": "application/octet-stream",
    "owl": "application/rdf+xml",
    "zip": "application/zip",
    "changes": "image/png",  # a remade map's changes against the map it supersedes
}

SOFTWARE_AGENT_LABEL = f"roboearth {kb.__version__}"


def generated_map_id(environment: str, octomap_sha256: str, kind: str, first_layer: int,
                     last_layer: int, threshold: float) -> str:
    """The id of the map of ``kind`` over voxel layers ``first_layer..last_layer``.

    A hash of what determines the map's content (the OctoMap's bytes, the kind, the
    layers, the threshold) and the environment it belongs to, so that the same file
    uploaded for two environments does not make their maps share one graph.
    """
    key = json.dumps({"environment": environment, "octomap": octomap_sha256, "kind": kind,
                      "layers": [int(first_layer), int(last_layer)],
                      "threshold": repr(float(threshold))}, sort_keys=True)
    return hashlib.sha256(key.encode("utf-8")).hexdigest()[:32]


def content_map_id(kind: str, *parts: bytes | str) -> str:
    """The id of an uploaded map: a hash of its kind and its content."""
    digest = hashlib.sha256(kind.encode("utf-8"))
    for part in parts:
        digest.update(b"\0")
        digest.update(part.encode("utf-8") if isinstance(part, str) else part)
    return digest.hexdigest()[:32]


@dataclass(frozen=True)
class StoredFile:
    """One file of a map, as the map's graph describes it."""

    role: str          # the extension it is downloaded under: pgm, png, yaml, bt, ot, owl
    sha256: str
    size: int
    media_type: str
    file_name: str

    def to_json(self) -> dict:
        return {"role": self.role, "sha256": self.sha256, "size": self.size,
                "media_type": self.media_type, "file_name": self.file_name}


def store_file(knowledge_base: KnowledgeBase, role: str, data: bytes, file_name: str) -> StoredFile:
    """Write ``data`` as a blob (before any graph names it) and describe it."""
    return store_files(knowledge_base, [(role, data, file_name)])[0]


def store_files(knowledge_base: KnowledgeBase, files: list[tuple[str, bytes, str]]) -> list[StoredFile]:
    """Write several ``(role, data, file name)`` as blobs at once and describe them."""
    digests = knowledge_base.blobs.put_many([data for _, data, _ in files])
    return [StoredFile(role, digest, len(data), MEDIA_TYPES[role], name)
            for (role, data, name), digest in zip(files, digests)]


def store_grid_files(knowledge_base: KnowledgeBase, map_id: str, grid: OccupancyGrid) -> list[Triple]:
    """Write a 2D map's PGM, PNG and YAML as blobs and return the triples that describe
    the grid (resolution, size, origin) and link its files, for the map's graph."""
    image_name = f"{map_id}.pgm"
    pgm, yaml_text = to_pgm(grid), to_yaml(grid, image_name)
    # The ZIP is stored too, like any file: downloads and If-None-Match cost no work.
    archive = map_server_zip([(f"{map_id}.yaml", yaml_text), (image_name, pgm)])
    files = store_files(knowledge_base, [("pgm", pgm, image_name), ("png", to_png(grid), f"{map_id}.png"),
                                         ("yaml", yaml_text, f"{map_id}.yaml"),
                                         ("zip", archive, f"{map_id}.zip")])
    iri = URIRef(knowledge_base.iri("maps", map_id))
    rows, cols = grid.cells.shape
    triples: list[Triple] = [
        (iri, RE.resolution, double(grid.resolution)),
        (iri, RE.widthCells, integer(cols)),
        (iri, RE.heightCells, integer(rows)),
        (iri, RE.originX, double(grid.origin[0])),
        (iri, RE.originY, double(grid.origin[1])),
        (iri, ROBOEARTH.linkToMapFile, Literal(f"/api/maps/{map_id}.yaml")),
        (iri, ROBOEARTH.linkToImageFile, Literal(f"/api/maps/{map_id}.pgm")),
    ]
    for stored in files:
        triples += file_triples(iri, stored)
    return triples


def file_triples(map_iri: URIRef, stored: StoredFile) -> list[Triple]:
    node = URIRef(f"{map_iri}#{stored.role}")
    return [
        (map_iri, RE.hasFile, node),
        (node, RDF.type, RE.StoredFile),
        (node, RE.fileRole, Literal(stored.role)),
        (node, RE.sha256, Literal(stored.sha256)),
        (node, RE.byteSize, Literal(str(stored.size), datatype=XSD.long)),
        (node, RE.mediaType, Literal(stored.media_type)),
        (node, RE.fileName, Literal(stored.file_name)),
    ]


def map_header(knowledge_base: KnowledgeBase, map_id: str, kind: str, environment: str) -> list[Triple]:
    """The triples every map graph starts with: class, kind, uid, environment."""
    iri = URIRef(knowledge_base.iri("maps", map_id))
    triples: list[Triple] = [
        (iri, RDF.type, MAP_CLASSES[kind]),
        (iri, RDF.type, RE.Map),
        (iri, RE.mapKind, Literal(kind)),
        (iri, RE.uid, Literal(map_id)),
        (iri, RE.forEnvironment, URIRef(environment)),
    ]
    if kind in ("localization", "navigation", "occupancy"):
        triples.append((iri, RDF.type, ROBOEARTH.OccupancyGridMap))
    return triples


def software_agent(knowledge_base: KnowledgeBase) -> tuple[URIRef, list[Triple]]:
    parts = urlsplit(knowledge_base.settings.base_iri)
    agent = URIRef(f"{parts.scheme}://{parts.netloc}{parts.path}software/roboearth-{kb.__version__}")
    return agent, [(agent, RDF.type, PROV.SoftwareAgent), (agent, RDFS.label, Literal(SOFTWARE_AGENT_LABEL))]


# -- reading maps back --------------------------------------------------------------

_PARAMETERS = {
    "resolution": RE.resolution, "threshold": RE.occupancyThreshold, "first_layer": RE.minLayer,
    "last_layer": RE.maxLayer, "min_z": RE.minHeight, "max_z": RE.maxHeight,
    "floor_height": RE.floorHeight, "ground_clearance": RE.groundClearance,
    "width": RE.widthCells, "height": RE.heightCells, "origin_x": RE.originX, "origin_y": RE.originY,
    "leaves": RE.leafCount, "tree_type": RE.treeType,
}


#: A remade map's changes against its predecessor: cells newly occupied, newly free and
#: changed to unknown (the keys of :data:`kb.mapping.grid.CHANGE_RGB`).
CHANGE_COUNTS = {"newly_occupied": RE.newlyOccupiedCells, "newly_free": RE.newlyFreeCells,
                 "now_unknown": RE.nowUnknownCells}

_EXTENT = (RE.minX, RE.minY, RE.minZ, RE.maxX, RE.maxY, RE.maxZ)


@dataclass
class MapRecord:
    """What the service knows of one map, read from its graph."""

    id: str
    iri: str
    kind: str
    environment: str
    parameters: dict
    files: dict[str, StoredFile]
    robots: list[str]
    derived_from: list[str]
    created: str | None
    superseded_by: str | None = None
    supersedes: str | None = None
    changes: dict | None = None

    def to_json(self, knowledge_base: KnowledgeBase, *, generated: bool | None = None) -> dict:
        links = {"self": f"/api/maps/{self.id}"}
        for role in self.files:
            links[role] = f"/api/maps/{self.id}.{role}"
        body = {
            "id": self.id, "iri": self.iri, "kind": self.kind,
            "environment": knowledge_base.uid_of(self.environment, "environments"),
            "parameters": self.parameters,
            "robots": [knowledge_base.uid_of(robot, "robots") or robot for robot in self.robots],
            "created": self.created,
            "files": {role: stored.to_json() for role, stored in self.files.items()},
            "links": links,
        }
        body["superseded_by"] = self.superseded_by and knowledge_base.uid_of(self.superseded_by, "maps")
        body["supersedes"] = self.supersedes and knowledge_base.uid_of(self.supersedes, "maps")
        if self.changes is not None:
            body["changes"] = self.changes
        if generated is not None:
            body["generated"] = generated
        return body


def read_map(knowledge_base: KnowledgeBase, map_id: str) -> MapRecord:
    """The map ``map_id`` as its graph describes it.

    Raises
    ------
    NotFound
        No map has that id.
    """
    iri = URIRef(knowledge_base.iri("maps", map_id))
    triples = knowledge_base.run("graph", graph=iri)
    if not triples:
        raise NotFound(f"no map {map_id!r}")
    return record_from_triples(knowledge_base, map_id, triples)


def record_from_triples(knowledge_base: KnowledgeBase, map_id: str, triples: list[Triple]) -> MapRecord:
    """The map ``map_id`` as the triples of its graph describe it."""
    iri = URIRef(knowledge_base.iri("maps", map_id))
    about: dict[URIRef, dict] = {}
    for subject, predicate, obj in triples:
        about.setdefault(subject, {}).setdefault(predicate, []).append(obj)
    own = about.get(iri, {})
    kind = str(own.get(RE.mapKind, ["unknown"])[0])
    parameters = {}
    for name, predicate in _PARAMETERS.items():
        if predicate in own:
            parameters[name] = own[predicate][0].toPython()
    files = {}
    for node in own.get(RE.hasFile, []):
        facts = about.get(node, {})
        role = str(facts[RE.fileRole][0])
        files[role] = StoredFile(role, str(facts[RE.sha256][0]), int(facts[RE.byteSize][0]),
                                 str(facts[RE.mediaType][0]), str(facts[RE.fileName][0]))
    box = about.get(own[RE.extent][0], {}) if RE.extent in own else {}
    if all(corner in box for corner in _EXTENT):
        # An OctoMap's extent: the box around all its leaves, metres.
        parameters["extent"] = {"min": [float(box[c][0]) for c in _EXTENT[:3]],
                                "max": [float(box[c][0]) for c in _EXTENT[3:]]}
    created = own.get(PROV.generatedAtTime)
    changes = None
    if all(predicate in own for predicate in CHANGE_COUNTS.values()):
        changes = {name: int(own[predicate][0].toPython()) for name, predicate in CHANGE_COUNTS.items()}
    return MapRecord(
        id=map_id, iri=str(iri), kind=kind, environment=str(own.get(RE.forEnvironment, [""])[0]),
        parameters=parameters, files=files,
        robots=sorted(str(robot) for robot in own.get(RE.servedRobot, [])),
        derived_from=sorted(str(source) for source in own.get(PROV.wasDerivedFrom, [])),
        created=str(created[0]) if created else None,
        superseded_by=str(own[RE.supersededBy][0]) if RE.supersededBy in own else None,
        supersedes=str(own[RE.supersedes][0]) if RE.supersedes in own else None,
        changes=changes)


def map_file(knowledge_base: KnowledgeBase, record: MapRecord, role: str) -> tuple[bytes, StoredFile]:
    """The bytes of one file of a map, checked against their hash.

    Raises
    ------
    NotFound
        The map has no file of that role.
    """
    stored = _stored_file(record, role)
    return knowledge_base.blobs.get(stored.sha256), stored


def open_map_file(knowledge_base: KnowledgeBase, record: MapRecord, role: str) -> tuple[BlobReader, StoredFile]:
    """One file of a map opened for a streamed download (a large OctoMap is never held
    whole): its bytes come in chunks, checked against their hash (see
    :class:`kb.blobs.BlobReader`). The caller closes the reader.

    Raises
    ------
    NotFound
        The map has no file of that role.
    """
    stored = _stored_file(record, role)
    return knowledge_base.blobs.open(stored.sha256), stored


def _stored_file(record: MapRecord, role: str) -> StoredFile:
    if role not in record.files:
        raise NotFound(f"map {record.id} has no .{role} file; it has: "
                       f"{', '.join(sorted(record.files)) or 'none'}")
    return record.files[role]


def map_server_zip(members: list[tuple[str, bytes]]) -> bytes:
    """The YAML and its image in one archive, loadable by map_server once unpacked.

    Deterministic (fixed timestamps), so the same map always makes the same bytes.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in members:
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, data)
    return buffer.getvalue()
