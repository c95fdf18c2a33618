"""How long `roboearth validate` takes on KnowRob's PR2.owl, and where the time goes.

Run by hand from the repository: ``python benchmarks/validate.py [SRDL_FILE]`` (default
``../shared/data/srdl/knowrob_indigo/PR2.owl``). Prints medians of 5 runs: the whole
command in a fresh process (interpreter start and imports included; the issue's budget
is 2 s), validate_description() in a warm process, and its phases; then the OWL 2 RL
closure by `reasonable` (what the validator uses) against owlrl (the reference, once).
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.robot import validate  # noqa: E402
from kb.robot.reasoning import closure, srdl_axioms  # noqa: E402
from kb.robot.srdl import model_from_srdl, parse_srdl  # noqa: E402
from kb.store import OxigraphStore  # noqa: E402

RUNS = 5


def median_seconds(action, runs: int = RUNS) -> float:
    """Median wall-clock time of ``action``."""
    return statistics.median(_timed(action) for _ in range(runs))


def median_cpu_seconds(action, runs: int = RUNS) -> float:
    """Median CPU time (user + system, this process and its children) of ``action``.

    On a busy machine wall-clock times measure the neighbours; CPU time measures us.
    """
    def cpu() -> float:
        own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime

    times = []
    for _ in range(runs):
        start = cpu()
        action()
        times.append(cpu() - start)
    return statistics.median(times)


def _timed(action) -> float:
    start = time.perf_counter()
    action()
    return time.perf_counter() - start


def main() -> None:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else \
        REPOSITORY.parent / "shared" / "data" / "srdl" / "knowrob_indigo" / "PR2.owl"
    data = path.read_bytes()
    command = [sys.executable, "-c", "from server.cli import main; main()", "validate", str(path)]
    run_command = lambda: subprocess.run(command, cwd=REPOSITORY, capture_output=True)  # noqa: E731
    print(f"{path.name}: {len(data)} bytes; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("                                        wall     CPU")
    print(f"  roboearth validate (fresh process)   {median_seconds(run_command):6.3f} s "
          f"{median_cpu_seconds(run_command):6.3f} s   (budget 2 s)")
    validate.validate_description(data, path.name)  # warm: shapes and axioms parsed once
    warm = lambda: validate.validate_description(data)  # noqa: E731
    print(f"  validate_description (warm)          {median_seconds(warm):6.3f} s {median_cpu_seconds(warm):6.3f} s")

    triples, _ = parse_srdl(data, "xml", base_iri="http://knowrob.org/kb/PR2.owl", max_bytes=len(data) + 1)
    store = OxigraphStore(None)
    store.add_to_graph(validate._DESCRIPTION, triples)
    store.add_to_graph(validate._AXIOMS, list(srdl_axioms()) + list(validate.validation_axioms()))
    structure = validate._structure(store)
    phases = {
        "parse (safe RDF/XML, pyoxigraph)": lambda: parse_srdl(data, "xml", base_iri="http://x/",
                                                              max_bytes=len(data) + 1),
        "SHACL (pyshacl)": lambda: validate._shacl(triples),
        "joint tree (SPARQL + walk)": lambda: validate._structure(store),
        "rigid transforms (SPARQL + numpy)": lambda: validate._rigid_transforms(store),
        "relativeTo chains (SPARQL)": lambda: validate._relative_to(store),
        "robot model + kinematics": lambda: validate._kinematics(model_from_srdl(triples)),
        "reasoning (reasonable + SPARQL)": lambda: validate._reasoning(store, triples, structure.robots),
    }
    for label, action in phases.items():
        print(f"    {label:36s} {median_seconds(action):6.3f} s")

    relevant = [t for t in triples if t[1] in validate._axiom_predicates()
                or str(t[1]).startswith(validate._SCHEMA_NAMESPACES)]
    axioms = relevant + list(validate.validation_axioms())
    print(f"  OWL 2 RL closure of {len(relevant)} relevant triples + validation axioms:")
    print(f"    reasonable                           {median_seconds(lambda: closure(axioms)):6.3f} s")
    print(f"    owlrl (once)                         {median_seconds(lambda: closure(axioms, reasoner='owlrl'), 1):6.3f} s")


if __name__ == "__main__":
    main()
