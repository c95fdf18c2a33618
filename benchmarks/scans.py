"""Scan insertion against octomap's own, and the 3D view's voxel route on fr_campus.bt.

Run by hand (not by CI), from the repository:

    python benchmarks/scans.py [--data ../shared/data] [--repeat 3] [--scans 12] [--resolution 0.1]

It prints, as medians of ``--repeat`` runs in this one process:

- ``pyoctomap``: ``OcTree.insertPointCloud`` (octomap's C++) of a scan set made of
  ``--scans`` copies of ``scans/scan.dat.bz2`` (88,206 points each) seen from different
  sensor poses: at least 1 million points with the default 12;
- ``ours``: :func:`kb.mapping.scans.insert_scans` of the same points and origins, after
  one warm-up run (numba kernels compiled or loaded from the cache);
- their ratio (the issue's goal: at most 0.5), and whether both trees have the same leaves;
- for fr_campus.bt: the voxel route's body (gzipped) at the page's two budgets, its
  size and the time to make it (decoding the file, the cut, encoding, gzip), through
  the application, cold (first request for the map) and cached; then, in process, the
  parts of the cold request: decoding, the cut, encoding and gzip at level 1 (the
  route's) against level 6 (gzip's default), with the sizes.
"""

from __future__ import annotations

import argparse
import bz2
import gzip
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.mapping.scans import Scan, insert_scans, quaternion_from_euler  # noqa: E402


def median_seconds(action, repeat: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeat):
        started = time.perf_counter()
        result = action()
        times.append(time.perf_counter() - started)
    return statistics.median(times), result


def scan_set(data: Path, count: int) -> list[Scan]:
    """``count`` copies of scan.dat (sensor frame) with different sensor poses."""
    points = np.loadtxt(bz2.open(data / "scans" / "scan.dat.bz2", "rt"), dtype=np.float32)
    scans = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        pose = (3.0 * np.cos(angle), 3.0 * np.sin(angle), 0.1 * i, 0.0, 0.0, angle)
        scans.append(Scan(points, pose[:3], quaternion_from_euler(*pose[3:])))
    return scans


def pyoctomap_insert(scans, resolution: float):
    """octomap's insertPointCloud of each scan's map-frame points (as octomap's
    Pose6D moves them: tests/test_scans.py checks that against pyoctomap) and origin."""
    import pyoctomap

    tree = pyoctomap.OcTree(resolution)
    for points, origin in [scan.in_map_frame() for scan in scans]:
        tree.insertPointCloud(points.astype(np.float64), origin.astype(np.float64))
    return tree


def ours_insert(scans, resolution: float):
    return insert_scans(scans, resolution).octomap


def same_leaves(ours, tree) -> bool:
    from tests.octomap_reference import tree_leaves

    reference = tree_leaves(tree).sorted()
    order = np.lexsort((ours.origin[:, 2], ours.origin[:, 1], ours.origin[:, 0]))
    return (ours.leaf_count == reference.size.shape[0]
            and np.array_equal(ours.origin[order], reference.corner)
            and np.array_equal(ours.size[order], reference.size)
            and np.array_equal(ours.log_odds[order], reference.log_odds))


def voxel_route(data: Path) -> None:
    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings
    from server.app import create_app

    campus = (data / "octomaps" / "fr_campus.bt").read_bytes()
    with tempfile.TemporaryDirectory() as folder:
        knowledge_base = KnowledgeBase(Settings.load({"data": folder}, environ={}))
        app = create_app({"KNOWLEDGE_BASE": knowledge_base})
        client = app.test_client()
        token = knowledge_base.tokens.create("bench")
        response = client.post("/api/environments", headers={"Authorization": f"Bearer {token}"},
                               data={"uid": "campus", "octomap": (io.BytesIO(campus), "fr_campus.bt")},
                               content_type="multipart/form-data")
        assert response.status_code == 201, response.data
        octomap_id = response.get_json()["octomap"]["id"]
        for budget in (30_000, 400_000):
            path = f"/api/maps/{octomap_id}/voxels?max_boxes={budget}"
            started = time.perf_counter()
            cold = client.get(path, headers={"Accept-Encoding": "gzip"})
            cold_time = time.perf_counter() - started
            cached, _ = median_seconds(lambda: client.get(path, headers={"Accept-Encoding": "gzip"}), 5)
            assert cold.status_code == 200
            print(f"fr_campus.bt voxels, max_boxes={budget:>7}: depth {cold.headers['X-Voxel-Depth']}, "
                  f"{len(cold.data) / 1e6:.2f} MB gzipped, first request {cold_time * 1000:.0f} ms, "
                  f"cached {cached * 1000:.1f} ms")
        knowledge_base.close()
    voxel_parts(campus)


def voxel_parts(campus: bytes) -> None:
    """Where a cold voxel request's time goes (median of 3 each)."""
    from kb.mapping.octomap import read_octomap
    from kb.mapping.voxels import encode_voxels, voxel_cut

    decode, octomap = median_seconds(lambda: read_octomap(campus), 3)
    print(f"fr_campus.bt parts: decode {decode * 1000:.0f} ms ({octomap.leaf_count:,} leaves)")
    for budget in (30_000, 400_000):
        cut_time, cut = median_seconds(lambda: voxel_cut(octomap, budget), 3)
        encode, body = median_seconds(lambda: encode_voxels(cut), 3)
        fast, small = median_seconds(lambda: gzip.compress(body, compresslevel=1, mtime=0), 3)
        slow, smaller = median_seconds(lambda: gzip.compress(body, compresslevel=6, mtime=0), 3)
        print(f"  max_boxes={budget:>7}: cut {cut_time * 1000:.0f} ms, encode {encode * 1000:.0f} ms, "
              f"gzip -1 {fast * 1000:.0f} ms ({len(small) / 1e6:.2f} MB), "
              f"gzip -6 {slow * 1000:.0f} ms ({len(smaller) / 1e6:.2f} MB), "
              f"gzip -1 / -6 time {fast / slow:.2f}, size {len(small) / len(smaller):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=REPOSITORY.parent / "shared" / "data")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scans", type=int, default=12)
    parser.add_argument("--resolution", type=float, default=0.1)
    args = parser.parse_args()

    scans = scan_set(args.data, args.scans)
    points = sum(scan.point_count for scan in scans)
    ours_insert(scans[:1], args.resolution)  # warm-up: kernels compiled or loaded
    theirs, tree = median_seconds(lambda: pyoctomap_insert(scans, args.resolution), args.repeat)
    mine, ours = median_seconds(lambda: ours_insert(scans, args.resolution), args.repeat)
    print(f"{args.scans} scans, {points:,} points at {args.resolution} m "
          f"(median of {args.repeat}):")
    print(f"  pyoctomap insertPointCloud  {theirs:7.2f} s")
    print(f"  ours (insert_scans)         {mine:7.2f} s")
    print(f"  ratio ours / octomap        {mine / theirs:7.2f}   (goal <= 0.5)")
    print(f"  same leaves: {same_leaves(ours, tree)} ({ours.leaf_count:,} leaves)")
    voxel_route(args.data)


if __name__ == "__main__":
    main()
