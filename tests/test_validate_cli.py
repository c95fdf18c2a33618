"""``roboearth validate``: text and JSON reports, exit codes 0/1/2, urdf2srdl's output."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from click.testing import CliRunner

from server.cli import main
from tests.conftest import shared_file
from tests.robot_fixtures import MOBILE
from tests.test_validate import MAST_JOINT, URDF_WARNINGS, matrix_of, mobile_srdl, set_entry


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture
def files(tmp_path):
    """A sound robot, a broken one (a shear) and a file that is not RDF."""
    sound = tmp_path / "mobile.urdf"
    sound.write_bytes(MOBILE)
    broken = tmp_path / "sheared.ttl"
    broken.write_bytes(mobile_srdl(lambda g: set_entry(g, matrix_of(MAST_JOINT), "m01", 0.3)))
    garbage = tmp_path / "notes.txt"
    garbage.write_bytes(b"this is not turtle .")
    return sound, broken, garbage


def test_a_sound_robot_exits_0_with_its_warnings_listed(runner, files):
    sound, _, _ = files
    result = runner.invoke(main, ["validate", str(sound)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].startswith(f"{sound}: warning [inferred-type] http://knowrob.org/kb/mobile.owl#mobile_robot1 "
                               "http://knowrob.org/kb/srdl2-comp.owl#succeedingLink")
    assert lines[1].startswith("    a reasoner infers that mobile_robot1 is a srdl2-comp:UrdfJoint")
    assert lines[-1] == f"{sound}: 0 error(s), 1 warning(s)"


def test_errors_exit_1(runner, files):
    _, broken, _ = files
    result = runner.invoke(main, ["validate", str(broken)])
    assert result.exit_code == 1
    assert f"{broken}: error [rigid-transform] " in result.output
    assert result.output.splitlines()[-1] == f"{broken}: 1 error(s), 1 warning(s)"


def test_an_unreadable_file_exits_2_and_says_why(runner, files):
    sound, broken, garbage = files
    result = runner.invoke(main, ["validate", str(garbage)])
    assert result.exit_code == 2
    assert f"{garbage}: cannot be read: the turtle document does not parse" in result.output
    # With the others: all are reported, and the worst decides.
    result = runner.invoke(main, ["validate", str(sound), str(broken), str(garbage)])
    assert result.exit_code == 2
    assert f"{sound}: 0 error(s)" in result.output and f"{broken}: 1 error(s)" in result.output


def test_a_missing_file_exits_2(runner, tmp_path):
    result = runner.invoke(main, ["validate", str(tmp_path / "nowhere.owl")])
    assert result.exit_code == 2


def test_json_is_one_array_of_reports(runner, files):
    sound, broken, garbage = files
    result = runner.invoke(main, ["validate", "--format", "json", str(sound), str(broken), str(garbage)])
    assert result.exit_code == 2
    reports = json.loads(result.output)
    assert [report["file"] for report in reports] == [str(sound), str(broken), str(garbage)]
    assert (reports[0]["errors"], reports[0]["warnings"]) == (0, 1)
    (shear,) = [f for f in reports[1]["findings"] if f["severity"] == "error"]
    assert shear == {"severity": "error", "check": "rigid-transform",
                     "individual": "http://knowrob.org/kb/mobile.owl#RotationMatrix3D_mobile_mast_joint",
                     "property": "http://knowrob.org/kb/knowrob.owl#m01", "message": shear["message"]}
    assert reports[2]["error"]["code"] == "bad_rdf"
    result = runner.invoke(main, ["validate", "--format", "json", str(sound)])
    assert result.exit_code == 0 and json.loads(result.output)[0]["errors"] == 0


def test_knowrobs_pr2_exits_1_naming_both_problems(runner):
    path = shared_file("srdl/knowrob_indigo/PR2.owl")
    result = runner.invoke(main, ["validate", "--format", "json", str(path)])
    assert result.exit_code == 1
    (report,) = json.loads(result.output)
    problems = {(f["check"], f["individual"].split("#")[-1], f["property"].split("#")[-1])
                for f in report["findings"] if f["check"] != "unknown-extent"}
    assert problems == {("functional-property", "pr2_base_footprint", "box_size"),
                        ("functional-property", "pr2_head_mount_prosilica_link", "cameraName"),
                        ("inferred-type", "PR2Robot1", "succeedingLink")}


@pytest.mark.parametrize("name", sorted(URDF_WARNINGS))
def test_urdf2srdls_output_for_every_shared_urdf_exits_0(runner, tmp_path, name):
    path = shared_file(f"urdf/{name}")
    owl = tmp_path / "robot.owl"
    converted = runner.invoke(main, ["urdf2srdl", str(path), "-o", str(owl)])
    assert converted.exit_code == 0, converted.output
    result = runner.invoke(main, ["validate", "--format", "json", str(owl)])
    assert result.exit_code == 0, result.output
    (report,) = json.loads(result.output)
    assert report["errors"] == 0
    counts = Counter(f["check"] for f in report["findings"])
    assert counts.pop("inferred-type") == 1
    assert dict(counts) == URDF_WARNINGS[name]
