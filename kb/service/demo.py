"""Demo data made by the project's own code: a hospital room OctoMap and a small robot.

``roboearth serve --demo`` seeds these so that a fresh install shows the whole flow: an
environment with walls, a bed, a table and a cabinet, and a mobile robot whose base
laser sees the table's legs but not its top, which its navigation map shows.
"""

from __future__ import annotations

import numpy as np

from kb.service.environments import environment_exists, register_environment
from kb.knowledge import KnowledgeBase
from kb.mapping.octomap import octomap_from_voxels, write_bt

DEMO_ENVIRONMENT = "demo-hospital-room"
DEMO_ROBOT = "demo-rover"

RESOLUTION = 0.05  # metres per voxel


#: The room's solid parts, boxes [x0, x1) × [y0, y1) × [z0, z1) in metres (room frame).
HOSPITAL_ROOM_BOXES = (
    (-0.2, 8.2, -0.2, 6.2, -0.05, 0.0),   # floor
    (-0.2, 0.0, -0.2, 6.2, 0.0, 2.55),    # west wall
    (8.0, 8.2, -0.2, 6.2, 0.0, 2.55),     # east wall
    (-0.2, 3.5, -0.2, 0.0, 0.0, 2.55),    # south wall, west of the door
    (4.5, 8.2, -0.2, 0.0, 0.0, 2.55),     # south wall, east of the door
    (3.5, 4.5, -0.2, 0.0, 2.1, 2.55),     # above the door
    (-0.2, 8.2, 6.0, 6.2, 0.0, 2.55),     # north wall
    (0.3, 2.3, 4.6, 5.6, 0.0, 0.55),      # bed
    (0.3, 0.5, 5.6, 5.8, 0.0, 1.0),       # bed's headboard
    *((x, x + 0.05, y, y + 0.05, 0.0, 0.70)  # table legs
      for x, y in ((5.0, 2.0), (6.15, 2.0), (5.0, 2.75), (6.15, 2.75))),
    (5.0, 6.2, 2.0, 2.8, 0.70, 0.75),     # table top
    (7.3, 7.9, 4.8, 5.8, 0.0, 1.8),       # cabinet
)


def _index(value: float, axis: int, corner: tuple[int, int, int]) -> int:
    return int(round(value / RESOLUTION)) - corner[axis]


def hospital_room_scan(origin: tuple[float, float, float], yaw: float = 0.0, *,
                       azimuths: int = 180, elevations: int = 60) -> np.ndarray:
    """A synthetic 3D laser scan of the room from a sensor at ``origin`` turned by ``yaw``.

    Rays on a spherical grid (``azimuths`` × ``elevations``, elevation -75° to +75°) are
    cast against :data:`HOSPITAL_ROOM_BOXES`; each ray ends where it first meets one, and
    rays that meet none (out through the door) are dropped.

    Returns
    -------
    ndarray of float32, shape (n, 3)
        End points in the sensor's frame (metres): the pose to insert them with is
        ``origin`` and roll, pitch, yaw ``(0, 0, yaw)``.
    """
    azimuth, elevation = np.meshgrid(np.linspace(-np.pi, np.pi, azimuths, endpoint=False),
                                     np.radians(np.linspace(-75, 75, elevations)), indexing="ij")
    local = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                      np.sin(elevation)], axis=-1).reshape(-1, 3)
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    world = local @ turn.T
    boxes = np.array(HOSPITAL_ROOM_BOXES, dtype=np.float64)
    low, high = boxes[:, 0::2], boxes[:, 1::2]  # (m, 3) corners
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / world[:, None, :]
        t0 = (low[None] - np.asarray(origin)[None, None]) * inverse
        t1 = (high[None] - np.asarray(origin)[None, None]) * inverse
    near = np.nanmax(np.minimum(t0, t1), axis=2)
    far = np.nanmin(np.maximum(t0, t1), axis=2)
    hit = (far >= near) & (far > 0)
    distance = np.where(hit, np.maximum(near, 0.0), np.inf).min(axis=1)
    keep = np.isfinite(distance)
    return (local[keep] * distance[keep, None]).astype(np.float32)


def hospital_room_voxels() -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """Occupied and free voxels of an 8 m × 6 m × 2.5 m room, and the index of voxel [0,0,0].

    The floor is the layer just below z = 0; furniture stands on it.
    """
    nx, ny, nz = 168, 128, 52          # 8.4 m × 6.4 m × 2.6 m with the walls
    corner = (-4, -4, -1)              # voxel index of element [0, 0, 0]: x, y from -0.2 m, z from -0.05 m
    occupied = np.zeros((nx, ny, nz), dtype=bool)

    for x0, x1, y0, y1, z0, z1 in HOSPITAL_ROOM_BOXES:
        occupied[_index(x0, 0, corner):_index(x1, 0, corner), _index(y0, 1, corner):_index(y1, 1, corner),
                 _index(z0, 2, corner):_index(z1, 2, corner)] = True

    inside = np.zeros_like(occupied)
    inside[4:164, 4:124, 1:52] = True           # the room's air, 0 m to 2.55 m
    free = inside & ~occupied
    return occupied, free, corner


def demo_octomap_bytes() -> bytes:
    """The demo room as a real ``.bt`` file."""
    occupied, free, corner = hospital_room_voxels()
    return write_bt(octomap_from_voxels(occupied, free, RESOLUTION, corner))


DEMO_URDF = """<?xml version="1.0"?>
<robot name="demo_rover">
  <!-- A small hospital delivery robot: a round base, a laser at 0.25 m and a mast. -->
  <link name="base_footprint"/>
  <link name="base_link">
    <collision><origin xyz="0 0 0.12"/><geometry><cylinder radius="0.25" length="0.2"/></geometry></collision>
  </link>
  <link name="base_laser_link">
    <collision><geometry><box size="0.06 0.06 0.05"/></geometry></collision>
  </link>
  <link name="mast_link">
    <collision><origin xyz="0 0 0.4"/><geometry><box size="0.1 0.1 0.8"/></geometry></collision>
  </link>
  <link name="tray_link">
    <collision><geometry><box size="0.4 0.3 0.02"/></geometry></collision>
  </link>
  <joint name="base_footprint_joint" type="fixed">
    <parent link="base_footprint"/><child link="base_link"/><origin xyz="0 0 0.0"/>
  </joint>
  <joint name="base_laser_joint" type="fixed">
    <parent link="base_link"/><child link="base_laser_link"/><origin xyz="0.18 0 0.25"/>
  </joint>
  <joint name="mast_joint" type="fixed">
    <parent link="base_link"/><child link="mast_link"/><origin xyz="-0.05 0 0.22"/>
  </joint>
  <joint name="tray_lift_joint" type="prismatic">
    <parent link="mast_link"/><child link="tray_link"/><origin xyz="0 0 0.6"/>
    <axis xyz="0 0 1"/><limit lower="0" upper="0.3" effort="50" velocity="0.1"/>
  </joint>
</robot>
"""


def seed_demo(knowledge_base: KnowledgeBase) -> list[str]:
    """Register the demo environment and robot unless they are there; say what was added."""
    from kb.service.robots import register_robot, robot_exists

    added = []
    if not environment_exists(knowledge_base, DEMO_ENVIRONMENT):
        register_environment(knowledge_base, DEMO_ENVIRONMENT, octomap=demo_octomap_bytes(),
                             octomap_name="demo-hospital-room.bt", label="Demo hospital room",
                             floor_height=0.0)
        added.append(f"environment {DEMO_ENVIRONMENT}")
    if not robot_exists(knowledge_base, DEMO_ROBOT):
        register_robot(knowledge_base, DEMO_ROBOT, DEMO_URDF.encode("utf-8"), "demo_rover.urdf")
        added.append(f"robot {DEMO_ROBOT}")
    return added
