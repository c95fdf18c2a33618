"""Robot description figures (median of 5 runs each). Run by hand, not by CI:

    python benchmarks/robots.py [SHARED_DATA_DIR] [--quick]

(``--quick`` runs owlrl once instead of five times: it takes ~16 s per run.)

- registering the PR2 from KnowRob's PR2.owl in an on-disk store (parse, normalise,
  closure, laser pose, bounding box, store): must stay under 1 s;
- the OWL 2 RL closure of the same input with owlrl and with reasonable (the chosen one);
- urdf2srdl on pr2.urdf.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kb.knowledge import KnowledgeBase  # noqa: E402
from kb.robot.reasoning import closure  # noqa: E402
from kb.robot.description import read_robot_description  # noqa: E402
from kb.service.robots import register_robot  # noqa: E402
from kb.settings import Settings  # noqa: E402
from kb.robot.urdf import urdf_to_srdl  # noqa: E402

RUNS = 5


def median_seconds(function, runs: int = RUNS) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    arguments = [a for a in sys.argv[1:] if not a.startswith("--")]
    shared = Path(arguments[0] if arguments else
                  os.environ.get("ROBOEARTH_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    pr2_owl = (shared / "srdl/knowrob_indigo/PR2.owl").read_bytes()
    pr2_urdf = shared / "urdf/pr2.urdf"

    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = KnowledgeBase(Settings.load({"data": folder}, environ={}))
        counter = iter(range(1000))
        register = median_seconds(lambda: register_robot(knowledge_base, f"pr2-{next(counter)}",
                                                         pr2_owl, "PR2.owl"))
        triples = sum(1 for _ in knowledge_base.store.query(
            "SELECT * WHERE { GRAPH <" + knowledge_base.iri("robots", "pr2-0") + "/inferred> { ?s ?p ?o } }"))
        knowledge_base.close()
    print(f"register PR2.owl (on-disk store): {register * 1000:8.1f} ms median of {RUNS} "
          f"(limit 1000 ms; {triples} inferred triples stored)")

    srdl = read_robot_description(pr2_owl, "PR2.owl").srdl
    fast = median_seconds(lambda: closure(srdl, reasoner="reasonable"))
    slow = median_seconds(lambda: closure(srdl, reasoner="owlrl"), runs=1 if "--quick" in sys.argv else RUNS)
    print(f"OWL 2 RL closure of PR2.owl + ontologies/srdl.ttl ({len(srdl)} triples):")
    print(f"  owlrl      {slow * 1000:8.1f} ms")
    print(f"  reasonable {fast * 1000:8.1f} ms  (chosen; {slow / fast:.0f}x faster)")

    data = pr2_urdf.read_bytes()
    convert = median_seconds(lambda: urdf_to_srdl(data, source=pr2_urdf))
    print(f"urdf2srdl pr2.urdf: {convert * 1000:8.1f} ms median of {RUNS}")


if __name__ == "__main__":
    main()
