"""Sensors told apart: scanners, Gazebo sonars, range sensors by name, depth cameras' virtual
lasers; several real scanners decided by an environment's voxel layers; every candidate listed."""

from __future__ import annotations

import json

import pytest

from kb.errors import BadInput
from kb.robot.description import read_robot_description, robot_info
from kb.robot.kinematics import choose_base_laser
from kb.robot.urdf import read_urdf, urdf_to_srdl
from kb.robot.validate import validate_description
from tests.robot_fixtures import box, urdf
from tests.service_client import cli
from tests.test_api import auth, room_bt, token, upload_environment, upload_robot  # noqa: F401 - fixtures


def ray(samples: int, low: float, high: float, name: str = "s", plugin: str = "") -> str:
    plugin_xml = f'<plugin name="p" filename="{plugin}"/>' if plugin else ""
    return (f'<sensor type="ray" name="{name}"><ray><scan><horizontal><samples>{samples}</samples>'
            f'<min_angle>{low}</min_angle><max_angle>{high}</max_angle></horizontal></scan></ray>{plugin_xml}</sensor>')


def robot(sensors: dict[str, tuple[float, str]], extra_links=(), extra_joints=()) -> bytes:
    """A base 0.1 m up with a link per sensor at its height; ``sensors``: link -> (z, gazebo xml)."""
    links = ["base_footprint", ("base_link", box())] + list(sensors) + list(extra_links)
    joints = [{"name": "base_joint", "parent": "base_footprint", "child": "base_link", "xyz": "0 0 0.1"}]
    gazebo = ""
    for name, (z, sensor) in sensors.items():
        joints.append({"name": f"{name}_joint", "parent": "base_link", "child": name, "xyz": f"0 0 {z - 0.1}"})
        if sensor:
            gazebo += f'<gazebo reference="{name}">{sensor}</gazebo>'
    return urdf(links, joints + list(extra_joints), name="sensing", extra=gazebo)


def test_one_scanner_among_gazebo_ray_sonars_is_the_base_laser():
    model = read_urdf(robot({
        "front_range": (0.15, ray(1, 0, 0, "sonar_front")),
        "rear_range_link": (0.16, ray(5, -0.13, 0.13, "sonar_rear")),
        "left_scan_sonar": (0.17, ray(1, 0, 0)),
        "hokuyo_link": (0.3, ray(720, -2.3, 2.3, "hokuyo")),
    }))
    choice = choose_base_laser(model, {})
    assert (choice.link, choice.height) == ("hokuyo_link", pytest.approx(0.3))
    reasons = {c.link: c.reason for c in choice.candidates}
    assert "1 horizontal sample(s)" in reasons["front_range"] and "range sensor" in reasons["front_range"]
    assert "5 horizontal sample(s) over 15 degrees" in reasons["rear_range_link"]
    assert "range sensor" in reasons["left_scan_sonar"]
    assert "720 horizontal sample(s)" in reasons["hokuyo_link"]


@pytest.mark.parametrize("sensor, said", [
    ('<sensor type="sonar" name="s"/>', "Gazebo sonar sensor"),
    (ray(100, -1.5, 1.5, plugin="libgazebo_ros_range.so"), "range plugin"),
])
def test_sonars_and_range_plugins_are_range_sensors(sensor, said):
    model = read_urdf(robot({"base_laser": (0.3, ""), "front_scan": (0.2, sensor)}))
    choice = choose_base_laser(model, {})
    assert choice.link == "base_laser"
    assert said in next(c.reason for c in choice.candidates if c.link == "front_scan")


@pytest.mark.parametrize("name", ["ir_front_laser", "cliff_sensor_scan", "tof_range", "ultrasonic_scan",
                                  "front_sonar_link"])
def test_links_named_for_range_sensors_are_never_base_lasers(name):
    model = read_urdf(robot({"laser": (0.3, ""), name: (0.5, "")}))
    choice = choose_base_laser(model, {})
    assert choice.link == "laser"
    assert next(c for c in choice.candidates if c.link == name).taken is False


def _depth_camera_robot(with_scanner: bool) -> bytes:
    sensors = {"camera_link": (0.6, '<sensor type="depth" name="kinect"/>')}
    if with_scanner:
        sensors["base_laser"] = (0.25, "")
    return robot(sensors, extra_links=["camera_laser_frame"],
                 extra_joints=[{"name": "camera_laser_joint", "parent": "camera_link",
                                "child": "camera_laser_frame", "xyz": "0 0 0.01"}])


def test_a_depth_cameras_virtual_laser_gives_way_to_a_real_scanner():
    choice = choose_base_laser(read_urdf(_depth_camera_robot(True)), {})
    assert choice.link == "base_laser"
    left = next(c for c in choice.candidates if c.link == "camera_laser_frame")
    assert not left.taken and "virtual laser frame" in left.reason and "real scanner" in left.reason


def test_a_depth_cameras_virtual_laser_stands_in_without_a_scanner():
    choice = choose_base_laser(read_urdf(_depth_camera_robot(False)), {})
    assert (choice.link, choice.height) == ("camera_laser_frame", pytest.approx(0.61))


FRONT_AND_BACK = robot({"front_laser": (0.30, ray(720, -2.3, 2.3)), "rear_laser": (0.33, ray(720, -2.3, 2.3))})


def test_two_scanners_at_different_heights_ask_for_laser_unless_one_voxel_layer_holds_both():
    model = read_urdf(FRONT_AND_BACK)
    with pytest.raises(BadInput) as error:
        choose_base_laser(model, {})
    assert error.value.code == "ambiguous_laser" and "--laser" in error.value.message
    assert {c["link"] for c in error.value.details["considered"]} == {"front_laser", "rear_laser"}
    layers = lambda resolution: lambda a, b: int(a / resolution) == int(b / resolution)  # noqa: E731
    choice = choose_base_laser(model, {}, same_layer=layers(0.2))
    assert choice.link == "front_laser" and "one voxel layer" in choice.warnings[0]
    with pytest.raises(BadInput, match="several base laser candidates"):
        choose_base_laser(model, {}, same_layer=layers(0.02))


def test_the_map_requests_environment_decides_between_scanners(client, auth, room_bt):  # noqa: F811
    assert upload_environment(client, auth, room_bt).status_code == 201  # 0.05 m voxels
    refused = upload_robot(client, auth, FRONT_AND_BACK, uid="twin")
    assert refused.status_code == 400 and refused.get_json()["error"]["code"] == "ambiguous_laser"
    # 0.30 and 0.33 m lie in layer 6 of the room's 0.05 m voxels: either gives the same maps.
    response = client.post("/api/robots", headers=auth, content_type="multipart/form-data", data={
        "uid": "twin", "environment": "room", "description": (__import__("io").BytesIO(FRONT_AND_BACK), "t.urdf")})
    assert response.status_code == 201, response.get_json()
    assert response.get_json()["laser"]["link"] == "front_laser"
    # Moving a joint reads the stored description and keeps the chosen laser.
    answer = client.post("/api/map-requests", json={"environment": "room", "robot": "twin",
                                                    "joint_positions": {}}).get_json()
    assert answer["laser"]["link"] == "front_laser"
    # A description attached to a map request is decided by that request's environment.
    attached = client.post("/api/map-requests", headers=auth, json={
        "environment": "room", "srdl": FRONT_AND_BACK.decode().replace('name="sensing"', 'name="other"')})
    assert attached.status_code == 200, attached.get_json()
    assert attached.get_json()["laser"]["link"] == "front_laser"


def test_candidates_are_listed_by_robot_info_the_page_and_the_validator(client, auth, tmp_path):  # noqa: F811
    description = robot({"hokuyo_link": (0.3, ray(720, -2.3, 2.3)), "front_range": (0.15, ray(1, 0, 0))})
    path = tmp_path / "sensing.urdf"
    path.write_bytes(description)
    printed = cli("robot-info", str(path))
    assert "candidate     hokuyo_link at 0.300 m: taken" in printed
    assert "candidate     front_range at 0.150 m: left, a range sensor" in printed
    assert json.loads(cli("robot-info", str(path), "--json"))["laser"]["link"] == "hokuyo_link"
    report = validate_description(description, "sensing.urdf")
    assert {c["link"]: c["taken"] for c in report.laser_candidates} == {"front_range": False, "hokuyo_link": True}
    assert upload_robot(client, auth, description, uid="sensing").status_code == 201
    page = client.get("/robots/sensing").get_data(as_text=True)
    assert "Laser candidates considered" in page and "front_range" in page and "a range sensor" in page
    record = client.get("/api/robots/sensing").get_json()
    assert {c["link"] for c in record["laser_candidates"]} == {"front_range", "hokuyo_link"}


def test_sensor_kinds_survive_the_srdl_round_trip():
    srdl, _ = urdf_to_srdl(robot({"hokuyo_link": (0.3, ray(720, -2.3, 2.3)), "front_range": (0.5, ray(1, 0, 0))}))
    info = robot_info(read_robot_description(srdl, "sensing.owl"))
    assert info.laser.link == "hokuyo_link"
    assert "1 horizontal sample(s)" in next(c.reason for c in info.laser_candidates if c.link == "front_range")
