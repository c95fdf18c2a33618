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
from kb.literals import double, integer, now_literal
from kb.service.maps import (content_map_id, file_triples, map_header, read_map,
                             record_from_triples, store_file, store_grid_files)
from kb.mapping.octomap import OT_HEADER, OctoMap, read_octomap, write_ot
from kb.service.descriptions import read_rdf_description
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
        described = read_rdf_description(knowledge_base, description, description_name)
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
                         octomap_name: str | None = None, *, author: str | None = None,
                         change: str = "upload",
                         provenance: Callable[[URIRef], list[Triple]] | None = None) -> dict:
    """Upload a whole new OctoMap for environment ``uid`` and make it the current revision.

    Returns :func:`environment_record` of the environment. The revision records the one
    it replaces (``prov:wasRevisionOf``) and ``author`` (the token's name); the maps of
    the replaced revision are queued for remaking (:mod:`kb.service.remaking`) and an
    ``octomap.revised`` event is stored, all in the revision's transaction. ``change``
    names how the revision was made; ``provenance``, given the new revision's IRI,
    returns triples that say more (scans inserted, say), stored in its graph.
    """
    environment_facts(knowledge_base, uid)  # NotFound before decoding a file for nothing
    decoded = _decode_octomap(knowledge_base, octomap)
    _commit_revision(knowledge_base, uid, octomap, octomap_name, decoded, author=author,
                     change=change, changed_voxels=None, based_on=None, provenance=provenance)
    return environment_record(knowledge_base, uid)


#: How often a merge is redone when another revision became current while it fused.
_MERGE_ATTEMPTS = 5


def merge_octomap_update(knowledge_base: KnowledgeBase, uid: str, update: bytes,
                         update_name: str | None = None, *, author: str | None = None) -> dict:
    """Fuse a partial OctoMap into environment ``uid``'s current revision, as octomap fuses
    measurements (:func:`kb.mapping.fusion.fuse_octomaps`), and make the result, written
    as ``.ot`` (log-odds kept), the new current revision. Returns the revision's record
    (:func:`revision_record`).

    Raises
    ------
    BadInput
        The update is not an OctoMap, or its resolution is not the map's
        (``resolution_mismatch``).
    Conflict
        The environment has no OctoMap to merge into (``no_octomap``), or other revisions
        kept arriving while this one was fused.
    NotFound
        No such environment.
    """
    from kb.mapping.fusion import fuse_octomaps

    environment_facts(knowledge_base, uid)  # NotFound before decoding a file for nothing
    decoded = _decode_octomap(knowledge_base, update)

    def fuse(current: OctoMap | None) -> tuple[OctoMap, int]:
        if current is None:
            raise Conflict(f"environment {uid!r} has no OctoMap to merge an update into; upload one "
                           f"with POST /api/environments/{uid}/octomaps", code="no_octomap")
        fused = fuse_octomaps(current, decoded)
        return fused.octomap, fused.changed_voxels

    revision = merge_into_current(knowledge_base, uid, fuse, "merged.ot", author=author, change="update")
    return revision_record(knowledge_base, uid, revision)


def merge_into_current(knowledge_base: KnowledgeBase, uid: str,
                       fuse: Callable[[OctoMap | None], tuple[OctoMap, int]], name: str, *,
                       author: str | None, change: str,
                       provenance: Callable[[URIRef, str | None], list[Triple]] | None = None) -> str:
    """Make environment ``uid``'s next revision from its current one: ``fuse`` gets the
    current tree (``None`` when there is none) and returns the new tree and how many
    voxels changed; the tree is written as ``.ot`` (log-odds kept) and committed
    (:func:`_commit_revision`) unless another revision became current meanwhile, when
    the fusion is redone on that one. ``provenance`` gets the new revision's IRI and the
    one it was fused into. Returns the new revision's IRI.

    Raises
    ------
    Conflict
        Other revisions kept arriving while this one was fused (``busy_environment``).
    PayloadTooLarge
        The new tree's file is over the upload limit.
    """
    from kb.service.requests import map_service

    facts = environment_facts(knowledge_base, uid)
    for _ in range(_MERGE_ATTEMPTS):
        based_on = facts["octomap"]
        current = read_map(knowledge_base, knowledge_base.uid_of(based_on, "maps")) if based_on else None
        tree, changed_voxels = fuse(map_service(knowledge_base).octomap(current) if current else None)
        data = write_ot(tree)
        if len(data) > knowledge_base.settings.max_upload_bytes:
            raise PayloadTooLarge(f"the merged OctoMap is {len(data)} bytes, more than the "
                                  f"{knowledge_base.settings.max_upload_bytes} of any OctoMap "
                                  "(setting ROBOEARTH_MAX_UPLOAD_BYTES)")
        revision = _commit_revision(
            knowledge_base, uid, data, name, tree, author=author, change=change,
            changed_voxels=changed_voxels, based_on=based_on or _NO_REVISION,
            provenance=(lambda iri: provenance(iri, based_on)) if provenance else None)
        if revision is not None:
            return revision
        facts = environment_facts(knowledge_base, uid)  # another revision won: fuse into it
    raise Conflict(f"environment {uid!r} got {_MERGE_ATTEMPTS} other revisions while this one "
                   "was made; send it again", code="busy_environment")


#: ``based_on`` of a revision made when the environment had none.
_NO_REVISION = ""


def _commit_revision(knowledge_base: KnowledgeBase, uid: str, data: bytes, name: str | None,
                     decoded: OctoMap, *, author: str | None, change: str,
                     changed_voxels: int | None, based_on: str | None,
                     provenance: Callable[[URIRef], list[Triple]] | None = None) -> str | None:
    """Store ``data`` as environment ``uid``'s new current revision, in one transaction
    with its remaking jobs and its event; ``None`` (nothing stored) when ``based_on`` is
    given and is no longer the current revision. Returns the revision's IRI.
    ``provenance`` (see :func:`add_octomap_revision`) adds triples to its graph."""
    from kb.service.background import background_work
    from kb.service.events import event_graphs
    from kb.service.remaking import remake_job_graphs

    environment = URIRef(knowledge_base.iri("environments", uid))
    revision, revision_triples = _octomap_revision(knowledge_base, environment, data, name, decoded)
    if provenance is not None:
        revision_triples += provenance(revision)
    with knowledge_base.writing:  # read, edit and write the environment graph as one step
        previous = environment_facts(knowledge_base, uid)["octomap"]
        if based_on is not None and (previous or _NO_REVISION) != based_on:
            return None
        if previous == str(revision):
            return previous  # the same bytes as the current revision: nothing changes
        if previous is not None and previous != str(revision):
            revision_triples.append((revision, PROV.wasRevisionOf, URIRef(previous)))
        revision_triples += [(revision, RE.changeKind, Literal(change))]
        if changed_voxels is not None:
            revision_triples.append((revision, RE.changedVoxels, integer(changed_voxels)))
        if author is not None:
            agent = URIRef(f"{revision}#author")
            revision_triples += [(revision, PROV.wasAttributedTo, agent), (agent, RDF.type, PROV.Agent),
                                 (agent, RDFS.label, Literal(author))]
        current = list(knowledge_base.run("graph", graph=environment))
        triples = [t for t in current if not (t[0] == environment and t[1] == RE.currentOctoMap)]
        triples += [(environment, RE.octoMapRevision, revision), (environment, RE.currentOctoMap, revision)]
        jobs = {}
        if previous is not None and previous != str(revision):
            jobs = remake_job_graphs(
                knowledge_base, str(environment),
                read_map(knowledge_base, knowledge_base.uid_of(previous, "maps")),
                record_from_triples(knowledge_base, knowledge_base.uid_of(str(revision), "maps"),
                                    revision_triples))
        graphs = {str(environment): _unique(triples), str(revision): revision_triples, **jobs}
        payload = {"revision": knowledge_base.uid_of(str(revision), "maps"),
                   "previous": previous and knowledge_base.uid_of(previous, "maps"),
                   "change": change, "changed_voxels": changed_voxels, "author": author,
                   "remaking": len(jobs)}
        graphs.update(event_graphs(knowledge_base, "octomap.revised", str(environment), payload))
        knowledge_base.store.replace_graphs(graphs)
    background_work(knowledge_base).wake()
    return str(revision)


def revision_record(knowledge_base: KnowledgeBase, uid: str, revision: str) -> dict:
    """One revision of environment ``uid`` as :func:`list_revisions` shows it."""
    for entry in list_revisions(knowledge_base, uid):
        if entry["iri"] == revision:
            return entry
    raise NotFound(f"environment {uid!r} has no revision {revision!r}")


def list_revisions(knowledge_base: KnowledgeBase, uid: str) -> list[dict]:
    """Every OctoMap revision of environment ``uid``, newest first, with its changes.

    Raises
    ------
    NotFound
        No such environment.
    """
    facts = environment_facts(knowledge_base, uid)
    revisions = []
    for row in knowledge_base.run("revisions", environment=URIRef(facts["iri"])):
        revision_id = knowledge_base.uid_of(str(row["revision"]), "maps")
        revisions.append({
            "id": revision_id, "iri": str(row["revision"]), "created": str(row["created"]),
            "current": str(row["revision"]) == facts["octomap"],
            "revision_of": knowledge_base.uid_of(str(row["previous"]), "maps") if "previous" in row else None,
            "author": str(row["author"]) if "author" in row else None,
            "change": str(row["change"]) if "change" in row else "upload",
            "changed_voxels": int(row["changedVoxels"].toPython()) if "changedVoxels" in row else None,
            "leaves": int(row["leaves"].toPython()) if "leaves" in row else None,
            "links": {"self": f"/api/maps/{revision_id}"},
        })
    return revisions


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
    """Everything an environment page or ``GET /api/environments/{uid}`` shows: its facts,
    the current OctoMap, every map (each ``current`` or not: a map of an older revision,
    or an older revision itself, is not), the revisions newest first and the progress of
    the maps being remade."""
    from kb.service.remaking import job_progress

    facts = environment_facts(knowledge_base, uid)
    maps = []
    for row in knowledge_base.run("environment-maps", environment=URIRef(facts["iri"])):
        map_id = knowledge_base.uid_of(str(row["map"]), "maps")
        if map_id is not None:
            record = read_map(knowledge_base, map_id)
            maps.append(record.to_json(knowledge_base) | {"current": is_current(record, facts)})
    octomap = None
    if facts["octomap"]:
        octomap_id = knowledge_base.uid_of(facts["octomap"], "maps")
        octomap = next((m for m in maps if m["id"] == octomap_id), None)
    return {**facts, "octomap": octomap, "maps": maps,
            "revisions": list_revisions(knowledge_base, uid),
            "remaking": job_progress(knowledge_base, facts["iri"])}


def is_current(record, facts: dict) -> bool:
    """Whether a map of the environment ``facts`` belongs to its current OctoMap revision
    (an OctoMap revision: is it; a generated map: is it made from it, and not superseded)."""
    if record.kind == "octomap":
        return record.iri == facts["octomap"]
    if record.kind in ("localization", "navigation"):
        return facts["octomap"] in record.derived_from and record.superseded_by is None
    return True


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
    triples = read_rdf_description(knowledge_base, data, name)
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
