"""`roboearth urdf2srdl` and `roboearth robot-info` through click's runner."""

from __future__ import annotations

import json

import pyoxigraph
import pytest
import rdflib
from click.testing import CliRunner

from server.cli import main
from tests.conftest import shared_file
from tests.robot_fixtures import MOBILE


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_urdf2srdl_then_robot_info_on_the_pr2(tmp_path):
    out = tmp_path / "pr2.owl"
    result = _run("urdf2srdl", shared_file("urdf/pr2.urdf"), "-o", out)
    assert result.exit_code == 0, result.output
    rdflib.Graph().parse(out, format="xml")
    list(pyoxigraph.parse(out.read_bytes(), format=pyoxigraph.RdfFormat.RDF_XML))
    result = _run("robot-info", out, "--json")
    assert result.exit_code == 0, result.output
    answer = json.loads(result.stdout.strip().splitlines()[-1])
    assert answer["laser"]["link"] == "base_laser_link"
    assert answer["laser"]["height"] == pytest.approx(0.303)
    assert set(answer) == {"robot", "laser", "bounding_box"}
    assert set(answer["bounding_box"]) == {"min", "max"}


def test_urdf2srdl_base_iri_and_package_path(tmp_path):
    urdf = tmp_path / "mobile.urdf"
    urdf.write_bytes(MOBILE)
    result = _run("urdf2srdl", urdf, "--base-iri", "http://example.org/robots/mobile#",
                  "--package-path", f"mobile={tmp_path}")
    assert result.exit_code == 0, result.output
    assert "http://example.org/robots/mobile#mobile_base_laser_link" in result.stdout


def test_robot_info_with_joint_and_laser(tmp_path):
    urdf = tmp_path / "mobile.urdf"
    urdf.write_bytes(MOBILE)
    result = _run("robot-info", urdf, "--joint", "mast_joint=0.3", "--json")
    answer = json.loads(result.stdout)
    assert answer["bounding_box"]["max"][2] == pytest.approx(1.35)
    result = _run("robot-info", urdf, "--laser", "mast")
    assert result.exit_code == 0 and "1.000 m" in result.stdout


@pytest.mark.parametrize("args, message", [
    (["--joint", "mast_joint=2"], "outside its limits"),
    (["--joint", "mast_joint"], "NAME=VALUE"),
    (["--laser", "nothing"], "no link 'nothing'"),
])
def test_robot_info_errors_are_one_line(tmp_path, args, message):
    urdf = tmp_path / "mobile.urdf"
    urdf.write_bytes(MOBILE)
    result = _run("robot-info", urdf, *args)
    assert result.exit_code != 0
    assert message in result.output
    assert "Traceback" not in result.output


def test_robot_info_no_base_laser():
    result = _run("robot-info", shared_file("urdf/husky.urdf"))
    assert result.exit_code == 1
    assert "has no base laser" in result.output
