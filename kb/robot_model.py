"""The robot model every description is read into: links, joints, collision shapes.

URDF (:mod:`kb.urdf`) and SRDL (:mod:`kb.srdl`) both produce a :class:`RobotModel`;
:mod:`kb.kinematics` computes poses and boxes from it. Conventions, written once:

- lengths in metres, angles in radians;
- a joint's ``origin`` is the 4x4 homogeneous transform from its parent link's frame to
  the joint frame (= its child link's frame at position 0), as URDF's ``<origin>``;
- a shape's ``origin`` places it in its link's frame; its ``box_min``/``box_max`` are its
  axis-aligned box in its own frame, or ``None`` when unknown (a mesh file not found).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kb.errors import BadInput

#: URDF joint types; the SRDL classes map onto them (:mod:`kb.srdl`).
JOINT_TYPES = ("fixed", "revolute", "continuous", "prismatic", "floating", "planar")
#: Joint types whose position is one number a request may set.
MOVABLE_TYPES = ("revolute", "continuous", "prismatic")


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


@dataclass
class Link:
    name: str
    shapes: list[Shape] = field(default_factory=list)
    #: Evidence that this link is a laser scanner (an SRDL laser class, a Gazebo ray sensor).
    is_laser: bool = False
    iri: str | None = None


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
        (a cycle), several roots, or links in a cycle apart from the tree.
    """
    if not links:
        raise BadInput("the robot has no link", code="bad_robot")
    parents: dict[str, str] = {}
    for joint in joints.values():
        for role, link in (("parent", joint.parent), ("child", joint.child)):
            if link not in links:
                raise BadInput(f"joint {joint.name!r} names {role} link {link!r}, which the robot "
                               "does not have", code="bad_robot")
        if joint.child in parents:
            raise BadInput(f"link {joint.child!r} has two parent joints, {parents[joint.child]!r} "
                           f"and {joint.name!r}; a robot is a tree", code="bad_robot")
        if joint.parent == joint.child:
            raise BadInput(f"joint {joint.name!r} joins link {joint.child!r} to itself (a cycle)",
                           code="bad_robot")
        parents[joint.child] = joint.name
    roots = [name for name in links if name not in parents]
    if not roots:
        raise BadInput("the robot has no root link: its joints form a cycle", code="bad_robot")
    if len(roots) > 1:
        raise BadInput(f"the robot has {len(roots)} root links ({', '.join(roots[:10])}); "
                       "a robot has exactly one, joined to every other link by joints",
                       code="bad_robot")
    # Each link has at most one parent and only one link has none, so a link the root does
    # not reach must lie on a cycle.
    reached = {roots[0]}
    frontier = [roots[0]]
    children: dict[str, list[str]] = {}
    for joint in joints.values():
        children.setdefault(joint.parent, []).append(joint.child)
    while frontier:
        link = frontier.pop()
        for child in children.get(link, ()):
            reached.add(child)
            frontier.append(child)
    cyclic = [name for name in links if name not in reached]
    if cyclic:
        raise BadInput(f"the joints form a cycle through link(s) {', '.join(sorted(cyclic)[:10])}",
                       code="bad_robot")
    return roots[0]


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
