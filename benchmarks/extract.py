"""Speed and memory of OctoMap decoding and map extraction, against octomap's own reader.

Run by hand (not by CI), from the repository:

    python benchmarks/extract.py [--data ../shared/data/octomaps] [--repeat 5]

For each file it prints, as medians of ``--repeat`` runs in this one process:

- ``octomap readBinary``: pyoctomap's ``OcTree.readBinary`` of the file (octomap's C++
  reader, building its tree; nothing else);
- ``ours``: reading the bytes, decoding them, the localization map at 0.30 m, the
  navigation map over [0.05, 1.5) m, and writing both as PGM + YAML;
- their ratio (the issue asks for at most 0.5 on fr_campus.bt), and the peak of
  Python-traced memory (numpy arrays) during one ``ours`` run;
- the wall time of the whole ``roboearth extract`` process for the same two maps, after
  one cold run that compiles the kernels into an empty numba cache of its own
  (``NUMBA_CACHE_DIR``; printed too), and the peak RSS of those processes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from kb.mapping.grid import localization_map, navigation_map, to_pgm, to_yaml  # noqa: E402
from kb.mapping.octomap import read_octomap  # noqa: E402

FILES = ["geb079.bt", "fr_078_tidyup.bt", "fr_campus.bt"]
HEIGHT, MIN_Z, MAX_Z = 0.30, 0.05, 1.5


def median_seconds(action, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        action()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def octomap_read_binary(path: Path) -> None:
    import pyoctomap

    tree = pyoctomap.OcTree(0.1)
    if not tree.readBinary(str(path)):
        raise RuntimeError(f"octomap cannot read {path}")


def ours(path: Path, out: Path) -> None:
    octomap = read_octomap(path.read_bytes())
    for name, grid in (("localization", localization_map(octomap, HEIGHT)),
                       ("navigation", navigation_map(octomap, MIN_Z, MAX_Z))):
        (out / f"{name}.pgm").write_bytes(to_pgm(grid))
        (out / f"{name}.yaml").write_bytes(to_yaml(grid, f"{name}.pgm"))


def extract_command(numba_cache: Path) -> tuple[list[str], dict]:
    script = Path(sys.executable).with_name("roboearth")
    # A numba cache of this run's own, empty at first: the cold run really compiles.
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY), "NUMBA_CACHE_DIR": str(numba_cache)}
    if script.exists():
        return [str(script)], env
    return [sys.executable, "-c", "from server.cli import main; main()"], env


def extract_process(path: Path, out: Path) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of one ``roboearth extract`` process."""
    command, env = extract_command(out / "numba-cache")
    started = time.perf_counter()
    child = subprocess.Popen([*command, "extract", str(path), "--height", str(HEIGHT), "--min-z",
                              str(MIN_Z), "--max-z", str(MAX_Z), "-o", str(out / "cli")],
                             env=env, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    elapsed = time.perf_counter() - started
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise RuntimeError(f"roboearth extract {path} failed")
    return elapsed, usage.ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPOSITORY.parent / "shared" / "data" / "octomaps")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    print(f"median of {args.repeat}; maps: localization at {HEIGHT} m, navigation over "
          f"[{MIN_Z}, {MAX_Z}) m, both written as PGM + YAML")
    header = (f"{'file':<18}{'MB':>6}{'octomap readBinary':>20}{'ours':>9}{'ratio':>7}"
              f"{'ours peak MB':>14}{'process cold':>14}{'process':>9}{'process RSS MB':>15}")
    print(header)
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        # Processes first, while this one is small: a child's peak RSS counts the parent's
        # pages it inherits before exec.
        processes = {}
        for name in FILES:
            path = args.data / name
            cold, _ = extract_process(path, out)
            runs = [extract_process(path, out) for _ in range(args.repeat)]
            processes[name] = (cold, statistics.median(t for t, _ in runs), max(m for _, m in runs))
        for name in FILES:
            path = args.data / name
            ours(path, out)  # compile or load the kernels once, outside the clock
            reference = median_seconds(lambda: octomap_read_binary(path), args.repeat)
            mine = median_seconds(lambda: ours(path, out), args.repeat)
            tracemalloc.start()
            ours(path, out)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            cold, warm, rss = processes[name]
            print(f"{name:<18}{path.stat().st_size / 1e6:>6.1f}{reference:>19.3f}s{mine:>8.3f}s"
                  f"{mine / reference:>7.2f}{peak / 1e6:>14.1f}{cold:>13.2f}s{warm:>8.2f}s"
                  f"{rss:>13.0f}")
    print("ours = read + decode + localization + navigation map + write PGM/YAML, in process;")
    print("ours peak = Python-traced (numpy) memory of one such run; process = the whole")
    print("roboearth extract command for both maps, after the cold run that compiled the")
    print("kernels into an empty numba cache (only the first file's cold run compiles).")


if __name__ == "__main__":
    main()
