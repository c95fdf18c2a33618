"""roboearth export / import: embedded -> Oxigraph server + SeaweedFS -> embedded keeps every
quad and every file."""

from __future__ import annotations

import json
import re

import pytest

from kb.errors import BadInput
from kb.knowledge import KnowledgeBase
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo
from kb.service.requests import MapRequest, map_service
from kb.settings import Settings
from tests import engines
from tests.service_client import cli


def normalised_quads(folder) -> list[str]:
    """The export's N-Quads lines, blank node labels replaced by their order of appearance."""
    labels: dict[str, str] = {}

    def rename(match):
        return labels.setdefault(match.group(0), f"_:b{len(labels)}")

    lines = (folder / "knowledge.nq").read_text(encoding="utf-8").splitlines()
    return sorted(re.sub(r"_:[A-Za-z0-9_-]+", rename, line) for line in sorted(lines))


def test_a_round_trip_through_an_oxigraph_server_and_s3_keeps_every_quad_and_file(tmp_path, engine_servers,
                                                                                  s3_location):
    engine = engine_servers("oxigraph-server")
    source = KnowledgeBase(Settings.load({"data": str(tmp_path / "source")}, environ={}))
    seed_demo(source)
    answer = map_service(source).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
    source.close()
    assert len(answer["maps"]) >= 3

    first = tmp_path / "first"
    cli("export", str(first), "--data", str(tmp_path / "source"))
    manifest = json.loads((first / "manifest.json").read_text())
    assert manifest["quads"] > 100 and len(manifest["files"]) >= 1

    remote = {"ROBOEARTH_STORE": engine.query_url, "ROBOEARTH_STORE_UPDATE": engine.update_url,
              "ROBOEARTH_BLOBS": s3_location}
    from kb.store.sparql_http import SparqlHttpStore

    store = SparqlHttpStore(engine.query_url, engine.update_url)
    engines.clear(store)
    store.close()
    printed = cli("import", str(first), "--data", str(tmp_path / "remote"), env=remote)
    assert f"{manifest['quads']} quads" in printed
    assert not (tmp_path / "remote" / "blobs").exists()  # the files went to the bucket
    second = tmp_path / "second"
    cli("export", str(second), "--data", str(tmp_path / "remote"), env=remote)

    cli("import", str(second), "--data", str(tmp_path / "back"))
    third = tmp_path / "third"
    cli("export", str(third), "--data", str(tmp_path / "back"))

    for folder in (second, third):
        assert json.loads((folder / "manifest.json").read_text()) == manifest
        assert normalised_quads(folder) == normalised_quads(first)


def test_import_refuses_a_damaged_export_before_writing(tmp_path):
    source = KnowledgeBase(Settings.load({"data": str(tmp_path / "source")}, environ={}))
    seed_demo(source)
    source.close()
    folder = tmp_path / "export"
    cli("export", str(folder), "--data", str(tmp_path / "source"))
    digest = json.loads((folder / "manifest.json").read_text())["files"][0]
    (folder / "files" / digest[:2] / digest).write_bytes(b"not the file")
    with pytest.raises(AssertionError, match="cannot be read"):
        cli("import", str(folder), "--data", str(tmp_path / "target"))
    target = KnowledgeBase(Settings.load({"data": str(tmp_path / "target")}, environ={}))
    assert target.store.graph_names() == []
    target.close()


def test_export_and_import_refuse_what_is_not_theirs(tmp_path):
    from kb.transfer import export_knowledge, import_knowledge

    knowledge_base = KnowledgeBase(Settings.load({"data": str(tmp_path / "data")}, environ={}))
    try:
        occupied = tmp_path / "occupied"
        occupied.mkdir()
        (occupied / "notes.txt").write_text("keep me")
        with pytest.raises(BadInput) as caught:
            export_knowledge(knowledge_base, occupied)
        assert caught.value.code == "folder_not_empty" and str(occupied) in caught.value.message
        assert (occupied / "notes.txt").read_text() == "keep me"

        with pytest.raises(BadInput) as caught:
            import_knowledge(knowledge_base, tmp_path / "nowhere")
        assert caught.value.code == "not_an_export" and "not an export folder" in caught.value.message

        export = tmp_path / "export"
        export_knowledge(knowledge_base, export)
        (export / "knowledge.nq").write_text("<http://x/s> <http://x/p> .\n")  # no object
        with pytest.raises(BadInput) as caught:
            import_knowledge(knowledge_base, export)
        assert caught.value.code == "bad_export" and "do not parse" in caught.value.message

        (export / "knowledge.nq").write_text("<http://x/s> <http://x/p> <http://x/o> <http://x/g> .\n")
        with pytest.raises(BadInput) as caught:  # the manifest counts no quad
            import_knowledge(knowledge_base, export)
        assert caught.value.code == "bad_export" and "disagree with its manifest" in caught.value.message
        assert knowledge_base.store.graph_names() == []
    finally:
        knowledge_base.close()
