"""Description package ZIPs: uploads with their meshes, and every hostile ZIP refused."""

from __future__ import annotations

import io
import stat
import zipfile

import pytest

from kb.robot.description import read_robot_description, robot_info
from kb.robot.packages import PackageLimits, extract_package_zip
from tests.conftest import shared_file
from tests.package_fixtures import (MAST_BOX, MAST_LASER_HEIGHT, folder_files, pr2_package_zip,
                                    write_mast_robot, zip_of)
from tests.service_client import multipart
from tests.test_api import auth, token  # noqa: F401 - fixtures of the API tests


def upload_package(client, headers, archive: bytes, top: str, uid: str, **fields):
    # The body made here, not by the test client, whose spooled temporary file of a large
    # upload is never closed (a ResourceWarning).
    body, content_type = multipart({"uid": uid, "file": top, **fields},
                                   {"description": ("robot_description.zip", archive)})
    return client.post("/api/robots", data=body, headers=headers, content_type=content_type)


def test_turtlebot3_package_zip_upload_gives_the_burgers_laser(client, auth):  # noqa: F811
    archive = zip_of(folder_files(shared_file("xacro/turtlebot3_description"), "turtlebot3_description"))
    response = upload_package(client, auth, archive, "turtlebot3_description/urdf/turtlebot3_burger.urdf.xacro",
                              "burger")
    assert response.status_code == 201, response.get_json()
    body = response.get_json()
    assert body["laser"]["link"] == "base_scan"
    assert body["laser"]["height"] == pytest.approx(0.182, abs=5e-4)
    assert [c["link"] for c in body["laser_candidates"] if c["taken"]] == ["base_scan"]


def test_the_projects_xacro_package_over_http_keeps_its_mesh_box(client, auth, tmp_path):  # noqa: F811
    package = write_mast_robot(tmp_path)
    archive = zip_of(folder_files(package, package.name))
    response = upload_package(client, auth, archive, f"{package.name}/urdf/robot.urdf.xacro", "mast",
                              arg="length:=0.6")
    assert response.status_code == 201, response.get_json()
    body = response.get_json()
    assert body["laser"]["height"] == pytest.approx(MAST_LASER_HEIGHT)
    assert body["bounding_box"]["min"] == pytest.approx(list(MAST_BOX[0]))
    assert body["bounding_box"]["max"] == pytest.approx(list(MAST_BOX[1]))
    # A map request that raises the mast reads the stored description: its stored vertices
    # keep the box exact, 0.4 m higher.
    from kb.service.robots import load_robot_model

    model = load_robot_model(client.application.extensions["roboearth"], "mast")
    raised = robot_info(model, laser="base_laser", joint_positions={"mast_joint": 0.4})
    assert raised.bounding_box_max == pytest.approx((0.3, 0.3, 1.75))


def test_pr2_package_zip_gives_the_box_of_the_command_line(tmp_path):
    path = shared_file("urdf/pr2.urdf")
    command_line = robot_info(read_robot_description(
        path.read_bytes(), path.name, source=path,
        package_paths={"pr2_description": shared_file("urdf/pr2_moveit/urdf")}))
    uploaded = robot_info(read_robot_description(pr2_package_zip(shared_file), "pr2.zip",
                                                 top_file="pr2_description/urdf/pr2.urdf"))
    assert uploaded.bounding_box_min == command_line.bounding_box_min
    assert uploaded.bounding_box_max == command_line.bounding_box_max
    assert uploaded.laser.height == pytest.approx(0.303)


def test_a_missing_top_file_lists_the_packages_description_files(client, auth):  # noqa: F811
    archive = zip_of({"pkg/urdf/robot.urdf": b"<robot name='r'><link name='a'/></robot>"})
    response = upload_package(client, auth, archive, "pkg/urdf/other.urdf", "missing")
    assert response.status_code == 400
    error = response.get_json()["error"]
    assert error["code"] == "package_file_missing" and "pkg/urdf/robot.urdf" in error["message"]


def _symlink_zip() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("pkg/urdf/robot.urdf", b"<robot name='r'><link name='a'/></robot>")
        link = zipfile.ZipInfo("pkg/meshes/secret.stl")
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        archive.writestr(link, "/etc/passwd")
    return buffer.getvalue()


ROBOT = b"<robot name='r'><link name='a'/></robot>"
HOSTILE_ZIPS = {
    # 20 MB of zeros deflate to ~20 kB: refused before anything is inflated.
    "bomb": (lambda: zip_of({"pkg/urdf/robot.urdf": ROBOT, "pkg/meshes/zeros.stl": b"\0" * (20 << 20)}),
             413, "zip_ratio", "ROBOEARTH_PACKAGE_MAX_RATIO"),
    "traversal": (lambda: zip_of({"pkg/urdf/robot.urdf": ROBOT, "pkg/../../outside.txt": b"x"}),
                  400, "zip_path_outside", "outside"),
    "absolute": (lambda: zip_of({"/etc/cron.d/x": b"x", "pkg/urdf/robot.urdf": ROBOT}), 400, "zip_path_outside",
                 "outside"),
    "link": (_symlink_zip, 400, "zip_link", "symbolic link"),
    "too_many_files": (lambda: zip_of({f"pkg/f{i}.txt": b"" for i in range(30)} | {"pkg/urdf/robot.urdf": ROBOT}),
                       413, "zip_too_many_files", "ROBOEARTH_PACKAGE_MAX_FILES"),
    "too_large": (lambda: zip_of({"pkg/urdf/robot.urdf": ROBOT, "pkg/big.bin": bytes(range(256)) * 8000},
                                 compression=zipfile.ZIP_STORED), 413, "zip_too_large", "ROBOEARTH_PACKAGE_MAX_BYTES"),
    "not_a_zip": (lambda: b"PK\x03\x04" + b"\0" * 100, 400, "bad_zip", "ZIP"),
}


@pytest.fixture
def capped(tmp_path):
    """A knowledge base with small package caps, its app's client and a token."""
    from kb.knowledge import KnowledgeBase
    from kb.settings import Settings
    from server.app import create_app

    settings = Settings.load({"data": str(tmp_path / "data"), "package_max_files": 20,
                              "package_max_bytes": 1_000_000}, environ={})
    base = KnowledgeBase(settings, in_memory=True)
    yield base, create_app({"KNOWLEDGE_BASE": base, "TESTING": True}).test_client(), base.tokens.create("t")
    base.close()


@pytest.mark.parametrize("name", sorted(HOSTILE_ZIPS))
def test_hostile_zip_is_refused_with_the_cap_named_and_nothing_stored(name, capped):
    import tempfile
    from pathlib import Path

    knowledge_base, client, secret = capped
    make, status, code, named = HOSTILE_ZIPS[name]
    graphs = knowledge_base.store.graph_names()
    left_before = set(Path(tempfile.gettempdir()).glob("roboearth-package-*"))
    response = upload_package(client, {"Authorization": f"Bearer {secret}"}, make(), "pkg/urdf/robot.urdf",
                              "hostile")
    assert response.status_code == status, response.get_json()
    error = response.get_json()["error"]
    assert error["code"] == code and named in error["message"]
    assert knowledge_base.store.graph_names() == graphs
    assert client.get("/api/robots/hostile").status_code == 404
    assert set(Path(tempfile.gettempdir()).glob("roboearth-package-*")) == left_before
    assert not (Path(tempfile.gettempdir()).parent / "outside.txt").exists()


def test_an_entry_that_inflates_past_its_declared_size_is_stopped(tmp_path):
    archive = bytearray(zip_of({"pkg/data.bin": b"\0" * 4096}, compression=zipfile.ZIP_DEFLATED))
    # Lower the sizes the central directory and local header declare: the data inflates past them.
    entry = zipfile.ZipFile(io.BytesIO(bytes(archive))).infolist()[0]
    central = bytes(archive).rfind(b"PK\x01\x02")
    archive[central + 24:central + 28] = (16).to_bytes(4, "little")
    archive[entry.header_offset + 22:entry.header_offset + 26] = (16).to_bytes(4, "little")
    from kb.errors import RoboEarthError

    # zipfile itself reads no more than the declared size, and the CRC then fails.
    with pytest.raises(RoboEarthError) as error:
        extract_package_zip(bytes(archive), tmp_path / "tree", PackageLimits())
    assert error.value.code in ("zip_too_large", "bad_zip")
    assert (tmp_path / "tree" / "pkg" / "data.bin").stat().st_size <= 16


def test_the_validation_page_reads_a_package_zip_and_lists_the_candidates(client):
    archive = zip_of(folder_files(shared_file("xacro/turtlebot3_description"), "turtlebot3_description"))
    body, content_type = multipart({"file": "turtlebot3_description/urdf/turtlebot3_burger.urdf.xacro"},
                                   {"description": ("turtlebot3.zip", archive)})
    page = client.post("/validate", data=body, content_type=content_type).get_data(as_text=True)
    assert "Report for turtlebot3.zip" in page and 'id="laser-candidates"' in page
    assert "base_scan" in page and "taken" in page and "360 horizontal sample(s)" in page


def test_a_zip_of_several_packages_resolves_find_across_them(client, auth):  # noqa: F811
    xmlns = 'xmlns:xacro="http://ros.org/wiki/xacro"'
    manifest = '<?xml version="1.0"?><package format="2"><name>{}</name></package>'
    archive = zip_of({
        "src/robot_description/package.xml": manifest.format("robot_description").encode(),
        "src/robot_description/urdf/robot.urdf.xacro": (
            f'<robot name="two" {xmlns}><xacro:include filename="$(find sensor_kit)/urdf/lidar.xacro"/>'
            '<link name="base_footprint"/><xacro:lidar parent="base_footprint" z="0.4"/></robot>').encode(),
        # The folder's name is not the package's: package.xml says which package it is.
        "src/kit/package.xml": manifest.format("sensor_kit").encode(),
        "src/kit/urdf/lidar.xacro": (
            f'<robot {xmlns}><xacro:macro name="lidar" params="parent z"><link name="lidar_link"/>'
            '<joint name="lidar_joint" type="fixed"><parent link="${parent}"/><child link="lidar_link"/>'
            '<origin xyz="0 0 ${z}"/></joint></xacro:macro></robot>').encode(),
    })
    response = upload_package(client, auth, archive, "src/robot_description/urdf/robot.urdf.xacro", "two")
    assert response.status_code == 201, response.get_json()
    assert response.get_json()["laser"] == {"link": "lidar_link", "iri": response.get_json()["laser"]["iri"],
                                            "height": pytest.approx(0.4)}
