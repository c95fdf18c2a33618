"""Moving a knowledge base between stores: ``roboearth export DIR`` and ``roboearth import DIR``.

An export folder holds ``knowledge.nq`` (every quad of every named graph, N-Quads), the
files under ``files/`` named by their sha256 as in the folder blob store (whatever blob
store, folder or S3, they come from or go to), and
``manifest.json`` (the counts and each file's sha256), so an import can check that it has
everything before it writes anything. The service's own state (the shared generation of a
remote store) is not knowledge and is not exported.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pyoxigraph as ox

from kb.blobs import FolderBlobStore
from kb.errors import BadInput, CorruptData
from kb.knowledge import KnowledgeBase
from kb.store.oxigraph import ntriples_text, triples_from_ox
from kb.store.sparql_http import SERVICE_GRAPH

#: Graphs written per update request on import: one transaction each, and a bounded request.
_GRAPHS_PER_WRITE = 200
_ALL_QUADS = "SELECT ?g ?s ?p ?o WHERE { GRAPH ?g { ?s ?p ?o } }"


def export_knowledge(knowledge_base: KnowledgeBase, folder: str | Path) -> dict:
    """Write every quad and every file of ``knowledge_base`` to ``folder``; return the manifest.

    Raises
    ------
    BadInput
        ``folder`` exists and is not empty.
    """
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise BadInput(f"the export folder {folder} is not empty", code="folder_not_empty")
    folder.mkdir(parents=True, exist_ok=True)
    rows = knowledge_base.store.query(_ALL_QUADS, union_default_graph=False)
    by_graph: dict[str, list] = defaultdict(list)
    for row in rows:
        if str(row["g"]) != SERVICE_GRAPH:
            by_graph[str(row["g"])].append((row["s"], row["p"], row["o"]))
    quads = 0
    with (folder / "knowledge.nq").open("w", encoding="utf-8") as output:
        for graph in sorted(by_graph):
            # N-Triples lines with the graph appended are N-Quads lines.
            for line in ntriples_text(by_graph[graph]).splitlines():
                output.write(f"{line[:-1].rstrip()} <{graph}> .\n")
                quads += 1
    files = folder / "files"
    exported = FolderBlobStore(files)
    digests = sorted(knowledge_base.blobs.digests())
    for digest in digests:
        exported.put(knowledge_base.blobs.get(digest))  # get checks the hash
    manifest = {"graphs": len(by_graph), "quads": quads, "files": digests}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return manifest


def import_knowledge(knowledge_base: KnowledgeBase, folder: str | Path) -> dict:
    """Load an export folder into ``knowledge_base``: files first, then the graphs
    (each replaced whole, a few hundred per transaction); return the manifest.

    Raises
    ------
    BadInput
        No manifest, or the quads do not parse or disagree with it.
    CorruptData
        A file is missing or its content does not hash to its name.
    """
    folder = Path(folder)
    try:
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise BadInput(f"{folder} is not an export folder: {error}", code="not_an_export") from None
    exported = FolderBlobStore(folder / "files")
    contents = []
    for digest in manifest["files"]:
        try:
            contents.append(exported.get(digest))
        except Exception as error:
            raise CorruptData(f"the export's file {digest} cannot be read: {error}") from None
    graphs: dict[str, list] = defaultdict(list)
    try:
        with (folder / "knowledge.nq").open("rb") as source:
            quads = ox.parse(source, format=ox.RdfFormat.N_QUADS)
            for quad in quads:
                graphs[quad.graph_name.value].append(ox.Triple(quad.subject, quad.predicate, quad.object))
    except (OSError, SyntaxError, ValueError) as error:
        raise BadInput(f"the export's quads do not parse: {error}", code="bad_export") from None
    if sum(len(triples) for triples in graphs.values()) != manifest["quads"]:
        raise BadInput("the export's quads disagree with its manifest", code="bad_export")
    for data in contents:
        knowledge_base.blobs.put(data)
    names = sorted(graphs)
    for start in range(0, len(names), _GRAPHS_PER_WRITE):
        batch = names[start:start + _GRAPHS_PER_WRITE]
        knowledge_base.store.replace_graphs({name: triples_from_ox(graphs[name]) for name in batch})
    return manifest
