"""xacro expansion: real packages, the project's own xacro robot, and hostile files refused."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from kb.errors import BadInput
from kb.robot.description import read_description_tree, read_robot_description, robot_info
from kb.robot.packages import PackageTree
from kb.robot.urdf import read_urdf
from kb.robot.xacro_expansion import expand_xacro, parse_xacro_arguments
from tests.conftest import shared_file
from tests.package_fixtures import MAST_BOX, MAST_LASER_HEIGHT, write_mast_robot

XMLNS = 'xmlns:xacro="http://ros.org/wiki/xacro"'


def turtlebot3() -> Path:
    return shared_file("xacro/turtlebot3_description")


@pytest.mark.parametrize("robot, height", [("burger", 0.182), ("waffle_pi", 0.132)])
def test_turtlebot3_xacro_as_a_folder_gives_the_shipped_urdfs_laser(robot, height):
    tree = PackageTree.from_folder(turtlebot3())
    info = robot_info(read_description_tree(tree, f"urdf/turtlebot3_{robot}.urdf.xacro"))
    assert info.laser.link == "base_scan"
    assert info.laser.height == pytest.approx(height, abs=5e-4)
    if robot == "burger":
        shipped = robot_info(read_robot_description(shared_file("urdf/turtlebot3_burger.urdf").read_bytes(),
                                                    "turtlebot3_burger.urdf"))
        assert info.laser.height == pytest.approx(shipped.laser.height, abs=1e-9)
        assert info.bounding_box_max == pytest.approx(shipped.bounding_box_max, abs=1e-9)


def test_a_xacro_file_on_its_own_finds_its_package_by_its_package_xml():
    path = turtlebot3() / "urdf" / "turtlebot3_burger.urdf.xacro"
    model = read_robot_description(path.read_bytes(), path.name, source=path)
    assert robot_info(model).laser.height == pytest.approx(0.182, abs=5e-4)


def test_the_projects_xacro_robot_gives_its_expanded_urdfs_laser_and_box(tmp_path):
    package = write_mast_robot(tmp_path)
    top = package / "urdf" / "robot.urdf.xacro"
    from_xacro = robot_info(read_robot_description(top.read_bytes(), top.name, source=top))
    expanded = package / "urdf" / "robot.urdf"
    expanded.write_bytes(expand_xacro(top, packages={package.name: package}))
    from_urdf = robot_info(read_urdf(expanded.read_bytes(), source=expanded))
    assert from_xacro.laser.link == from_urdf.laser.link == "base_laser"
    assert from_xacro.laser.height == from_urdf.laser.height == pytest.approx(MAST_LASER_HEIGHT)
    assert from_xacro.bounding_box_min == from_urdf.bounding_box_min == pytest.approx(MAST_BOX[0])
    assert from_xacro.bounding_box_max == from_urdf.bounding_box_max == pytest.approx(MAST_BOX[1])
    assert not [w for w in from_xacro.warnings if "mesh" in w]
    # Two Gazebo ray sonars beside one scanner: the scanner, and both sonars said to be left.
    left = {c.link: c.reason for c in from_xacro.laser_candidates if not c.taken}
    assert "range sensor" in left["sonar_front_range_link"] and "range sensor" in left["sonar_rear_range_link"]


def test_xacro_arguments_reach_the_document(tmp_path):
    package = write_mast_robot(tmp_path)
    tree = PackageTree.from_folder(tmp_path)
    info = robot_info(read_description_tree(tree, f"{package.name}/urdf/robot.urdf.xacro",
                                            xacro_arguments=parse_xacro_arguments(["length:=1.0"])))
    assert info.bounding_box_max[0] == pytest.approx(0.5)


def test_an_include_that_cannot_be_resolved_names_it_and_says_how(tmp_path):
    top = tmp_path / "robot.urdf.xacro"
    top.write_text(f'<robot name="r" {XMLNS}><xacro:include filename="$(find other_description)/urdf/a.xacro"/>'
                   '<link name="base"/></robot>')
    with pytest.raises(BadInput) as error:
        read_robot_description(top.read_bytes(), top.name, source=top)
    assert error.value.code == "xacro_include_missing"
    assert "other_description" in error.value.message and "--package-path other_description=DIR" in error.value.message
    top.write_text(f'<robot name="r" {XMLNS}><xacro:include filename="parts/missing.xacro"/><link name="b"/></robot>')
    with pytest.raises(BadInput, match=r"includes 'parts/missing.xacro'.*no such file"):
        read_robot_description(top.read_bytes(), top.name, source=top)


HOSTILE = {
    "env": ('<link name="$(env HOME)"/>', "xacro_refused", "environment"),
    "eval_builtins": ('<link name="$(eval __builtins__)"/>', "xacro_refused", "__builtins__"),
    "eval_open": ('<link name="$(eval open)"/>', "bad_xacro", "'open' is not defined"),
    "dunder": ('<link name="${().__class__.__name__}"/>', "xacro_refused", "__class__"),
    "type": ('<link name="${type(1)}"/>', "bad_xacro", "type"),
    "lambda": ('<link name="${(lambda: 1)()}"/>', "xacro_refused", "Lambda"),
    "power": ('<link name="${9**9**9}"/>', "xacro_too_large", "bits"),
    "repeat": ('<link name="${\'x\' * 10**8}"/>', "xacro_too_large", "items"),
    "ljust": ('<link name="${\'x\'.ljust(10**9)}"/>', "xacro_refused", "ljust"),
    "yaml_outside": ('<xacro:property name="p" value="${xacro.load_yaml(\'/etc/hostname\')}"/><link name="${p}"/>',
                     "xacro_refused", "outside"),
    "include_absolute": ('<xacro:include filename="/etc/hostname"/>', "xacro_refused", "outside"),
    "include_glob": ('<xacro:include filename="/etc/*.conf"/>', "xacro_refused", "outside"),
    "private_name": ('<xacro:property name="_re_pow" value="1"/><link name="b"/>', "bad_xacro", "_re_pow"),
    "doubling": ('<xacro:property name="p0" value="xxxxxxxxxxxxxxxx"/>'
                 + "".join(f'<xacro:property name="p{i + 1}" value="${{p{i}+p{i}}}"/>' for i in range(30))
                 + '<link name="${p30}"/>', "xacro_too_large", "items"),
    "macro_bomb": ('<xacro:macro name="m0"><link name="x"/></xacro:macro>'
                   + "".join(f'<xacro:macro name="m{i + 1}"><xacro:m{i}/><xacro:m{i}/></xacro:macro>' for i in range(24))
                   + "<xacro:m24/>", "xacro_too_large", "macro calls"),
    "dtd": (None, "bad_xacro", "DTD"),
    "printf_width": ('<link name="${\'%999999999d\' % 1}"/>', "xacro_refused", "'%'"),
    "sum_lists": ('<link name="${python.sum([[0] * 1000] * 1000, [])}"/>', "xacro_refused", "sums sequences"),
    "str_of_shared": ('<xacro:property name="s" value="${\'x\' * 100000}"/>'
                      '<link name="${len(str([s] * 1000))}"/>', "xacro_too_large", "items"),
    "value_of_shared": ('<xacro:property name="s" value="${\'x\' * 100000}"/><link name="${[s] * 1000}"/>',
                        "xacro_too_large", "items"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_xacro_is_refused_with_what_it_asked_for(name, tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOEARTH_SECRET_FOR_TEST", "do-not-leak")
    body, code, said = HOSTILE[name]
    if body is None:
        text = (f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY e "x">]><robot name="r" {XMLNS}>'
                '<link name="&e;"/></robot>')
    else:
        text = f'<robot name="r" {XMLNS}>{body}</robot>'
    with pytest.raises(BadInput) as error:
        # As an upload: a lone xacro with nothing but itself.
        read_robot_description(text.encode(), "robot.urdf.xacro")
    assert error.value.code == code, error.value.message
    assert said in error.value.message
    assert "do-not-leak" not in error.value.message and os.environ["HOME"] not in error.value.message


def test_optenv_gives_its_default_never_the_servers_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOT_NAME_FOR_TEST", "leaked")
    text = f'<robot name="$(optenv ROBOT_NAME_FOR_TEST fallback)" {XMLNS}><link name="base"/></robot>'
    model = read_robot_description(text.encode(), "robot.urdf.xacro")
    assert model.name == "fallback"


def test_a_yaml_file_of_the_package_is_read_with_unit_tags_kept_to_the_expansion(tmp_path):
    import yaml

    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "size.yaml").write_text("height: !millimeters 250\n")
    top = tmp_path / "p" / "robot.urdf.xacro"
    top.write_text(f'<robot name="r" {XMLNS}><xacro:property name="c" value="${{xacro.load_yaml(\'size.yaml\')}}"/>'
                   '<link name="base_footprint"/><link name="base_laser"/><joint name="j" type="fixed">'
                   '<parent link="base_footprint"/><child link="base_laser"/><origin xyz="0 0 ${c.height}"/>'
                   '</joint></robot>')
    tree = PackageTree.from_folder(tmp_path, confined=True)
    assert robot_info(read_description_tree(tree, "p/robot.urdf.xacro")).laser.height == pytest.approx(0.25)
    # xacro's own load_yaml would have left its !millimeters tag on yaml.SafeLoader for the process.
    with pytest.raises(yaml.constructor.ConstructorError):
        yaml.safe_load("a: !millimeters 1")
