"""Transform chains, the base laser's pose and the robot's bounding box (numpy).

Frames: every pose is a 4x4 homogeneous transform into the root link's frame, which
robots place on the floor (REP-120's ``base_footprint``); heights are its z, in metres.
A joint at position q moves its child by ``origin · motion(q)``: a rotation by q radians
about the joint's unit axis (revolute, continuous) or a translation by q metres along it
(prismatic). Joints not named in a request sit at 0 (mimic joints follow their leader).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from kb.errors import BadInput
from kb.robot.model import MOVABLE_TYPES, RobotModel

#: Link names that say "laser scanner" (case-insensitive). The short words "range" and
#: "sick" must start a word, so that "orange_link" or "arrangement" do not count.
LASER_NAME = re.compile(r"laser|scan|lidar|hokuyo|(?<![a-z])range|(?<![a-z])sick", re.IGNORECASE)
#: Link names that say "range sensor": one distance, never a base laser (issue 14).
RANGE_NAME = re.compile(r"sonar|ultrason|ultrasound|infrared|(?<![a-z])ir(?![a-z])|cliff|(?<![a-z])tof"
                        r"(?![a-z])|time_?of_?flight|(?<![a-z])us_", re.IGNORECASE)
#: Names of a depth camera's frames, whose "laser" is a virtual one (depthimage_to_laserscan).
DEPTH_CAMERA_NAME = re.compile(r"camera|kinect|depth|rgbd|realsense|xtion|astra|openni", re.IGNORECASE)
#: Below this height (m) a candidate is a virtual frame on the floor, not a sensor.
FLOOR_FRAME_HEIGHT = 0.02
#: Candidates closer in height than this (m) are the same laser for map purposes.
SAME_HEIGHT = 0.001
_NAMESPACE_PREFIX = re.compile(r"^\$\{[^}]*\}")


def joint_positions(model: RobotModel, requested: Mapping[str, float] | None) -> dict[str, float]:
    """Every movable joint's position: the requested ones (checked), mimic joints, else 0.

    Raises
    ------
    BadInput
        A joint the robot does not have, one that cannot move, a value that is not a
        finite number, or one outside the joint's limits (the message gives them).
    """
    requested = dict(requested or {})
    positions: dict[str, float] = {}
    for name, value in requested.items():
        joint = model.joints.get(name) or _joint_by_loose_name(model, name)
        if joint is None:
            raise BadInput(f"the robot has no joint {name!r}", code="unknown_joint")
        if joint.type not in MOVABLE_TYPES:
            raise BadInput(f"joint {joint.name!r} is {joint.type}; only revolute, continuous and "
                           "prismatic joints take a position", code="bad_joint_position")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise BadInput(f"the position of joint {joint.name!r} is not a number: {value!r}",
                           code="bad_joint_position") from None
        if not math.isfinite(value):
            raise BadInput(f"the position of joint {joint.name!r} is not finite", code="bad_joint_position")
        if joint.axis is None:
            raise BadInput(f"joint {joint.name!r} has no axis in this description, so it cannot be "
                           "moved; give the robot as URDF or as SRDL from urdf2srdl",
                           code="bad_joint_position")
        if joint.lower is not None and not joint.lower - 1e-9 <= value <= joint.upper + 1e-9:
            raise BadInput(f"joint {joint.name!r} position {value} is outside its limits "
                           f"[{joint.lower}, {joint.upper}]", code="joint_out_of_limits")
        positions[joint.name] = value
    for joint in model.joints.values():
        if joint.name not in positions and joint.mimic in model.joints:
            leader = positions.get(joint.mimic, 0.0)
            positions[joint.name] = joint.mimic_multiplier * leader + joint.mimic_offset
    return positions


def _joint_by_loose_name(model: RobotModel, name: str):
    """A joint named ``name`` once a literal ``${...}`` prefix (ROS 2 launch text) is dropped."""
    matches = [joint for joint in model.joints.values()
               if _NAMESPACE_PREFIX.sub("", joint.name) == name]
    return matches[0] if len(matches) == 1 else None


def motion(axis: np.ndarray, kind: str, q: float) -> np.ndarray:
    """The 4x4 transform a joint of ``kind`` at position ``q`` adds in its own frame."""
    matrix = np.eye(4)
    if q == 0.0 or kind not in MOVABLE_TYPES:
        return matrix
    if kind == "prismatic":
        matrix[:3, 3] = q * axis
        return matrix
    # Rodrigues' formula for a rotation by q about the unit vector ``axis``.
    x, y, z = axis
    skew = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    matrix[:3, :3] = np.eye(3) + math.sin(q) * skew + (1 - math.cos(q)) * (skew @ skew)
    return matrix


def link_poses(model: RobotModel, positions: Mapping[str, float]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Pose of every link in the root frame, and the joints without a pose.

    Links below a joint the description gives no pose for are left out.
    """
    poses = {model.root: np.eye(4)}
    missing: list[str] = []
    frontier = [model.root]
    while frontier:
        link = frontier.pop()
        for name in model.child_joints[link]:
            joint = model.joints[name]
            if joint.origin is None:
                missing.append(joint.name)
                continue
            poses[joint.child] = poses[link] @ joint.origin @ motion(
                joint.axis, joint.type, positions.get(joint.name, 0.0))
            frontier.append(joint.child)
    return poses, missing


def link_pose(model: RobotModel, link: str, positions: Mapping[str, float]) -> np.ndarray:
    """The pose of ``link`` in the root frame: the product of the transforms from the root.

    Raises
    ------
    BadInput
        A joint on the chain has no pose (the message names it).
    """
    pose = np.eye(4)
    for joint in model.chain(link):
        if joint.origin is None:
            raise BadInput(f"joint {joint.name!r} on the chain from {model.root!r} to {link!r} has no "
                           "pose (no knowrob:orientation matrix and no Proprioception event)",
                           code="joint_without_pose")
        pose = pose @ joint.origin @ motion(joint.axis, joint.type, positions.get(joint.name, 0.0))
    return pose


@dataclass(frozen=True)
class Box:
    minimum: tuple[float, float, float]
    maximum: tuple[float, float, float]
    #: Links whose collision extent is unknown (mesh not found, or no pose).
    unknown: tuple[str, ...]


def bounding_box(model: RobotModel, positions: Mapping[str, float]) -> Box:
    """The axis-aligned box of all collision geometry in the root frame.

    A mesh whose vertices were read counts as its vertices after the link's pose (the
    exact box); other shapes as their own box's 8 corners, which is exact for shapes whose
    axes stay parallel to the root's and conservative otherwise. A link without known
    geometry still counts as the point of its frame, so the box always spans the
    kinematic skeleton; links whose extent is unknown are listed in ``unknown``.
    """
    poses, missing = link_poses(model, positions)
    extents = link_extents(model, poses)
    unknown = [name for name in poses
               if any(shape.box_min is None for shape in model.links[name].shapes)]
    points = [extents[name] if name in extents else np.vstack([poses[name][:3, 3]] * 2)
              for name in poses]
    for joint in missing:
        unknown.append(model.joints[joint].child)
    everything = np.vstack(points)
    low, high = everything.min(axis=0), everything.max(axis=0)
    return Box(tuple(float(v) for v in low), tuple(float(v) for v in high), tuple(unknown))


def link_extents(model: RobotModel, poses: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The box of each posed link's known collision geometry in the root frame, metres.

    ``poses`` is :func:`link_poses`'s first answer. Returns link name -> 2x3 array
    ``[minimum, maximum]``; links with no shape of known extent are left out.
    """
    signs = np.array([[sx, sy, sz] for sx in (0, 1) for sy in (0, 1) for sz in (0, 1)], dtype=float)
    extents = {}
    for name, pose in poses.items():
        corners = []
        for shape in model.links[name].shapes:
            if shape.box_min is None:
                continue
            if shape.points is not None:
                local = shape.points
            else:
                local = shape.box_min + signs * (shape.box_max - shape.box_min)
            placed = pose @ shape.origin
            corners.append(local @ placed[:3, :3].T + placed[:3, 3])
        if corners:
            stacked = np.vstack(corners)
            extents[name] = np.vstack([stacked.min(axis=0), stacked.max(axis=0)])
    return extents


@dataclass(frozen=True)
class LaserCandidate:
    """A link the base laser choice considered: its height (m, ``None`` if it has no pose),
    whether it was taken, and why it was taken or left."""

    link: str
    height: float | None
    taken: bool
    reason: str

    def to_json(self) -> dict:
        return {"link": self.link, "height": self.height, "taken": self.taken, "reason": self.reason}


@dataclass(frozen=True)
class LaserChoice:
    link: str
    height: float
    warnings: tuple[str, ...] = ()
    #: Every link considered, taken or left, with why (robot-info, the robot page, the validator).
    candidates: tuple[LaserCandidate, ...] = ()


def _sensor_kind(model: RobotModel, name: str) -> tuple[str | None, str]:
    """What ``name``'s evidence says it is (:data:`kb.robot.model.SENSOR_KINDS`) and the evidence.

    A Gazebo sensor or SRDL class on the link wins; then its name: a range sensor's name
    (sonar, ultrasonic, infrared, cliff, time of flight) before a laser's, so that
    ``sonar_scan_link`` is a sonar. A link typed or named as a laser on a depth camera (or
    named as a camera's frame) is that camera's virtual laser frame.
    """
    link = model.links[name]
    if link.sensor in ("scanner", "range"):
        return link.sensor, link.sensor_note
    match = RANGE_NAME.search(name)
    if match and not DEPTH_CAMERA_NAME.search(name):  # a Kinect's "ir" camera is no range sensor
        return "range", f"named as a range sensor ({match.group(0)})"
    if not (link.is_laser or LASER_NAME.search(name)):
        return None, ""
    if link.sensor == "depth_camera":
        return "depth_camera", link.sensor_note
    for joint in reversed(model.chain(name)):
        holder = model.links[joint.parent]
        if holder.sensor == "depth_camera":
            return "depth_camera", f"on depth camera link {holder.name!r} ({holder.sensor_note})"
    match = DEPTH_CAMERA_NAME.search(name)
    if match:
        return "depth_camera", f"named as a depth camera's frame ({match.group(0)})"
    return "scanner", ("typed as a laser scanner" if link.is_laser else "named as a laser scanner")


_NO_POSE = "a joint on its chain has no pose"


def laser_candidates(model: RobotModel) -> list[str]:
    """Links that may be the base laser before heights are known: scanners (typed, named or a
    Gazebo scanner) on the fixed part of the body, sensor frames rather than their mounts;
    depth cameras' virtual laser frames only where no such scanner exists."""
    return [candidate.link for candidate in _considered(model, None) if candidate.taken]


def _considered(model: RobotModel, positions: Mapping[str, float] | None) -> list[LaserCandidate]:
    """Every link with laser or range evidence, each taken (still a candidate) or left, with why.

    ``positions`` ``None``: heights are not looked at (no floor-frame rule).
    """
    kinds = {name: _sensor_kind(model, name) for name in model.links}
    considered = [name for name, (kind, _) in kinds.items() if kind is not None]
    verdicts: dict[str, tuple[bool, str]] = {}
    heights: dict[str, float | None] = {}
    for name in considered:
        kind, note = kinds[name]
        heights[name] = None
        if positions is not None:
            try:
                heights[name] = float(link_pose(model, name, positions)[2, 3])
            except BadInput:
                verdicts[name] = (False, _NO_POSE)
                continue
        if kind == "range":
            verdicts[name] = (False, f"a range sensor, never a base laser: {note}")
            continue
        moving = next((joint for joint in model.chain(name) if joint.type in MOVABLE_TYPES), None)
        if moving is not None:
            # A tilting laser, a hand's sensor; a floating or planar joint moves the whole robot.
            verdicts[name] = (False, f"moves relative to the base (joint {moving.name!r} is {moving.type})")
            continue
        if heights[name] is not None and heights[name] < FLOOR_FRAME_HEIGHT:
            verdicts[name] = (False, f"a frame on the floor ({heights[name]:.3f} m, below "
                                     f"{FLOOR_FRAME_HEIGHT} m), not a sensor")
            continue
        verdicts[name] = (True, note)
    # The sensor frame rather than its mount: drop a candidate another one hangs below,
    # and one named a mount when a candidate not named so is left.
    alive = [name for name in considered if verdicts[name][0]]
    ancestors = {name: {joint.parent for joint in model.chain(name)} for name in alive}
    for name in alive:
        below = next((other for other in alive if other != name and name in ancestors[other]), None)
        if below is not None:
            verdicts[name] = (False, f"the mount of {below!r}, the sensor frame")
    alive = [name for name in alive if verdicts[name][0]]
    not_mounts = [name for name in alive if "mount" not in name.lower()]
    if not_mounts:
        for name in set(alive) - set(not_mounts):
            verdicts[name] = (False, "named a mount, and a sensor frame is left")
        alive = not_mounts
    scanners = [name for name in alive if kinds[name][0] == "scanner"]
    if scanners:
        for name in alive:
            if kinds[name][0] == "depth_camera":
                verdicts[name] = (False, f"a depth camera's virtual laser frame ({kinds[name][1]}), "
                                         f"and the robot has a real scanner ({scanners[0]!r})")
    return [LaserCandidate(name, None if heights[name] is None else round(heights[name], 9),
                           *verdicts[name]) for name in sorted(considered)]


def choose_base_laser(model: RobotModel, positions: Mapping[str, float], *,
                      same_layer: Callable[[float, float], bool] | None = None) -> LaserChoice:
    """The base laser when the request names none (issue 4's rules, issue 14's sensors).

    ``same_layer(a, b)`` says whether heights ``a`` and ``b`` (m above the floor contact) fall
    in one voxel layer of the environment at hand; candidates at different heights in one
    layer then give the same maps, and the first by name is taken.

    Raises
    ------
    BadInput
        No candidate (``no_base_laser``), or several at different heights
        (``ambiguous_laser``, with each candidate and its height in the message and details;
        ``details["considered"]`` lists every link considered, with why).
    """
    considered = _considered(model, positions)
    taken = [candidate for candidate in considered if candidate.taken]
    listing = [candidate.to_json() for candidate in considered]
    if not taken:
        unplaced = [candidate for candidate in considered if candidate.reason == _NO_POSE]
        if unplaced:
            link_pose(model, unplaced[0].link, positions)  # raises, naming the joint without a pose
        left = "; ".join(f"{c.link}: {c.reason}" for c in considered[:8])
        raise BadInput(f"the robot {model.name!r} has no base laser: no link is typed or named as a "
                       "laser scanner (laser, scan, lidar, range, hokuyo, sick) or carries a Gazebo "
                       "scanner on the fixed part of its body above the floor"
                       + (f" (considered: {left})" if left else "")
                       + "; name one with --laser / \"laser\"",
                       code="no_base_laser", details={"considered": listing})
    heights = {candidate.link: candidate.height for candidate in taken}
    names = sorted(heights)
    low, high = min(heights.values()), max(heights.values())
    in_one_layer = same_layer is not None and all(same_layer(low, heights[n]) for n in names)
    if high - low > SAME_HEIGHT and not in_one_layer:
        listed = ", ".join(f"{name} at {heights[name]:.3f} m" for name in names)
        raise BadInput(f"the robot {model.name!r} has several base laser candidates at different "
                       f"heights ({listed}); name one with --laser / \"laser\"",
                       code="ambiguous_laser",
                       details={"candidates": {n: heights[n] for n in names}, "considered": listing})
    chosen = names[0]
    warnings = ()
    if len(names) > 1:
        where = (f"at {heights[chosen]:.3f} m" if high - low <= SAME_HEIGHT
                 else f"from {low:.3f} to {high:.3f} m, in one voxel layer of the environment")
        warnings = (f"several laser candidates {where} ({', '.join(names)}); chose {chosen!r}, "
                    "the first by name",)
    final = tuple(candidate if candidate.link == chosen or not candidate.taken else
                  LaserCandidate(candidate.link, candidate.height, False,
                                 f"{candidate.reason}; {chosen!r} was chosen, the first by name at "
                                 "the same height" if high - low <= SAME_HEIGHT else
                                 f"{candidate.reason}; in the same voxel layer as {chosen!r}, chosen first by name")
                  for candidate in considered)
    return LaserChoice(chosen, heights[chosen], warnings, final)


def find_link(model: RobotModel, name_or_iri: str) -> str:
    """The link a request names: by URDF name, by IRI, or by name without a ``${...}`` prefix.

    Raises
    ------
    BadInput
        No such link (the message lists the laser candidates).
    """
    if name_or_iri in model.links:
        return name_or_iri
    for name, link in model.links.items():
        if link.iri == name_or_iri:
            return name
    loose = [name for name in model.links if _NAMESPACE_PREFIX.sub("", name) == name_or_iri]
    if len(loose) == 1:
        return loose[0]
    candidates = ", ".join(laser_candidates(model)) or "none"
    raise BadInput(f"the robot has no link {name_or_iri!r} (laser candidates: {candidates})",
                   code="unknown_laser")
