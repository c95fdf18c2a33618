"""Scans sent to an environment: inserted into its current OctoMap, stored as a revision.

A robot with scans but no OctoMap (the paper's "simple platforms with low computational
power") sends them with their sensor poses; the service inserts them as octomap's
``insertPointCloud`` does (:mod:`kb.mapping.scans`) into the environment's current
revision, or into a new tree, and stores the result, with its full log-odds (``.ot``),
through :func:`~kb.service.environments.add_octomap_revision` like any other revision:
its 2D maps follow as they do for an upload. The revision's graph says which scans
(each file's sha256, size, points and pose) and which sensor model made it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from rdflib import Literal, URIRef
from rdflib.namespace import PROV, RDF

from kb.errors import BadInput, PayloadTooLarge
from kb.knowledge import KnowledgeBase
from kb.literals import double, integer, now_literal
from kb.mapping.scan_files import read_scan_file
from kb.mapping.scans import Scan, SensorModel, encode_octomap, insert_scans
from kb.service.environments import add_octomap_revision, check_size, environment_facts
from kb.service.maps import read_map, software_agent
from kb.service.requests import map_service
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
                             sensor_model: SensorModel = SensorModel()) -> dict:
    """Insert the scans of ``files``, in order, into environment ``uid``'s current OctoMap
    (or a new one) and store the result as its new current revision.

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
    """
    settings = knowledge_base.settings
    facts = environment_facts(knowledge_base, uid)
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
    current = read_map(knowledge_base, knowledge_base.uid_of(facts["octomap"], "maps")) \
        if facts["octomap"] else None
    tree = map_service(knowledge_base).octomap(current) if current is not None else None
    if resolution in (None, ""):
        if tree is None:
            raise BadInput(f"environment {uid!r} has no OctoMap yet: give the resolution "
                           "(metres) of the one the scans make", code="missing_resolution")
        resolution = tree.resolution
    result = insert_scans([scan for _, found in scans for scan in found], resolution,
                          octomap=tree, max_range=max_range, sensor_model=sensor_model,
                          max_voxels=settings.scan_max_voxels)
    data = encode_octomap(result, "ot")
    if len(data) > settings.max_upload_bytes:
        raise PayloadTooLarge(f"the OctoMap the scans make is {len(data)} bytes, more than "
                              f"the {settings.max_upload_bytes} of any OctoMap "
                              "(setting ROBOEARTH_MAX_UPLOAD_BYTES)")

    def provenance(revision: URIRef) -> list[Triple]:
        return _provenance(knowledge_base, revision, current.iri if current else None, scans,
                           result.resolution, float(max_range), sensor_model)

    record = add_octomap_revision(knowledge_base, uid, data, "scans.ot", provenance)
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
