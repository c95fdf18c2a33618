"""Robot description figures (median of 5 runs each). Run by hand, not by CI:

    python benchmarks/robots.py [SHARED_DATA_DIR] [--quick]

(``--quick`` runs owlrl once instead of five times: it takes ~16 s per run.)

- registering the PR2 from KnowRob's PR2.owl in an on-disk store (parse, normalise,
  closure, laser pose, bounding box, store): must stay under 1 s;
- the OWL 2 RL closure of the same input with owlrl and with reasonable (the chosen one);
- urdf2srdl on pr2.urdf;
- expanding a xacro package whose mast is a Collada mesh (the tests' own robot, three
  included macro files), and registering it as a package ZIP; the same for TurtleBot3's
  waffle_pi package (STL meshes of 0.3 to 3 MB, and a Collada camera);
- the PR2 package ZIP upload (pr2.urdf with its 22 STL meshes) over the Flask app: goal
  under 2 s; against registering the bare pr2.urdf, whose meshes are not read;
- reading PR2's meshes with trimesh against a plain numpy binary-STL reader.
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
from kb.robot.meshes import read_mesh_vertices  # noqa: E402
from kb.robot.xacro_expansion import expand_xacro  # noqa: E402
from tests.package_fixtures import folder_files, pr2_package_zip, write_mast_robot, zip_of  # noqa: E402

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

    packages(shared)


def packages(shared: Path) -> None:
    """xacro with Collada meshes, and the PR2 package ZIP upload."""
    import numpy as np

    from server.app import create_app
    from tests.service_client import multipart

    with tempfile.TemporaryDirectory() as folder:
        package = write_mast_robot(Path(folder))
        top = package / "urdf" / "robot.urdf.xacro"
        expand = median_seconds(lambda: expand_xacro(top, packages={package.name: package}, confine=[package]))
        mast_zip = zip_of(folder_files(package, package.name))
        turtlebot = shared / "xacro/turtlebot3_description"
        waffle_zip = zip_of(folder_files(turtlebot, "turtlebot3_description"))
        knowledge_base = KnowledgeBase(Settings.load({"data": folder + "/data"}, environ={}))
        counter = iter(range(1000))
        mast = median_seconds(lambda: register_robot(
            knowledge_base, f"mast-{next(counter)}", mast_zip, "mast.zip",
            top_file=f"{package.name}/urdf/robot.urdf.xacro"))
        waffle = median_seconds(lambda: register_robot(
            knowledge_base, f"waffle-{next(counter)}", waffle_zip, "t3.zip",
            top_file="turtlebot3_description/urdf/turtlebot3_waffle_pi.urdf.xacro"))
        print(f"expand the mast xacro (3 included macro files):     {expand * 1000:8.1f} ms median of {RUNS}")
        print(f"register the mast package ZIP (xacro + Collada):    {mast * 1000:8.1f} ms median of {RUNS}")
        print(f"register TurtleBot3 waffle_pi ZIP ({len(waffle_zip) / 1e6:.1f} MB, STL + Collada): "
              f"{waffle * 1000:8.1f} ms median of {RUNS}")

        pr2_zip = pr2_package_zip(lambda relative: shared / relative)
        bare = (shared / "urdf/pr2.urdf").read_bytes()
        token = knowledge_base.tokens.create("bench")
        client = create_app({"KNOWLEDGE_BASE": knowledge_base, "TESTING": True}).test_client()

        def upload(archive: bytes, name: str, top: str | None) -> None:
            fields = {"uid": f"pr2-{next(counter)}", **({"file": top} if top else {})}
            body, content_type = multipart(fields, {"description": (name, archive)})
            response = client.post("/api/robots", data=body, content_type=content_type,
                                   headers={"Authorization": f"Bearer {token}"})
            assert response.status_code == 201, response.get_json()

        zipped = median_seconds(lambda: upload(pr2_zip, "pr2.zip", "pr2_description/urdf/pr2.urdf"))
        plain = median_seconds(lambda: upload(bare, "pr2.urdf", None))
        knowledge_base.close()
    print(f"POST /api/robots PR2 package ZIP ({len(pr2_zip) / 1e6:.2f} MB, 22 STL meshes): "
          f"{zipped * 1000:8.1f} ms median of {RUNS} (goal 2000 ms)")
    print(f"POST /api/robots bare pr2.urdf (meshes not read):   {plain * 1000:8.1f} ms "
          f"(the ZIP costs {zipped / plain:.2f}x)")

    meshes = sorted((shared / "urdf/pr2_moveit/urdf/meshes").rglob("*.stl"))
    by_trimesh = median_seconds(lambda: [read_mesh_vertices(path) for path in meshes])
    record = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])

    def plain_stl() -> None:
        for path in meshes:
            data = path.read_bytes()
            count = int(np.frombuffer(data, "<u4", 1, 80)[0])
            np.frombuffer(data, record, count, 84)["vertices"].reshape(-1, 3).astype(float)

    by_numpy = median_seconds(plain_stl)
    print(f"read PR2's {len(meshes)} STL meshes: trimesh {by_trimesh * 1000:.1f} ms, plain numpy "
          f"{by_numpy * 1000:.1f} ms ({by_trimesh / by_numpy:.0f}x; chosen: trimesh, for Collada, OBJ, PLY "
          "and ASCII STL with one reader)")


if __name__ == "__main__":
    main()
