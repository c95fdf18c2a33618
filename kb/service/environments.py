"""Environments: an OctoMap and an optional RDF description under a uid; their maps.

An environment is the graph ``<{base}environments/{uid}>``: its label, floor height,
the OctoMap revisions uploaded for it (each a map graph of its own) and any imported
description (RoboEarth's environment files: a room in a building on a street, with
``knowrob:roomNumber``). Uploads are decoded and validated before anything is stored,
and the environment graph and its revision's graph are committed in one transaction.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF, RDFS

from kb.errors import BadInput, Conflict, NotFound, PayloadTooLarge
from kb.mapping.grid import read_map_server, to_pgm
from kb.identifiers import check_uid
from kb.knowledge import KnowledgeBase
from kb.literals import double, now_literal
from kb.service.maps import (content_map_id, file_triples, map_header, read_map,
                     store_file, store_grid_files)
from kb.mapping.octomap import OT_HEADER, OctoMap, read_octomap
from kb.robot.description import description_format, document_base_iri
from kb.robot.srdl import parse_srdl
from kb.store import Triple
from kb.vocab import KNOWROB, RE, ROBOEARTH


def check_size(knowledge_base: KnowledgeBase, data: bytes, what: str) -> bytes:
    """Refuse an upload over ``max_upload_bytes`` (413) or an empty one (400)."""
    limit = knowledge_base.settings.max_upload_bytes
    if len(data) > limit:
        raise PayloadTooLarge(f"the {what} is {len(data)} bytes; the limit is {limit} bytes "
                              "(setting ROBOEARTH_MAX_UPLOAD_BYTES)")
    if not data:
        raise BadInput(f"the {what} is empty", code="empty_upload")
    return data


def check_floor_height(value: object) -> float:
    try:
        height = float(value)
    except (TypeError, ValueError):
        raise BadInput(f"floor_height must be a number of metres, got {value!r}",
                       code="bad_floor_height") from None
    if not math.isfinite(height) or abs(height) > 10_000:
        raise BadInput(f"floor_height must be a finite number of metres, got {value!r}",
                       code="bad_floor_height")
    return height


def read_rdf_document(knowledge_base: KnowledgeBase, data: bytes, name: str | None) -> list[Triple]:
    """The triples of an uploaded RDF/XML or Turtle document, read as safely as an SRDL
    (no external entity, no entity bomb) and with KnowRob's IRIs normalised.

    Raises
    ------
    BadInput
        It is not RDF (a URDF, say) or does not parse.
    """
    kind = description_format(data)
    if kind == "urdf":
        raise BadInput(f"{name or 'the file'} is a URDF, not an RDF document", code="bad_description")
    triples, _ = parse_srdl(data, kind, base_iri=document_base_iri(name, "description"),
                            max_bytes=knowledge_base.settings.max_upload_bytes)
    # What a document says about the service's own resources (an environment's floor
    # height, a map) is the service's to say: those triples are left out.
    kept, _ = knowledge_base.without_claims_on_own_iris(triples)
    return kept


def environment_exists(knowledge_base: KnowledgeBase, uid: str) -> bool:
    return len(knowledge_base.run("environments", environment=URIRef(knowledge_base.iri("environments", uid)))) > 0


def register_environment(knowledge_base: KnowledgeBase, uid: str, *, octomap: bytes | None = None,
                         octomap_name: str | None = None, label: str | None = None,
                         floor_height: object = 0.0, description: bytes | None = None,
                         description_name: str | None = None) -> dict:
    """Register a new environment and return :func:`environment_record` of it.

    Raises
    ------
    BadInput
        A bad uid, floor height, OctoMap or description (the message says which and why).
        An environment may have neither yet: its OctoMap can come later, from an upload or
        from scans.
    PayloadTooLarge
        A file over the upload limit.
    Conflict
        An environment with this uid exists.
    """
    check_uid(uid, "environment uid")
    height = check_floor_height(floor_height)
    decoded = _decode_octomap(knowledge_base, octomap) if octomap is not None else None
    described = None
    if description is not None:
        check_size(knowledge_base, description, "description")
        described = read_rdf_document(knowledge_base, description, description_name)
    environment = URIRef(knowledge_base.iri("environments", uid))
    triples: list[Triple] = [
        (environment, RDF.type, RE.Environment),
        (environment, RDF.type, PROV.Entity),
        (environment, RE.uid, Literal(uid)),
        (environment, RDFS.label, Literal(label.strip() if label and label.strip() else uid)),
        (environment, RE.floorHeight, double(height)),
        (environment, PROV.generatedAtTime, now_literal()),
    ]
    if described is not None:
        triples.extend(described)
    graphs = {str(environment): triples}
    if decoded is not None:
        revision, revision_triples = _octomap_revision(knowledge_base, environment, octomap, octomap_name, decoded)
        triples += [(environment, RE.octoMapRevision, revision), (environment, RE.currentOctoMap, revision)]
        graphs[str(revision)] = revision_triples
    with knowledge_base.writing:
        if environment_exists(knowledge_base, uid):
            raise Conflict(f"environment {uid!r} exists already; add a new OctoMap with "
                           f"POST /api/environments/{uid}/octomaps", code="environment_exists")
        knowledge_base.store.replace_graphs(graphs)
    return environment_record(knowledge_base, uid)


def add_octomap_revision(knowledge_base: KnowledgeBase, uid: str, octomap: bytes,
                         octomap_name: str | None = None,
                         provenance: Callable[[URIRef], list[Triple]] | None = None) -> dict:
    """Upload a new OctoMap for environment ``uid`` and make it the current one.

    Maps made from earlier revisions stay, linked to the revision they came from.
    ``provenance``, given the new revision's IRI, returns triples that say how it was
    made (scans inserted, say); they go into the revision's graph.
    """
    environment = URIRef(knowledge_base.iri("environments", uid))
    environment_facts(knowledge_base, uid)  # NotFound before decoding a file for nothing
    decoded = _decode_octomap(knowledge_base, octomap)
    revision, revision_triples = _octomap_revision(knowledge_base, environment, octomap, octomap_name, decoded)
    if provenance is not None:
        revision_triples += provenance(revision)
    with knowledge_base.writing:  # read, edit and write the environment graph as one step
        current = list(knowledge_base.run("graph", graph=environment))
        triples = [t for t in current if not (t[0] == environment and t[1] == RE.currentOctoMap)]
        triples += [(environment, RE.octoMapRevision, revision), (environment, RE.currentOctoMap, revision)]
        knowledge_base.store.replace_graphs({str(environment): _unique(triples), str(revision): revision_triples})
    return environment_record(knowledge_base, uid)


def _decode_octomap(knowledge_base: KnowledgeBase, data: bytes) -> OctoMap:
    check_size(knowledge_base, data, "OctoMap file")
    return read_octomap(data)


def _octomap_revision(knowledge_base: KnowledgeBase, environment: URIRef, data: bytes,
                      name: str | None, octomap: OctoMap) -> tuple[URIRef, list[Triple]]:
    role = "ot" if data.startswith(OT_HEADER) else "bt"
    stored = store_file(knowledge_base, role, data, _file_name(name, role))
    map_id = content_map_id("octomap", str(environment), stored.sha256)
    revision = URIRef(knowledge_base.iri("maps", map_id))
    low, high = octomap_extent(octomap)
    box = URIRef(f"{revision}#extent")
    triples = map_header(knowledge_base, map_id, "octomap", str(environment)) + [
        (revision, RDF.type, ROBOEARTH.OctoMap),
        (revision, RE.resolution, double(octomap.resolution)),
        (revision, RE.treeType, Literal(octomap.tree_type)),
        (revision, RE.leafCount, Literal(len(octomap.size))),
        (revision, RE.extent, box),
        (box, RDF.type, RE.BoundingBox),
        (box, RE.minX, double(low[0])), (box, RE.minY, double(low[1])), (box, RE.minZ, double(low[2])),
        (box, RE.maxX, double(high[0])), (box, RE.maxY, double(high[1])), (box, RE.maxZ, double(high[2])),
        (revision, PROV.generatedAtTime, now_literal()),
        (revision, ROBOEARTH.linkToMapFile, Literal(f"/api/maps/{map_id}.{role}")),
    ] + file_triples(revision, stored)
    return revision, triples


def octomap_extent(octomap: OctoMap) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The box around all leaves, in metres: (min xyz, max xyz)."""
    if len(octomap.size) == 0:
        return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    low = octomap.origin.min(axis=0) * octomap.resolution
    high = (octomap.origin + octomap.size[:, None]).max(axis=0) * octomap.resolution
    return tuple(float(v) for v in low), tuple(float(v) for v in high)


def _file_name(name: str | None, role: str) -> str:
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    safe = "".join(ch for ch in base if ch.isalnum() or ch in "._-")[:100]
    return safe if safe.endswith("." + role) else f"octomap.{role}"


def _unique(triples: Iterable[Triple]) -> list[Triple]:
    return list(dict.fromkeys(triples))


# -- reading environments back (one data function for the API and the pages) -------

def environment_facts(knowledge_base: KnowledgeBase, uid: str) -> dict:
    """The environment's own facts: uid, IRI, label, floor height, current OctoMap IRI.

    Raises
    ------
    NotFound
        No environment has that uid.
    """
    environment = knowledge_base.iri("environments", check_uid(uid, "environment uid"))
    for row in knowledge_base.run("environments", environment=URIRef(environment)):
        return _facts(row) | {"octomap": str(row["octomap"]) if "octomap" in row else None}
    raise NotFound(f"no environment {uid!r}")


def _facts(row: dict) -> dict:
    return {
        "uid": str(row["uid"]), "iri": str(row["environment"]),
        "label": str(row.get("label", row["uid"])),
        "floor_height": float(row["floorHeight"].toPython()) if "floorHeight" in row else 0.0,
    }


def environment_record(knowledge_base: KnowledgeBase, uid: str) -> dict:
    """Everything an environment page or ``GET /api/environments/{uid}`` shows."""
    facts = environment_facts(knowledge_base, uid)
    maps = []
    for row in knowledge_base.run("environment-maps", environment=URIRef(facts["iri"])):
        map_id = knowledge_base.uid_of(str(row["map"]), "maps")
        if map_id is not None:
            maps.append(read_map(knowledge_base, map_id).to_json(knowledge_base))
    octomap = None
    if facts["octomap"]:
        octomap_id = knowledge_base.uid_of(facts["octomap"], "maps")
        octomap = next((m for m in maps if m["id"] == octomap_id), None)
    return {**facts, "octomap": octomap, "maps": maps}


def list_environments(knowledge_base: KnowledgeBase) -> list[dict]:
    """Every environment's own facts, by uid."""
    return [_facts(row) | {"octomap": knowledge_base.uid_of(str(row["octomap"]), "maps")
                           if "octomap" in row else None}
            for row in knowledge_base.run("environments")]


# -- maps attached to an environment as they are -------------------------------------

def attach_semantic_map(knowledge_base: KnowledgeBase, uid: str, data: bytes,
                        name: str | None = None) -> dict:
    """Store a KnowRob semantic environment map (OWL) for environment ``uid``.

    Raises
    ------
    BadInput
        The file is not RDF, or holds no ``knowrob:SemanticEnvironmentMap`` individual.
    NotFound
        No such environment.
    """
    facts = environment_facts(knowledge_base, uid)
    check_size(knowledge_base, data, "semantic map")
    triples = read_rdf_document(knowledge_base, data, name)
    individuals = sorted({str(s) for s, p, o in triples
                          if p == RDF.type and o == KNOWROB.SemanticEnvironmentMap})
    if not individuals:
        raise BadInput("the file holds no individual of type knowrob:SemanticEnvironmentMap",
                       code="not_a_semantic_map")
    stored = store_file(knowledge_base, "owl", data, "semantic-map.owl")
    map_id = content_map_id("semantic", facts["iri"], stored.sha256)
    iri = URIRef(knowledge_base.iri("maps", map_id))
    graph = map_header(knowledge_base, map_id, "semantic", facts["iri"]) + [
        (iri, PROV.generatedAtTime, now_literal()),
    ] + [(iri, RE.describes, URIRef(individual)) for individual in individuals]
    graph += file_triples(iri, stored) + list(triples)
    knowledge_base.store.replace_graph(str(iri), _unique(graph))
    return read_map(knowledge_base, map_id).to_json(knowledge_base)


def upload_occupancy_map(knowledge_base: KnowledgeBase, uid: str, yaml_data: bytes,
                         image_data: bytes) -> dict:
    """Store a robot's own 2D map (map_server YAML and its PGM or PNG) for ``uid``.

    The map is validated and re-encoded in the service's own trinary form, so every
    stored 2D map downloads the same way.

    Raises
    ------
    BadInput
        The YAML or image is malformed or they disagree (see :func:`kb.mapping.grid.read_map_server`).
    """
    facts = environment_facts(knowledge_base, uid)
    check_size(knowledge_base, yaml_data, "map YAML")
    check_size(knowledge_base, image_data, "map image")
    grid = read_map_server(yaml_data, image_data)
    map_id = content_map_id("occupancy", facts["iri"], to_pgm(grid), repr(grid.resolution), repr(grid.origin))
    iri = URIRef(knowledge_base.iri("maps", map_id))
    graph = (map_header(knowledge_base, map_id, "occupancy", facts["iri"])
             + [(iri, PROV.generatedAtTime, now_literal())]
             + store_grid_files(knowledge_base, map_id, grid))
    knowledge_base.store.replace_graph(str(iri), graph)
    return read_map(knowledge_base, map_id).to_json(knowledge_base)
