"""A synthetic knowledge base of many environments and maps, as N-Quads for ``oxigraph load``.

Run from the repository root::

    python benchmarks/scale_data.py OUT.nq [--environments 100000] [--maps 1000000] [--robots 1000]

The graphs are copies of what the service itself stores (made here with the project's own
code on an embedded store and exported: the demo environment, its OctoMap revision, the
demo robot and the localization and navigation maps a request made for it), whole, with
every triple the service writes: each environment's graph and its OctoMap revision's
graph; ``--robots`` robots (the demo robot's SRDL and inferred graphs under new uids); then
``--maps`` map graphs spread evenly over the environments, half localization and half
navigation, each over its own voxel layers and served to one of the robots. Ids are what
the service mints: a map's is :func:`kb.service.maps.generated_map_id` of its environment,
its OctoMap's sha256, kind, layers and threshold, so the ids are spread over the key space
as real ones are (the files they name do not exist; each file's sha256 is a hash of its
map id and role). Uids are ``env-NNNNNN`` and ``fleet-NNNN``. Layers repeat across
environments, as they do when robots of a few shapes visit many buildings.

The text is plain string formatting of per-graph templates (no RDF library per triple):
about 1 s per 10,000 maps. ``--parts K`` writes K files (``OUT`` with ``-0``, ``-1``, ...
before its suffix) that ``oxigraph load`` reads in parallel.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
import tempfile
import time
from contextlib import ExitStack
from datetime import datetime, timedelta, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.literals import double  # noqa: E402
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.service.maps import generated_map_id  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.settings import Settings  # noqa: E402
from kb.store.oxigraph import binding_text  # noqa: E402
from kb.transfer import export_knowledge  # noqa: E402

#: Maps of one environment share its OctoMap revision's time; each map is this much later.
_MAP_INTERVAL = timedelta(seconds=7)
_FILE_ROLES = ("pgm", "png", "yaml", "zip")
_SHA256 = re.compile(r'"([0-9a-f]{64})"')


def demo_export(folder: Path, base_iri: str) -> dict[str, list[str]]:
    """The demo environment, robot and both maps, stored by the service and exported;
    N-Quads lines by graph."""
    knowledge_base = KnowledgeBase(Settings.load({"data": str(folder / "data"), "base_iri": base_iri},
                                                 environ={}))
    try:
        seed_demo(knowledge_base)
        map_service(knowledge_base).request(MapRequest(environment=DEMO_ENVIRONMENT, robot=DEMO_ROBOT))
        export_knowledge(knowledge_base, folder / "export")
    finally:
        knowledge_base.close()
    graphs: dict[str, list[str]] = {}
    for line in (folder / "export" / "knowledge.nq").read_text(encoding="utf-8").splitlines():
        graph = line.rsplit(" ", 2)[-2]
        graphs.setdefault(graph[1:-1], []).append(line)
    return graphs


def _kind(lines: list[str]) -> str | None:
    for line in lines:
        found = re.search(r'#mapKind> "(\w+)"', line)
        if found:
            return found.group(1)
    return None


def templates(graphs: dict[str, list[str]], base_iri: str) -> dict[str, str]:
    """``str.format`` templates of the exported graphs, whole: ``environment`` (the
    environment's graph and its OctoMap revision's), ``robot`` (both graphs of a robot)
    and ``localization`` / ``navigation`` (one map each).

    Fields: ``uid`` (environment), ``octomap`` (its revision's id), ``octomap_sha``,
    ``label``, ``time``; ``robot`` (uid) and ``robot_name`` (its SRDL's name); for a map
    also ``map`` (id), ``min`` / ``max`` (layers), ``min_z`` / ``max_z`` (their heights
    as N-Triples literals), ``sha_pgm``, ``sha_png``, ``sha_yaml``, ``sha_zip``.
    """
    environment = f"{base_iri}environments/{DEMO_ENVIRONMENT}"
    robot = f"{base_iri}robots/{DEMO_ROBOT}"
    by_kind = {_kind(lines): graph for graph, lines in graphs.items() if "/maps/" in graph}
    octomap_id = by_kind["octomap"].rsplit("/", 1)[1]
    robot_name = DEMO_ROBOT.replace("-", "_")
    label = next(re.search(r'label> "([^"]*)"', line).group(1) for line in graphs[environment]
                 if "rdf-schema#label>" in line)

    def fill(lines: list[str], shas: dict[str, str], map_id: str | None = None) -> str:
        text = "\n".join(lines) + "\n"
        text = text.replace("{", "{{").replace("}", "}}")
        for sha, field in shas.items():  # before the ids: 64 hex digits could hold 32 of them
            text = text.replace(sha, "{" + field + "}")
        if map_id is not None:
            text = text.replace(map_id, "{map}")
        text = text.replace(octomap_id, "{octomap}")
        text = text.replace(f'"{label}"', '"{label}"')
        text = text.replace(DEMO_ENVIRONMENT, "{uid}").replace(DEMO_ROBOT, "{robot}")
        text = text.replace(robot_name, "{robot_name}")
        return re.sub(r'"\d{4}-\d\d-\d\dT[^"]*"(\^\^<http://www.w3.org/2001/XMLSchema#dateTime>)',
                      r'"{time}"\1', text)

    octomap_lines = graphs[by_kind["octomap"]]
    octomap_sha = {_SHA256.search(line).group(1): "octomap_sha" for line in octomap_lines if "#sha256>" in line}
    result = {"environment": fill(graphs[environment] + octomap_lines, octomap_sha),
              "robot": fill(graphs[robot] + graphs[f"{robot}/inferred"], {})}
    for kind in ("localization", "navigation"):
        graph = by_kind[kind]
        lines = graphs[graph]
        shas = {}
        for line in lines:
            if "#sha256>" in line:
                role = re.search(r"#(\w+)> <[^>]*#sha256>", line).group(1)
                shas[_SHA256.search(line).group(1)] = f"sha_{role}"
        assert sorted(shas.values()) == sorted(f"sha_{role}" for role in _FILE_ROLES), shas
        text = fill(lines, shas, graph.rsplit("/", 1)[1])
        for predicate, field in (("minLayer", "min"), ("maxLayer", "max")):
            text = re.sub(rf'(#{predicate}> )"-?\d+"', rf'\1"{{{field}}}"', text)
        for predicate, field in (("minHeight", "min_z"), ("maxHeight", "max_z")):
            text = re.sub(rf'(#{predicate}> )"[^"]*"\^\^<[^>]*>', rf'\1{{{field}}}', text)
        result[kind] = text
    return result


def _parts(out: Path, parts: int) -> list[Path]:
    if parts == 1:
        return [out]
    return [out.with_name(f"{out.stem}-{index}{out.suffix}") for index in range(parts)]


def write(out: Path, environments: int, maps: int, base: str, *, robots: int = 1000,
          parts: int = 1) -> tuple[list[Path], int]:
    """Write the synthetic N-Quads to ``out`` (or ``parts`` files beside it, environments
    dealt round); return the files and the number of quads."""
    with tempfile.TemporaryDirectory(prefix="roboearth-scale-data-") as scratch:
        graphs = demo_export(Path(scratch), base)
    parts_text = templates(graphs, base)
    resolution = 0.05  # the demo OctoMap's: heights of the layers below
    threshold = 0.5
    per_environment = max(1, maps // environments)
    robots = max(1, robots)
    plan = []  # per map index of an environment: kind, layers, their heights' literals
    for index in range(per_environment):
        kind = "localization" if index % 2 == 0 else "navigation"
        low = index // 2
        high = low if kind == "localization" else low + 12
        plan.append((kind, low, high, binding_text(double(low * resolution)),
                     binding_text(double((high + 1) * resolution))))
    started = datetime(2025, 1, 6, 8, 0, tzinfo=timezone.utc)
    files = _parts(out, parts)
    quads = 0
    with ExitStack() as stack:
        outputs = [stack.enter_context(path.open("w", encoding="utf-8")) for path in files]
        for number in range(robots):
            uid = f"fleet-{number:04d}"
            text = parts_text["robot"].format(robot=uid, robot_name=uid.replace("-", "_"),
                                              time=(started - timedelta(days=1, minutes=number)).isoformat(
                                                  timespec="milliseconds"))
            quads += text.count("\n")
            outputs[number % parts].write(text)
        for number in range(environments):
            uid = f"env-{number:06d}"
            environment_iri = f"{base}environments/{uid}"
            octomap_sha = hashlib.sha256(f"octomap of {uid}".encode()).hexdigest()
            octomap = hashlib.sha256(f"octomap\0{octomap_sha}".encode()).hexdigest()[:32]
            when = started + timedelta(minutes=number)
            chunk = [parts_text["environment"].format(
                uid=uid, octomap=octomap, octomap_sha=octomap_sha, label=f"Synthetic environment {number}",
                time=when.isoformat(timespec="milliseconds"))]
            for index, (kind, low, high, min_z, max_z) in enumerate(plan):
                map_id = generated_map_id(environment_iri, octomap_sha, kind, low, high, threshold)
                robot = f"fleet-{(number * per_environment + index // 2) % robots:04d}"
                shas = {f"sha_{role}": hashlib.sha256(f"{map_id}.{role}".encode()).hexdigest()
                        for role in _FILE_ROLES}
                chunk.append(parts_text[kind].format(
                    uid=uid, octomap=octomap, map=map_id, robot=robot, robot_name=robot.replace("-", "_"),
                    min=low, max=high, min_z=min_z, max_z=max_z,
                    time=(when + (index + 1) * _MAP_INTERVAL).isoformat(timespec="milliseconds"), **shas))
            text = "".join(chunk)
            quads += text.count("\n")
            outputs[number % parts].write(text)
    return files, quads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--environments", type=int, default=100_000)
    parser.add_argument("--maps", type=int, default=1_000_000)
    parser.add_argument("--robots", type=int, default=1000)
    parser.add_argument("--parts", type=int, default=1, help="Files to write (loaded in parallel).")
    parser.add_argument("--base-iri", default=Settings.load(environ={}).base_iri)
    arguments = parser.parse_args()
    started = time.monotonic()
    files, quads = write(arguments.out, arguments.environments, arguments.maps, arguments.base_iri,
                         robots=arguments.robots, parts=arguments.parts)
    print(f"wrote {quads} quads to {', '.join(map(str, files))} in {time.monotonic() - started:.1f} s")


if __name__ == "__main__":
    main()
