"""Mutation check: deliberate bugs, one at a time, in a copy of the tree; which tests catch each.

Run from the repository root (by hand, not by CI)::

    python benchmarks/mutants.py [--only NAME ...] [--list] [--timeout SECONDS]

For every mutant of :data:`MUTANTS` the working tree (uncommitted changes included,
without ``.git`` and caches) is copied to a temporary directory, the mutant's textual
edits are applied there (each edit's old text must occur exactly once, or the mutant is
reported ``stale``: the code it targets has moved and the list needs updating), and the
mutant's test files run with ``pytest -x`` against the copy (reading the real shared files,
``ROBOEARTH_REQUIRE_SHARED=1``). A mutant is *killed* when a test fails, *survives* when
all pass. The summary lists the survivors; the command exits 1 when any mutant survives
(except a known equivalent, whose ``harmless`` says why it cannot be caught) or is stale.

The list holds the three bugs issue 10 found passing the suite, the six the suite caught
before it, and others of the same families (caches, revisions, layers, atomic writes,
error paths). Add one whenever a bug slips through.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
IGNORED = shutil.ignore_patterns(".git", "__pycache__", "*.egg-info", ".pytest_cache", "screenshots",
                                 "build", "dist", ".venv", "roboearth-data")


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str
    edits: tuple[tuple[str, str], ...]   # (old text, new text), each old text unique in the file
    tests: tuple[str, ...]               # test files (or node ids) that must catch it
    harmless: str = ""                   # why surviving is expected, for a known equivalent mutant


MUTANTS: tuple[Mutant, ...] = (
    # -- the three bugs of issue 10 (they passed every test of the service, API and e2e files)
    Mutant("kept answers ignore the store's generation", "kb/service/requests.py",
           (("if cached is not None and cached[0] == self.kb.generation:", "if cached is not None:"),),
           ("tests/test_service.py", "tests/test_api.py")),
    Mutant("a new OctoMap revision never becomes current", "kb/service/environments.py",
           (("triples = [t for t in current if not (t[0] == environment and t[1] == RE.currentOctoMap)]\n"
             "        triples += [(environment, RE.octoMapRevision, revision), (environment, RE.currentOctoMap, revision)]",
             "triples = list(current) + [(environment, RE.octoMapRevision, revision)]"),),
           ("tests/test_service.py", "tests/test_api.py")),
    Mutant("the floor height left out of the laser's layer", "kb/service/requests.py",
           (("laser_layer = layer_index(floor + info.laser.height, resolution)",
             "laser_layer = layer_index(info.laser.height, resolution)"),),
           ("tests/test_service.py",)),
    # -- the six the suite caught before issue 10
    Mutant("off-by-one in the layer span", "kb/mapping/grid.py",
           (("last = math.ceil(max_z / resolution - LAYER_TOLERANCE) - 1",
             "last = math.ceil(max_z / resolution - LAYER_TOLERANCE)"),),
           ("tests/test_service.py", "tests/test_extract_cli.py", "tests/test_grid.py")),
    Mutant("image rows not flipped", "kb/mapping/grid.py",
           (("return np.ascontiguousarray(pixels[::-1])", "return np.ascontiguousarray(pixels)"),),
           ("tests/test_service.py", "tests/test_map_server.py")),
    Mutant("> for >= at the occupancy threshold", "kb/mapping/grid.py",
           (("(log_odds[leaf] >= occupied_log_odds) != occupied", "(log_odds[leaf] > occupied_log_odds) != occupied"),),
           ("tests/test_grid.py",)),
    Mutant("a joint's own transform dropped", "kb/robot/kinematics.py",
           (("pose = pose @ joint.origin @ motion(joint.axis, joint.type, positions.get(joint.name, 0.0))",
             "pose = pose @ motion(joint.axis, joint.type, positions.get(joint.name, 0.0))"),),
           ("tests/test_kinematics.py",)),
    Mutant("the reuse check skipped", "kb/service/requests.py",
           (("found = self.find_suitable(octomap_record.iri, planned.kind, planned.first_layer, planned.last_layer)",
             "found = []"),),
           ("tests/test_service.py",)),
    Mutant("a new lock per call", "kb/service/requests.py",
           (("return [self._map_locks[stripe] for stripe in stripes]", "return [threading.Lock() for _ in stripes]"),),
           ("tests/test_service.py", "tests/test_concurrency_http.py")),
    # -- more of the same families
    Mutant("the ground clearance ignored", "kb/service/requests.py",
           (("bottom = floor + info.bounding_box_min[2] + self.kb.settings.ground_clearance",
             "bottom = floor + info.bounding_box_min[2] + 0.05"),),
           ("tests/test_service.py",)),
    Mutant("the floor height left out of the band", "kb/service/requests.py",
           (("bottom = floor + info.bounding_box_min[2]", "bottom = info.bounding_box_min[2]"),
            ("top = floor + info.bounding_box_max[2]", "top = info.bounding_box_max[2]")),
           ("tests/test_service.py",)),
    Mutant("kept answers ignore the joint positions", "kb/service/requests.py",
           (("return (environment, robot, self.laser, tuple(sorted(self.joint_positions.items())))",
             "return (environment, robot, self.laser)"),),
           ("tests/test_service.py",)),
    Mutant("a store write that does not move the generation", "kb/store/oxigraph.py",
           (("            self._store.extend(quads)\n        finally:\n            self._wrote()",
             "            self._store.extend(quads)\n        finally:\n            pass"),),
           ("tests/test_store.py", "tests/test_service.py")),
    Mutant("graphs of one write committed one by one", "kb/store/oxigraph.py",
           (("        drops, blocks = [], []\n        for graph, triples in graphs.items():",
             "        if len(graphs) > 1:\n"
             "            for graph, triples in graphs.items():\n"
             "                self.replace_graphs({graph: triples})\n"
             "            return\n"
             "        drops, blocks = [], []\n        for graph, triples in graphs.items():"),),
           ("tests/test_crash_points.py",)),
    Mutant("a map's graph committed before its files", "kb/service/requests.py",
           (("        files = store_grid_files(self.kb, planned.map_id, grid)\n",
             "        self.kb.store.replace_graph(str(iri), map_header(self.kb, planned.map_id, planned.kind, facts[\"iri\"]))\n"
             "        files = store_grid_files(self.kb, planned.map_id, grid)\n"),),
           ("tests/test_crash_points.py",)),
    Mutant("an environment uid taken twice", "kb/service/environments.py",
           (("        if environment_exists(knowledge_base, uid):\n            raise Conflict",
             "        if False:\n            raise Conflict"),),
           ("tests/test_api.py", "tests/test_service.py")),
    Mutant("blob hashes not checked on read", "kb/blobs/base.py",
           (("if hasher.hexdigest() != self.digest:", "if False:"),),
           ("tests/test_blobs.py", "tests/test_error_paths.py")),
    Mutant("the map id ignores the threshold", "kb/service/maps.py",
           (("\"threshold\": repr(float(threshold))}", "\"threshold\": \"\"}"),),
           ("tests/test_service.py", "tests/test_api.py")),
    Mutant("suitable maps of any OctoMap revision", "queries/suitable-maps.rq",
           (("         prov:wasDerivedFrom ?octomap ;\n", "         prov:wasDerivedFrom ?anyRevision ;\n"),),
           ("tests/test_service.py",)),
    Mutant("the occupied pixel written as unknown", "kb/mapping/grid.py",
           (("pixels[cells == OCCUPIED] = OCCUPIED_PIXEL", "pixels[cells == OCCUPIED] = UNKNOWN_PIXEL"),),
           ("tests/test_service.py", "tests/test_extract_cli.py")),
    Mutant("the upload size limit off by one", "kb/service/environments.py",
           (("if len(data) > limit:", "if len(data) > limit + 1:"),),
           ("tests/test_api.py", "tests/test_error_paths.py")),
    Mutant("uploaded maps left out of map answers", "kb/service/requests.py",
           (("ATTACHED_KINDS = (\"occupancy\", \"semantic\")", "ATTACHED_KINDS = (\"semantic\",)"),),
           ("tests/test_service.py",)),
    Mutant("joint positions ignored (the registered shape used)", "kb/service/requests.py",
           (("if request.laser is None and not request.joint_positions:", "if request.laser is None:"),),
           ("tests/test_service.py",)),
    Mutant("an environment's floor height stored as 0", "kb/service/environments.py",
           (("(environment, RE.floorHeight, double(height)),", "(environment, RE.floorHeight, double(0.0)),"),),
           ("tests/test_service.py",)),
    Mutant("an environment without an OctoMap not refused", "kb/service/requests.py",
           (("if facts[\"octomap\"] is None:\n            raise Conflict(f\"environment {environment!r} has no OctoMap to make maps from",
             "if False:\n            raise Conflict(f\"environment {environment!r} has no OctoMap to make maps from"),),
           ("tests/test_service.py", "tests/test_error_paths.py")),
    Mutant("uploads may speak for the service's own IRIs", "kb/knowledge.py",
           (("kept = [triple for triple in triples if not str(triple[0]).startswith(base_iri)]", "kept = list(triples)"),),
           ("tests/test_api.py",)),
    Mutant("the public query check skipped", "kb/sparql/checks.py",
           (("    if isinstance(verdict, BadInput):\n        raise BadInput(verdict.message, code=verdict.code)",
             "    if False:\n        raise BadInput(verdict.message, code=verdict.code)"),),
           ("tests/test_sparql_protocol.py", "tests/test_api.py")),
    Mutant("inferred joint types dropped", "kb/robot/reasoning.py",
           (("(p == RDF.type and not str(o).startswith(SCHEMA_NAMESPACES)", "(False"),),
           ("tests/test_reasoning.py",)),
    Mutant("roboearth extract ignores --threshold", "server/cli.py",
           (("grid.localization_map(octree, height, threshold)", "grid.localization_map(octree, height)"),
            ("grid.navigation_map(octree, min_z, max_z, threshold)", "grid.navigation_map(octree, min_z, max_z)")),
           ("tests/test_extract_cli.py",)),
    Mutant("a query worker's death reported as a timeout", "kb/sparql/workers.py",
           (("raise RoboEarthError(f\"a query worker failed: {error}\", code=\"query_worker_failed\") from None",
             "raise QueryTimeout(f\"a query worker failed: {error}\") from None"),
            ("raise RoboEarthError(\"a query worker ended without answering; see the server log\",\n"
             "                                 code=\"query_worker_failed\")",
             "raise QueryTimeout(\"a query worker ended without answering; see the server log\")")),
           ("tests/test_error_paths.py",)),
    Mutant("a revoked token accepted", "kb/tokens.py",
           (("                if entry[\"revoked\"]:\n", "                if False:\n"),),
           ("tests/test_api.py",)),
)


def copy_tree(destination: Path) -> None:
    shutil.copytree(REPOSITORY, destination, ignore=IGNORED, symlinks=True)


def apply(mutant: Mutant, tree: Path) -> str | None:
    """Edit the copy; return why the mutant cannot be applied, or None."""
    path = tree / mutant.file
    text = path.read_text()
    for old, new in mutant.edits:
        found = text.count(old)
        if found != 1:
            return f"{old[:60]!r} occurs {found} times in {mutant.file}"
        text = text.replace(old, new)
    path.write_text(text)
    return None


def shared_data() -> Path:
    """The real files the tests read (``tests.conftest.shared_data_dir``): the copy lives
    elsewhere, so its tests are pointed at them, and required, never skipped."""
    return Path(os.environ.get("ROBOEARTH_SHARED_DATA", REPOSITORY.parent / "shared" / "data"))


def run_tests(mutant: Mutant, tree: Path, timeout: float) -> tuple[str, float, str]:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1",
           "ROBOEARTH_SHARED_DATA": str(shared_data()), "ROBOEARTH_REQUIRE_SHARED": "1"}
    env.pop("NUMBA_CACHE_DIR", None)
    started = time.monotonic()
    try:
        done = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                               *mutant.tests], cwd=tree, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return "killed (timeout)", time.monotonic() - started, ""
    elapsed = time.monotonic() - started
    lines = [line for line in done.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))]
    if done.returncode == 0:
        return "SURVIVED", elapsed, ""
    if done.returncode == 1:
        return "killed", elapsed, lines[0] if lines else ""
    return f"killed (pytest exit {done.returncode})", elapsed, (lines or done.stdout.splitlines()[-1:] or [""])[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", help="run the mutants whose name contains any of these")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per mutant's test run")
    arguments = parser.parse_args()
    chosen = list(MUTANTS)
    if arguments.only:
        chosen = [m for m in chosen if any(part in m.name for part in arguments.only)]
    if arguments.list:
        for mutant in chosen:
            print(f"{mutant.name}: {mutant.file}; {' '.join(mutant.tests)}")
        return 0
    if not shared_data().is_dir():
        parser.error(f"the shared data folder {shared_data()} is missing; set ROBOEARTH_SHARED_DATA")
    survivors, stale, outcomes = [], [], {}
    for number, mutant in enumerate(chosen, 1):
        with tempfile.TemporaryDirectory(prefix="roboearth-mutant-") as folder:
            tree = Path(folder) / "tree"
            copy_tree(tree)
            problem = apply(mutant, tree)
            if problem is not None:
                stale.append(mutant.name)
                print(f"[{number}/{len(chosen)}] STALE     {mutant.name}: {problem}", flush=True)
                continue
            outcome, elapsed, first_failure = run_tests(mutant, tree, arguments.timeout)
        if outcome == "SURVIVED" and mutant.harmless:
            outcome = "harmless"
        elif outcome == "SURVIVED":
            survivors.append(mutant.name)
        outcomes[mutant.name] = outcome
        print(f"[{number}/{len(chosen)}] {outcome:<9} {mutant.name} ({elapsed:.0f} s) {first_failure}", flush=True)
    equivalent = [m for m in chosen if outcomes.get(m.name) == "harmless"]
    print(f"\n{len(chosen)} mutants: {len(chosen) - len(survivors) - len(stale) - len(equivalent)} killed, "
          f"{len(survivors)} survived, {len(equivalent)} survived as known equivalents, {len(stale)} stale")
    for name in survivors:
        print(f"  survived: {name}")
    for mutant in equivalent:
        print(f"  survived, harmless: {mutant.name} ({mutant.harmless})")
    for name in stale:
        print(f"  stale: {name}")
    return 1 if survivors or stale else 0


if __name__ == "__main__":
    sys.exit(main())
