"""Small robots the service tests make themselves: a base, a laser at a chosen height, a mast."""

from __future__ import annotations


def mobile_robot_urdf(name: str, laser_height: float, top: float) -> bytes:
    """A URDF whose base laser sits ``laser_height`` m above the floor and whose body reaches ``top`` m."""
    mast = top - 0.1
    return f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base_footprint"/>
  <link name="base_link">
    <collision><origin xyz="0 0 0.05"/><geometry><box size="0.4 0.4 0.1"/></geometry></collision>
  </link>
  <link name="base_laser_link">
    <collision><geometry><box size="0.04 0.04 0.04"/></geometry></collision>
  </link>
  <link name="mast_link">
    <collision><origin xyz="0 0 {mast / 2}"/><geometry><box size="0.1 0.1 {mast}"/></geometry></collision>
  </link>
  <joint name="base_joint" type="fixed">
    <parent link="base_footprint"/><child link="base_link"/>
  </joint>
  <joint name="base_laser_joint" type="fixed">
    <parent link="base_link"/><child link="base_laser_link"/><origin xyz="0.15 0 {laser_height}"/>
  </joint>
  <joint name="mast_joint" type="fixed">
    <parent link="base_link"/><child link="mast_link"/><origin xyz="0 0 0.1"/>
  </joint>
</robot>
""".encode()
