"""A synthetic knowledge base of many environments and maps, as N-Quads for ``oxigraph load``.

Run from the repository root::

    python benchmarks/scale_data.py OUT.nq [--environments 100000] [--maps 1000000]

The graphs are copies of what the service itself stores for its demo environment (made
here with the project's own code on an embedded store and exported): each environment's
graph and its OctoMap revision's graph, whole; then ``--maps`` map graphs spread evenly
over the environments, half localization and half navigation, each over its own voxel
layers, with the triples the map lookups and listings read (kind, layers, heights,
threshold, the OctoMap and robot derived from, environment, robots served, time). Uids
are ``env-NNNNNN`` and map ids ``sNNNNNNNNNN`` (not hashes: the content they name does not
exist). Layers repeat across environments, as they do when robots of a few shapes visit
many buildings.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.service.demo import DEMO_ENVIRONMENT, DEMO_ROBOT, seed_demo  # noqa: E402
from kb.service.requests import MapRequest, map_service  # noqa: E402
from kb.settings import Settings  # noqa: E402
from kb.transfer import export_knowledge  # noqa: E402

#: Predicates of a map graph the synthetic maps keep.
_KEPT = ("#mapKind>", "#minLayer>", "#maxLayer>", "#minHeight>", "#maxHeight>", "#occupancyThreshold>",
         "#wasDerivedFrom>", "#forEnvironment>", "#servedRobot>", "#generatedAtTime>", "#resolution>",
         "22-rdf-syntax-ns#type>")


def demo_export(folder: Path) -> dict[str, list[str]]:
    """The demo environment, robot and both maps, stored by the service and exported;
    N-Quads lines by graph."""
    knowledge_base = KnowledgeBase(Settings.load({"data": str(folder / "data")}, environ={}))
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


def templates(graphs: dict[str, list[str]]) -> dict[str, str]:
    """Templates (``{env}``, ``{octomap}``, ``{map}``, ``{min}``, ``{max}`` to fill) of an
    environment with its OctoMap, a localization and a navigation map."""
    environment = next(g for g in graphs if "/environments/" in g)
    kinds = {}
    for graph, lines in graphs.items():
        if "/maps/" in graph:
            kind = next(re.search(r'#mapKind> "(\w+)"', line).group(1) for line in lines if "#mapKind>" in line)
            kinds[kind] = graph
    octomap = kinds["octomap"]
    env_uid = environment.rsplit("/", 1)[1]

    def fill(lines: list[str]) -> str:
        text = "\n".join(lines) + "\n"
        text = text.replace("{", "{{").replace("}", "}}")
        text = text.replace(octomap, "{octomap}").replace(environment, "{env}")
        return text.replace(f'"{env_uid}"', '"{uid}"')

    result = {"environment": fill(graphs[environment] + graphs[octomap])}
    for kind in ("localization", "navigation"):
        lines = [line for line in graphs[kinds[kind]] if any(key in line for key in _KEPT)]
        text = fill(lines).replace(kinds[kind], "{map}")
        text = re.sub(r'(#minLayer> )"-?\d+"', r'\1"{min}"', text)
        result[kind] = re.sub(r'(#maxLayer> )"-?\d+"', r'\1"{max}"', text)
    return result


def write(out: Path, environments: int, maps: int, base: str) -> int:
    """Write the synthetic N-Quads to ``out``; return the number of lines."""
    with tempfile.TemporaryDirectory(prefix="roboearth-scale-data-") as scratch:
        parts = templates(demo_export(Path(scratch)))
    per_environment = max(1, maps // environments)
    lines = 0
    with out.open("w", encoding="utf-8") as output:
        for number in range(environments):
            uid = f"env-{number:06d}"
            names = {"env": f"{base}environments/{uid}", "octomap": f"{base}maps/o{number:010d}", "uid": uid}
            chunk = [parts["environment"].format(**names)]
            for index in range(per_environment):
                kind = "localization" if index % 2 == 0 else "navigation"
                low = index // 2
                high = low if kind == "localization" else low + 12
                chunk.append(parts[kind].format(**names, map=f"{base}maps/s{number:06d}{index:04d}",
                                                min=low, max=high))
            text = "".join(chunk)
            lines += text.count("\n")
            output.write(text)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--environments", type=int, default=100_000)
    parser.add_argument("--maps", type=int, default=1_000_000)
    parser.add_argument("--base-iri", default=Settings.load(environ={}).base_iri)
    arguments = parser.parse_args()
    started = time.monotonic()
    lines = write(arguments.out, arguments.environments, arguments.maps, arguments.base_iri)
    print(f"wrote {lines} quads to {arguments.out} in {time.monotonic() - started:.1f} s")


if __name__ == "__main__":
    main()
