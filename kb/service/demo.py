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


def hospital_room_voxels() -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """Occupied and free voxels of an 8 m × 6 m × 2.5 m room, and the index of voxel [0,0,0].

    The floor is the layer just below z = 0; furniture stands on it.
    """
    nx, ny, nz = 168, 128, 52          # 8.4 m × 6.4 m × 2.6 m with the walls
    corner = (-4, -4, -1)              # voxel index of element [0, 0, 0]: x, y from -0.2 m, z from -0.05 m
    occupied = np.zeros((nx, ny, nz), dtype=bool)

    def box(x0, x1, y0, y1, z0, z1):
        """Mark the box [x0,x1)×[y0,y1)×[z0,z1) metres (room frame) occupied."""
        def index(value, axis):
            return int(round(value / RESOLUTION)) - corner[axis]
        occupied[index(x0, 0):index(x1, 0), index(y0, 1):index(y1, 1), index(z0, 2):index(z1, 2)] = True

    box(-0.2, 8.2, -0.2, 6.2, -0.05, 0.0)        # floor
    box(-0.2, 0.0, -0.2, 6.2, 0.0, 2.55)         # west wall
    box(8.0, 8.2, -0.2, 6.2, 0.0, 2.55)          # east wall
    box(-0.2, 3.5, -0.2, 0.0, 0.0, 2.55)         # south wall, west of the door
    box(4.5, 8.2, -0.2, 0.0, 0.0, 2.55)          # south wall, east of the door
    box(3.5, 4.5, -0.2, 0.0, 2.1, 2.55)          # above the door
    box(-0.2, 8.2, 6.0, 6.2, 0.0, 2.55)          # north wall
    box(0.3, 2.3, 4.6, 5.6, 0.0, 0.55)           # bed
    box(0.3, 0.5, 5.6, 5.8, 0.0, 1.0)            # bed's headboard
    for x, y in ((5.0, 2.0), (6.15, 2.0), (5.0, 2.75), (6.15, 2.75)):
        box(x, x + 0.05, y, y + 0.05, 0.0, 0.70)  # table legs
    box(5.0, 6.2, 2.0, 2.8, 0.70, 0.75)          # table top
    box(7.3, 7.9, 4.8, 5.8, 0.0, 1.8)            # cabinet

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
