"""Maps follow a new OctoMap revision: a queue of remaking jobs kept in the store.

When a revision becomes current, every localization and navigation map of the revision
it replaces gets a job ``<{base}jobs/{id}>``, committed in the revision's own
transaction, so pending work survives a restart and a crash never leaves a revision
without its jobs. A job's id is the id of the map it makes (a hash of the environment,
the new OctoMap, the kind and the voxel layers): one job per map id, and a job done
twice, by two processes, makes the same map. The queue is bounded
(``remake_queue_limit``).

A worker claims a job (pending, or running past its lease) under the write lock, makes
the map for the same robots, and commits in one transaction: the new map with its
changes against its predecessor (counts, and a PNG in :data:`~kb.mapping.grid.CHANGE_RGB`
colours), the old map marked ``re:supersededBy`` the new one, the job done, and the
events ``map.generated`` and ``map.superseded``.
"""

from __future__ import annotations

import time

from rdflib import Literal, URIRef
from rdflib.namespace import RDF

from kb.errors import NotFound
from kb.knowledge import KnowledgeBase
from kb.literals import double, integer, now_literal
from kb.mapping.grid import map_changes, read_map_server
from kb.service.background import background_work
from kb.service.events import event_graphs
from kb.service.maps import (CHANGE_COUNTS, MapRecord, file_triples, generated_map_id, map_file,
                             read_map, store_file)
from kb.service.requests import Planned, map_service, octomap_role
from kb.store import Triple
from kb.vocab import RE

#: The job states, as stored.
STATES = ("pending", "running", "done", "failed")


def remake_job_graphs(knowledge_base: KnowledgeBase, environment: str, previous: MapRecord | None,
                      revision: MapRecord) -> dict[str, list[Triple]]:
    """The job graphs that remake ``previous``'s maps from ``revision`` (both OctoMap
    revisions), as many as the queue's bound leaves room for. Call it with the write lock
    held, and commit the graphs with the revision."""
    if previous is None:
        return {}
    pending = len(knowledge_base.run("jobs", state=Literal("pending")))
    room = max(0, knowledge_base.settings.remake_queue_limit - pending)
    sha = revision.files[octomap_role(revision)].sha256
    threshold = knowledge_base.settings.occupancy_threshold
    graphs: dict[str, list[Triple]] = {}
    for row in knowledge_base.run("revision-maps", octomap=URIRef(previous.iri)):
        kind = str(row["kind"])
        if kind not in ("localization", "navigation") or len(graphs) >= room:
            continue
        first, last = int(row["minLayer"].toPython()), int(row["maxLayer"].toPython())
        map_id = generated_map_id(environment, sha, kind, first, last, threshold)
        job = URIRef(knowledge_base.iri("jobs", map_id))
        triples = [
            (job, RDF.type, RE.RemakeJob),
            (job, RE.uid, Literal(map_id)),
            (job, RE.jobState, Literal("pending")),
            (job, RE.aboutEnvironment, URIRef(environment)),
            (job, RE.jobMap, URIRef(knowledge_base.iri("maps", map_id))),
            (job, RE.fromMap, row["map"]),
            (job, RE.mapKind, Literal(kind)),
            (job, RE.minLayer, integer(first)),
            (job, RE.maxLayer, integer(last)),
            (job, RE.forRevision, URIRef(revision.iri)),
            (job, RE.enqueuedAt, now_literal()),
        ]
        triples += [(job, RE.servedRobot, URIRef(robot)) for robot in str(row.get("robots", "")).split()]
        graphs[str(job)] = triples
    return graphs


def job_progress(knowledge_base: KnowledgeBase, environment: str | None = None) -> dict:
    """How many jobs are in each state, and the unfinished ones (for pages and the API)."""
    bindings = {} if environment is None else {"environment": URIRef(environment)}
    counts = dict.fromkeys(STATES, 0)
    unfinished = []
    for row in knowledge_base.run("jobs", **bindings):
        state = str(row["state"])
        counts[state] = counts.get(state, 0) + 1
        if state != "done":
            unfinished.append({"id": knowledge_base.uid_of(str(row["job"]), "jobs"), "state": state,
                               "kind": str(row["kind"]), "enqueued": str(row["enqueued"]),
                               "error": str(row["error"]) if "error" in row else None})
    return {"counts": counts, "jobs": unfinished}


def run_next_job(knowledge_base: KnowledgeBase) -> bool:
    """Claim and do one due job; ``False`` when there is none."""
    now = time.time()
    # Oldest first; pending jobs are at most remake_queue_limit, so the query lists them all.
    candidates = list(reversed(knowledge_base.run("jobs", state=Literal("pending")).rows))
    candidates += [row for row in knowledge_base.run("jobs", state=Literal("running"))
                   if float(row["leaseUntil"].toPython()) < now]
    for row in candidates:
        claimed = _claim(knowledge_base, str(row["job"]))
        if claimed is not None:
            _remake(knowledge_base, str(row["job"]), claimed)
            return True
    return False


def _claim(knowledge_base: KnowledgeBase, job: str) -> list[Triple] | None:
    """Mark the job running with a lease, if it is still pending or its lease lapsed."""
    with knowledge_base.writing:
        triples = list(knowledge_base.run("graph", graph=URIRef(job)))
        facts = {p: o for _, p, o in triples}
        state = str(facts.get(RE.jobState, ""))
        lapsed = state == "running" and float(facts[RE.leaseUntil].toPython()) < time.time()
        if state != "pending" and not lapsed:
            return None
        claimed = _with_state(job, triples, "running")
        claimed.append((URIRef(job), RE.leaseUntil,
                        double(time.time() + knowledge_base.settings.job_lease)))
        knowledge_base.store.replace_graph(job, claimed)
        return claimed


def _with_state(job: str, triples: list[Triple], state: str, error: str | None = None) -> list[Triple]:
    kept = [t for t in triples if t[1] not in (RE.jobState, RE.leaseUntil, RE.jobError)]
    kept.append((URIRef(job), RE.jobState, Literal(state)))
    if error is not None:
        kept.append((URIRef(job), RE.jobError, Literal(error[:500])))
    return kept


def _remake(knowledge_base: KnowledgeBase, job: str, triples: list[Triple]) -> None:
    facts: dict = {}
    robots = []
    for _, predicate, value in triples:
        facts[predicate] = value
        if predicate == RE.servedRobot:
            robots.append(str(value))
    try:
        graphs = _remade_graphs(knowledge_base, facts, sorted(robots))
    except Exception as error:  # noqa: BLE001 - any failure is the job's, recorded on it
        knowledge_base.store.replace_graph(job, _with_state(job, triples, "failed",
                                                            f"{type(error).__name__}: {error}"))
        return
    with knowledge_base.writing:
        environment = str(facts[RE.aboutEnvironment])
        new_id = knowledge_base.uid_of(str(facts[RE.jobMap]), "maps")
        old_id = knowledge_base.uid_of(str(facts[RE.fromMap]), "maps")
        graphs[job] = _with_state(job, triples, "done")
        record = graphs.pop("record")
        common = {"kind": str(facts[RE.mapKind]), "revision": knowledge_base.uid_of(
            str(facts[RE.forRevision]), "maps")}
        graphs.update(event_graphs(knowledge_base, "map.generated", environment, {
            **common, "map": new_id, "supersedes": old_id, "changes": record["changes"],
            "robots": [knowledge_base.uid_of(r, "robots") or r for r in sorted(robots)]}))
        graphs.update(event_graphs(knowledge_base, "map.superseded", environment, {
            **common, "map": old_id, "superseded_by": new_id, "changes": record["changes"]}))
        knowledge_base.store.replace_graphs(graphs)
    background_work(knowledge_base).wake()  # the events' deliveries


def _remade_graphs(knowledge_base: KnowledgeBase, facts: dict, robots: list[str]) -> dict:
    """The new map's graph (with its changes) and the old map's, marked superseded."""
    service = map_service(knowledge_base)
    revision = read_map(knowledge_base, knowledge_base.uid_of(str(facts[RE.forRevision]), "maps"))
    old = read_map(knowledge_base, knowledge_base.uid_of(str(facts[RE.fromMap]), "maps"))
    environment_uid = knowledge_base.uid_of(str(facts[RE.aboutEnvironment]), "environments")
    from kb.service.environments import environment_facts

    environment = environment_facts(knowledge_base, environment_uid)
    new_id = knowledge_base.uid_of(str(facts[RE.jobMap]), "maps")
    try:  # a request made it first: keep the robots it served
        robots = sorted(set(robots) | set(read_map(knowledge_base, new_id).robots))
    except NotFound:
        pass
    planned = Planned(str(facts[RE.mapKind]), new_id, int(facts[RE.minLayer].toPython()),
                      int(facts[RE.maxLayer].toPython()))
    triples, grid = service.map_graph(planned, environment, revision, robots)
    yaml_bytes, _ = map_file(knowledge_base, old, "yaml")
    image, _ = map_file(knowledge_base, old, "pgm")
    counts, png = map_changes(read_map_server(yaml_bytes, image), grid)
    iri = URIRef(knowledge_base.iri("maps", new_id))
    stored = store_file(knowledge_base, "changes", png, f"{new_id}-changes.png")
    triples += [(iri, RE.supersedes, URIRef(old.iri))] + file_triples(iri, stored)
    triples += [(iri, predicate, integer(counts[name])) for name, predicate in CHANGE_COUNTS.items()]
    old_triples = list(knowledge_base.run("graph", graph=URIRef(old.iri)))
    old_triples = [t for t in old_triples if t[1] != RE.supersededBy]
    old_triples.append((URIRef(old.iri), RE.supersededBy, iri))
    return {str(iri): triples, old.iri: old_triples, "record": {"changes": counts}}
