"""Scans sent to an environment: inserted into its current OctoMap, stored as a revision.

A robot with scans but no OctoMap (the paper's "simple platforms with low computational
power") sends them with their sensor poses; the service inserts them as octomap's
``insertPointCloud`` does (:mod:`kb.mapping.scans`) into the environment's current
revision, or into a new tree, and stores the result, with its full log-odds (``.ot``),
through :func:`~kb.service.environments.merge_into_current` like a merged update: a
revision of the one before (its author, the voxels changed), its maps remade and an
``octomap.revised`` event in the same transaction. The revision's graph says which scans
(each file's sha256, size, points and pose) and which sensor model made it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF

from kb.errors import BadInput
from kb.knowledge import KnowledgeBase
from kb.literals import double, integer, now_literal
from kb.mapping.octomap import OctoMap
from kb.mapping.scan_files import read_scan_file
from kb.mapping.scans import Scan, SensorModel, insert_scans
from kb.service.environments import check_size, environment_facts, environment_record, merge_into_current
from kb.service.maps import software_agent
from kb.store import Triple
from kb.vocab import RE


@dataclass(frozen=True)
class ScanFile:
    """One uploaded scan file and, for a point cloud, its sensor pose (see
    :func:`kb.mapping.scan_files.pose_from_json`)."""

    data: bytes
    name: str | None = None
    pose: Mapping | None = None


def insert_environment_scans(knowledge_base: KnowledgeBase, uid: str, files: Sequence[ScanFile], *,
                             resolution: object = None, max_range: object = -1.0,
                             sensor_model: SensorModel = SensorModel(),
                             author: str | None = None) -> dict:
    """Insert the scans of ``files``, in order, into environment ``uid``'s current OctoMap
    (or a new one) and store the result as its new current revision, attributed to
    ``author`` (the token's name).

    Returns
    -------
    dict
        The environment's record after (see :func:`environment_record`), plus
        ``"revision"``: the new revision's map answer, and ``"scans"``/``"points"``.

    Raises
    ------
    NotFound
        No such environment.
    BadInput
        No file, a file that is not a scan (the message names it), a resolution missing
        for an environment without an OctoMap or differing from its OctoMap's, a bad
        max range or sensor model.
    PayloadTooLarge
        A file over the upload limit, more points than ``scan_max_points`` or more
        changed voxels than ``scan_max_voxels``.
    Conflict
        Other revisions kept arriving while the scans were inserted (``busy_environment``).
    """
    settings = knowledge_base.settings
    environment_facts(knowledge_base, uid)  # NotFound before reading the files
    if not files:
        raise BadInput("send at least one scan file (multipart field 'scan')", code="missing_file")
    scans: list[tuple[ScanFile, list[Scan]]] = []
    points = 0
    for index, scan_file in enumerate(files):
        name = scan_file.name or f"scan {index + 1}"
        check_size(knowledge_base, scan_file.data, f"scan file {name!r}")
        found = read_scan_file(scan_file.data, pose=scan_file.pose, name=name,
                               max_points=settings.scan_max_points - points,
                               max_bytes=settings.max_upload_bytes)
        points += sum(scan.point_count for scan in found)
        scans.append((scan_file, found))
    inserted = [scan for _, found in scans for scan in found]
    made: list[OctoMap] = []

    def fuse(tree: OctoMap | None) -> tuple[OctoMap, int]:
        chosen = resolution
        if chosen in (None, ""):
            if tree is None:
                raise BadInput(f"environment {uid!r} has no OctoMap yet: give the resolution "
                               "(metres) of the one the scans make", code="missing_resolution")
            chosen = tree.resolution
        result = insert_scans(inserted, chosen, octomap=tree, max_range=max_range,
                              sensor_model=sensor_model, max_voxels=settings.scan_max_voxels)
        made.append(result.octomap)
        return result.octomap, result.changed_voxels

    def provenance(revision: URIRef, previous: str | None) -> list[Triple]:
        return _provenance(knowledge_base, revision, previous, scans, made[-1].resolution,
                           float(max_range), sensor_model)

    merge_into_current(knowledge_base, uid, fuse, "scans.ot", author=author, change="scans",
                       provenance=provenance)
    record = environment_record(knowledge_base, uid)
    revision_id = record["octomap"]["id"] if record.get("octomap") else None
    return {**record, "revision": record.get("octomap"), "revision_id": revision_id,
            "scans": sum(len(found) for _, found in scans), "points": points}


def _provenance(knowledge_base: KnowledgeBase, revision: URIRef, previous: str | None,
                scans: list[tuple[ScanFile, list[Scan]]], resolution: float, max_range: float,
                model: SensorModel) -> list[Triple]:
    activity = URIRef(f"{revision}#scan-insertion")
    agent, agent_triples = software_agent(knowledge_base)
    triples: list[Triple] = [
        (revision, PROV.wasGeneratedBy, activity),
        (activity, RDF.type, PROV.Activity),
        (activity, RDF.type, RE.ScanInsertion),
        (activity, PROV.wasAssociatedWith, agent),
        (activity, PROV.endedAtTime, now_literal()),
        (activity, RE.resolution, double(resolution)),
        (activity, RE.maxRange, double(max_range)),
        (activity, RE.probHit, double(model.prob_hit)),
        (activity, RE.probMiss, double(model.prob_miss)),
        (activity, RE.clampMin, double(model.clamp_min)),
        (activity, RE.clampMax, double(model.clamp_max)),
    ] + agent_triples
    if previous is not None:
        triples += [(activity, PROV.used, URIRef(previous)), (revision, PROV.wasDerivedFrom, URIRef(previous))]
    for index, (scan_file, found) in enumerate(scans):
        node = URIRef(f"{revision}#scan-{index + 1}")
        triples += [
            (activity, PROV.used, node),
            (node, RDF.type, RE.ScanFile),
            (node, RE.position, integer(index + 1)),
            (node, RE.sha256, Literal(hashlib.sha256(scan_file.data).hexdigest())),
            (node, RE.byteSize, integer(len(scan_file.data))),
            (node, RE.scanCount, integer(len(found))),
            (node, RE.pointCount, integer(sum(scan.point_count for scan in found))),
        ]
        if scan_file.name:
            triples.append((node, RE.fileName, Literal(scan_file.name)))
        if scan_file.pose:
            translation, rotation = found[0].translation, found[0].rotation
            triples += [(node, RE.sensorOrigin, Literal(" ".join(repr(float(v)) for v in translation))),
                        (node, RE.sensorOrientation, Literal(" ".join(repr(float(v)) for v in rotation)))]
    return triples
