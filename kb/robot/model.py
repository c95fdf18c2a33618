"""The robot model every description is read into: links, joints, collision shapes.

URDF (:mod:`kb.robot.urdf`) and SRDL (:mod:`kb.robot.srdl`) both produce a :class:`RobotModel`;
:mod:`kb.robot.kinematics` computes poses and boxes from it. Conventions, written once:

- lengths in metres, angles in radians;
- a joint's ``origin`` is the 4x4 homogeneous transform from its parent link's frame to
  the joint frame (= its child link's frame at position 0), as URDF's ``<origin>``;
- a shape's ``origin`` places it in its link's frame; its ``box_min``/``box_max`` are its
  axis-aligned box in its own frame, or ``None`` when unknown (a mesh file not found);
  a mesh's ``points`` are its distinct vertices in that frame, scaled, when they were read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kb.errors import BadInput

#: URDF joint types; the SRDL classes map onto them (:mod:`kb.robot.srdl`).
JOINT_TYPES = ("fixed", "revolute", "continuous", "prismatic", "floating", "planar")
#: Joint types whose position is one number a request may set.
MOVABLE_TYPES = ("revolute", "continuous", "prismatic")
#: The largest magnitude of any number of a description (a length in metres, an angle in
#: radians, a scale): 1 km. A robot is a few metres; 1e308 m would put its laser nowhere a map is.
MAX_MAGNITUDE = 1000.0


def description_number(text: object, where: str, code: str) -> float:
    """``text`` as a finite number within :data:`MAX_MAGNITUDE`.

    Raises
    ------
    BadInput
        (with ``code``, naming ``where``) not a number, not finite, or beyond 1 km.
    """
    try:
        number = float(text)
    except (TypeError, ValueError):
        raise BadInput(f"{where} is not a number: {text!r}", code=code) from None
    if not math.isfinite(number):
        raise BadInput(f"{where} is not finite: {text!r}", code=code)
    if abs(number) > MAX_MAGNITUDE:
        raise BadInput(f"{where} is {text!r}, beyond {MAX_MAGNITUDE:g} (1 km, or 1000 rad): no part "
                       "of a robot is that large", code=code)
    return number


@dataclass
class Shape:
    """One collision geometry of a link.

    ``kind`` is ``box``, ``cylinder``, ``sphere`` or ``mesh``; ``size`` holds what URDF
    gives (box: x y z; cylinder: radius, length; sphere: radius; mesh: scale x y z).
    """

    kind: str
    origin: np.ndarray
    size: tuple[float, ...] = ()
    mesh: str | None = None
    box_min: np.ndarray | None = None
    box_max: np.ndarray | None = None
    iri: str | None = None
    #: A mesh's vertices in the shape's frame, metres, ``(N, 3)``; ``None`` if not read.
    points: np.ndarray | None = None


#: What a link's sensor evidence says it is (:attr:`Link.sensor`): a planar laser scanner,
#: a range sensor (sonar, infrared, time of flight: one distance, never a base laser), or
#: a depth camera (whose virtual laser frame stands in only where no real scanner exists).
SENSOR_KINDS = ("scanner", "range", "depth_camera")


@dataclass
class Link:
    name: str
    shapes: list[Shape] = field(default_factory=list)
    #: Evidence that this link is a laser scanner (an SRDL laser class, a Gazebo ray sensor).
    is_laser: bool = False
    iri: str | None = None
    #: One of :data:`SENSOR_KINDS` when a sensor element or class says so, else ``None``.
    sensor: str | None = None
    #: What the evidence is, for the candidate list ("Gazebo ray sensor, 360 samples over 360°").
    sensor_note: str = ""


@dataclass
class Joint:
    name: str
    type: str
    parent: str
    child: str
    #: Parent link frame -> joint frame, 4x4; ``None`` if the description gives no pose.
    origin: np.ndarray | None
    axis: np.ndarray | None = None
    lower: float | None = None
    upper: float | None = None
    mimic: str | None = None
    mimic_multiplier: float = 1.0
    mimic_offset: float = 0.0
    iri: str | None = None


@dataclass
class RobotModel:
    """A robot's kinematic tree, validated: one root, no cycle, every joint's links exist.

    ``srdl`` holds the robot's SRDL as triples (the description as it will be stored,
    IRIs normalised); ``robot_iri`` is its robot individual.
    """

    name: str
    links: dict[str, Link]
    joints: dict[str, Joint]
    root: str = ""
    robot_iri: str = ""
    srdl: list = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: child link name -> the joint that carries it
    parent_joint: dict[str, str] = field(default_factory=dict)
    #: link name -> names of the joints leaving it, in document order
    child_joints: dict[str, list[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.root = check_tree(self.links, self.joints)
        self.parent_joint = {joint.child: joint.name for joint in self.joints.values()}
        self.child_joints = {name: [] for name in self.links}
        for joint in self.joints.values():
            self.child_joints[joint.parent].append(joint.name)

    def chain(self, link: str) -> list[Joint]:
        """The joints from the root to ``link``, root first."""
        joints = []
        while link in self.parent_joint:
            joint = self.joints[self.parent_joint[link]]
            joints.append(joint)
            link = joint.parent
        return joints[::-1]

    def link_by_iri(self, iri: str) -> Link | None:
        return next((link for link in self.links.values() if link.iri == iri), None)


def check_tree(links: dict[str, Link], joints: dict[str, Joint]) -> str:
    """Check that ``joints`` join ``links`` into one tree; return the root link's name.

    Raises
    ------
    BadInput
        No link; a joint naming a missing link; a link with two parent joints; no root
        (a cycle), several roots, or links in a cycle apart from the tree. The first
        problem :func:`tree_problems` finds is the message; ``details["problem"]`` is its
        kind, and ``details["problems"]`` lists every problem found (kind, message, links, joints).
    """
    if not links:
        raise BadInput("the robot has no link", code="bad_robot")
    root, problems = tree_problems(links, joints)
    if problems:
        first = problems[0]
        everything = [{"problem": p.kind, "message": p.message, "links": list(p.links),
                       "joints": list(p.joints)} for p in problems]
        raise BadInput(first.message, code="bad_robot",
                       details={**everything[0], "problems": everything})
    return root


@dataclass(frozen=True)
class TreeProblem:
    """One way a robot's joints fail to make a tree.

    ``kind`` is ``missing-link`` (a joint names a link the robot does not have),
    ``two-parents`` (a link is the child of two joints), ``self-loop`` (a joint joins a
    link to itself), ``no-root`` (every link has a parent: a cycle), ``several-roots`` or
    ``cycle`` (links in a cycle apart from the tree). ``links`` and ``joints`` name the
    links and joints concerned.
    """

    kind: str
    message: str
    links: tuple[str, ...] = ()
    joints: tuple[str, ...] = ()


def tree_problems(links: dict[str, Link], joints: dict[str, Joint]) -> tuple[str | None, list[TreeProblem]]:
    """Every way ``joints`` fail to join ``links`` into one tree, and the root if there is one.

    A joint with a problem of its own (a missing link, a second parent, a self-loop) is
    left out of the rest of the analysis, so one mistake is reported once. The root is
    ``None`` unless exactly one link has no parent.
    """
    problems: list[TreeProblem] = []
    parents: dict[str, str] = {}
    children: dict[str, list[str]] = {}
    for joint in joints.values():
        missing = [(role, link) for role, link in (("parent", joint.parent), ("child", joint.child))
                   if link not in links]
        if missing:
            role, link = missing[0]
            problems.append(TreeProblem(
                "missing-link", f"joint {joint.name!r} names {role} link {link!r}, which the robot "
                "does not have", (link,), (joint.name,)))
            continue
        if joint.child in parents:
            problems.append(TreeProblem(
                "two-parents", f"link {joint.child!r} has two parent joints, {parents[joint.child]!r} "
                f"and {joint.name!r}; a robot is a tree", (joint.child,), (parents[joint.child], joint.name)))
            continue
        if joint.parent == joint.child:
            problems.append(TreeProblem(
                "self-loop", f"joint {joint.name!r} joins link {joint.child!r} to itself (a cycle)",
                (joint.child,), (joint.name,)))
            continue
        parents[joint.child] = joint.name
        children.setdefault(joint.parent, []).append(joint.child)
    roots = [name for name in links if name not in parents]
    if not roots:
        problems.append(TreeProblem("no-root", "the robot has no root link: its joints form a cycle",
                                    tuple(links), tuple(parents.values())))
        return None, problems
    if len(roots) > 1:
        problems.append(TreeProblem(
            "several-roots", f"the robot has {len(roots)} root links ({', '.join(roots[:10])}); "
            "a robot has exactly one, joined to every other link by joints", tuple(roots)))
    # Each link has at most one parent, so a link no root reaches must lie on a cycle.
    reached = set(roots)
    frontier = list(roots)
    while frontier:
        for child in children.get(frontier.pop(), ()):
            reached.add(child)
            frontier.append(child)
    cyclic = sorted(name for name in links if name not in reached)
    if cyclic:
        problems.append(TreeProblem(
            "cycle", f"the joints form a cycle through link(s) {', '.join(cyclic[:10])}",
            tuple(cyclic), tuple(parents[name] for name in cyclic)))
    return (roots[0] if len(roots) == 1 else None), problems


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's rotation: R = Rz(yaw) · Ry(pitch) · Rx(roll) (fixed axes x, y, z).

    KnowRob's old Java URDF2SRDL multiplied the other way round, which is wrong.
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def transform(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The 4x4 transform of a URDF ``<origin xyz rpy>``."""
    matrix = np.eye(4)
    matrix[:3, :3] = rpy_matrix(*rpy)
    matrix[:3, 3] = xyz
    return matrix


def shape_box(kind: str, size: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """The box of a primitive in its own frame (URDF: centred on the origin, cylinders along z)."""
    if kind == "box":
        half = np.abs(np.asarray(size, dtype=float)) / 2
        return -half, half
    if kind == "cylinder":
        radius, length = size
        half = np.array([radius, radius, length / 2])
        return -half, half
    if kind == "sphere":
        (radius,) = size
        half = np.array([radius, radius, radius])
        return -half, half
    return None
