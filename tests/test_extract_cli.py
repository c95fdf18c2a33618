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

from kb.mapping.grid import localization_map, navigation_map, read_map_server
from kb.mapping.octomap import read_octomap
from server.cli import main
from tests.conftest import REPOSITORY, shared_file


def run(*args: str):
    return CliRunner().invoke(main, ["extract", *args])


def test_localization_map_files_and_summary(tmp_path):
    octomap = shared_file("octomaps/geb079.bt")
    result = run(str(octomap), "--height", "0.3", "-o", str(tmp_path / "geb"))
    assert result.exit_code == 0, result.output
    expected = localization_map(read_octomap(octomap.read_bytes()), 0.3)
    counts = expected.counts()
    assert f"{expected.cols} x {expected.rows} cells" in result.output
    assert (f"occupied {counts['occupied']}, free {counts['free']}, "
            f"unknown {counts['unknown']}") in result.output
    assert str(tmp_path / "geb.pgm") in result.output
    meta = (tmp_path / "geb.yaml").read_bytes()
    assert yaml.safe_load(meta)["image"] == "geb.pgm"
    again = read_map_server(meta, (tmp_path / "geb.pgm").read_bytes())
    np.testing.assert_array_equal(again.cells, expected.cells)


def test_navigation_map_as_png_with_threshold(tmp_path):
    octomap = shared_file("octomaps/velma_map.ot")
    result = run(str(octomap), "--min-z", "0.05", "--max-z", "1.5", "--format", "png",
                 "--threshold", "0.7", "-o", str(tmp_path / "velma"))
    assert result.exit_code == 0, result.output
    expected = navigation_map(read_octomap(octomap.read_bytes()), 0.05, 1.5, threshold=0.7)
    again = read_map_server((tmp_path / "velma.yaml").read_bytes(),
                            (tmp_path / "velma.png").read_bytes())
    np.testing.assert_array_equal(again.cells, expected.cells)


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
    monkeypatch.setenv("ROBOEARTH_OCCUPANCY_THRESHOLD", "0.9")
    result = run(str(octomap), "--height", "0.3", "-o", str(tmp_path / "m"))
    assert result.exit_code == 0, result.output
    expected = localization_map(read_octomap(octomap.read_bytes()), 0.3, threshold=0.9)
    assert f"occupied {expected.counts()['occupied']}," in result.output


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
