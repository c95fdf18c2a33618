"""``roboearth extract``: files written, what it prints, how it fails."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from server.cli import main
from tests.conftest import REPOSITORY, shared_file
from tests.octomap_reference import assert_same_map, map_server_cells, octomap_leaves, reference_map


def run(*args: str):
    return CliRunner().invoke(main, ["extract", *args])


def counts(cells: np.ndarray) -> str:
    return (f"occupied {int((cells == 100).sum())}, free {int((cells == 0).sum())}, "
            f"unknown {int((cells == -1).sum())}")


def test_localization_map_files_and_summary(tmp_path):
    octomap = shared_file("octomaps/geb079.bt")
    result = run(str(octomap), "--height", "0.3", "-o", str(tmp_path / "geb"))
    assert result.exit_code == 0, result.output
    expected = reference_map(octomap_leaves(octomap), 3, 3)  # 0.3 m / 0.08 m = 3.75: layer 3
    rows, cols = expected[0].shape
    assert f"{cols} x {rows} cells" in result.output
    assert counts(expected[0]) in result.output
    assert str(tmp_path / "geb.pgm") in result.output
    meta = (tmp_path / "geb.yaml").read_bytes()
    assert yaml.safe_load(meta)["image"] == "geb.pgm"
    assert_same_map(map_server_cells(meta, (tmp_path / "geb.pgm").read_bytes()), expected)


def test_navigation_map_as_png_with_threshold(tmp_path):
    octomap = shared_file("octomaps/velma_map.ot")
    result = run(str(octomap), "--min-z", "0.05", "--max-z", "1.5", "--format", "png",
                 "--threshold", "0.1", "-o", str(tmp_path / "velma"))
    assert result.exit_code == 0, result.output
    # [0.05, 1.5) at 0.04 m: layers floor(1.25) = 1 through ceil(37.5) - 1 = 37. The
    # file's leaves are at p = 0.119 or 0.971: at 0.1 the free ones count as occupied too.
    expected = reference_map(octomap_leaves(octomap), 1, 37, threshold=0.1)
    assert (expected[0] != reference_map(octomap_leaves(octomap), 1, 37)[0]).any()
    assert_same_map(map_server_cells((tmp_path / "velma.yaml").read_bytes(),
                                     (tmp_path / "velma.png").read_bytes()), expected)


def test_both_maps_default_names_in_the_current_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    octomap = shared_file("octomaps/wkentaro_test.bt")
    result = run(str(octomap), "--height", "0.0", "--min-z", "-0.5", "--max-z", "0.5")
    assert result.exit_code == 0, result.output
    assert sorted(path.name for path in tmp_path.iterdir()) == [
        "wkentaro_test-localization.pgm", "wkentaro_test-localization.yaml",
        "wkentaro_test-navigation.pgm", "wkentaro_test-navigation.yaml"]
    assert result.output.count("wrote ") == 2


def test_threshold_defaults_to_the_setting(tmp_path, monkeypatch):
    octomap = shared_file("octomaps/velma_map.ot")
    monkeypatch.setenv("ROBOEARTH_OCCUPANCY_THRESHOLD", "0.98")
    result = run(str(octomap), "--height", "0.3", "-o", str(tmp_path / "m"))
    assert result.exit_code == 0, result.output
    cells, _ = reference_map(octomap_leaves(octomap), 7, 7, threshold=0.98)  # 0.3 m / 0.04 m = 7.5
    assert counts(cells) in result.output
    assert counts(cells) != counts(reference_map(octomap_leaves(octomap), 7, 7)[0])  # no leaf is at 0.98


@pytest.mark.parametrize(("args", "message"), [
    (["--height", "nan"], "height must be a finite number"),
    (["--min-z", "1.0", "--max-z", "0.5"], "min_z must be below max_z"),
    (["--height", "0.3", "--threshold", "1.5"], "threshold must be strictly between 0 and 1"),
])
def test_bad_values_fail_with_one_line(tmp_path, args, message):
    octomap = shared_file("octomaps/wkentaro_test.bt")
    result = run(str(octomap), *args, "-o", str(tmp_path / "x"))
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [f"Error: {result.output.strip()[7:]}"]
    assert message in result.output
    assert not list(tmp_path.iterdir())


def test_a_file_that_is_not_an_octomap(tmp_path):
    bogus = tmp_path / "map.bt"
    bogus.write_bytes(b"# Octomap OcTree binary file\nid OcTree\nsize 10\nres 0.1\ndata\n\x02")
    result = run(str(bogus), "--height", "0.3", "-o", str(tmp_path / "x"))
    assert result.exit_code == 1
    assert "truncated" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("args", [[], ["--min-z", "0.1"], ["--max-z", "0.1"]])
def test_usage_errors(args):
    result = run(str(shared_file("octomaps/wkentaro_test.bt")), *args)
    assert result.exit_code == 2
    assert "--height" in result.output or "--min-z" in result.output


def test_real_process(tmp_path):
    """The installed console script when there is one, else the module, as a subprocess."""
    script = Path(sys.executable).with_name("roboearth")
    command = [str(script)] if script.exists() else [
        sys.executable, "-c", "from server.cli import main; main()"]
    env = {**os.environ, "PYTHONPATH": str(REPOSITORY)}
    octomap = shared_file("octomaps/geb079.bt")
    done = subprocess.run([*command, "extract", str(octomap), "--height", "0.3",
                           "--min-z", "0.05", "--max-z", "1.5", "-o", str(tmp_path / "geb")],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("wrote ") == 2
    assert (tmp_path / "geb-navigation.pgm").exists()
    failed = subprocess.run([*command, "extract", str(octomap), "--height", "inf"],
                            capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert failed.returncode == 1
    assert failed.stderr.strip() == "Error: height must be a finite number of metres, got inf"
