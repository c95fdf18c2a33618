"""Description packages the tests make: ZIPs, a xacro robot of the project's own, meshes.

:func:`write_mast_robot` writes a package whose top xacro includes macro files for the
base, the laser mount and the mast, with a Collada mesh whose answer is worked out on
paper (see :data:`MAST_BOX`).
"""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path

import numpy as np


def zip_of(files: dict[str, bytes], *, compression=zipfile.ZIP_DEFLATED) -> bytes:
    """A ZIP holding ``files`` (path -> bytes)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, data in files.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def folder_files(folder: Path, prefix: str) -> dict[str, bytes]:
    """Every file under ``folder`` as ZIP paths under ``prefix``."""
    return {f"{prefix}/{path.relative_to(folder).as_posix()}": path.read_bytes()
            for path in sorted(Path(folder).rglob("*")) if path.is_file()}


def pr2_package_zip(shared_file) -> bytes:
    """``pr2.urdf`` in a ``pr2_description`` package with the STL meshes it names."""
    meshes = shared_file("urdf/pr2_moveit/urdf/meshes")
    files = {"pr2_description/urdf/pr2.urdf": shared_file("urdf/pr2.urdf").read_bytes()}
    files.update(folder_files(meshes, "pr2_description/meshes"))
    return zip_of(files)


def collada(unit_meter: float, node_matrix: np.ndarray, vertices: np.ndarray) -> bytes:
    """A Collada 1.4.1 document: one triangle mesh of ``vertices`` (3 per triangle) in one
    node placed by ``node_matrix`` (4x4), in units of ``unit_meter`` metres."""
    count = len(vertices)
    positions = " ".join(f"{v:.9g}" for v in np.asarray(vertices, dtype=float).reshape(-1))
    matrix = " ".join(f"{v:.9g}" for v in np.asarray(node_matrix, dtype=float).reshape(-1))
    indices = " ".join(str(i) for i in range(count))
    return f"""<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit meter="{unit_meter}" name="custom"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries>
    <geometry id="body" name="body"><mesh>
      <source id="body-positions">
        <float_array id="body-positions-array" count="{3 * count}">{positions}</float_array>
        <technique_common><accessor source="#body-positions-array" count="{count}" stride="3">
          <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
        </accessor></technique_common>
      </source>
      <vertices id="body-vertices"><input semantic="POSITION" source="#body-positions"/></vertices>
      <triangles count="{count // 3}"><input semantic="VERTEX" source="#body-vertices" offset="0"/>
        <p>{indices}</p></triangles>
    </mesh></geometry>
  </library_geometries>
  <library_visual_scenes>
    <visual_scene id="scene"><node id="placed" name="placed"><matrix>{matrix}</matrix>
      <instance_geometry url="#body"/></node></visual_scene>
  </library_visual_scenes>
  <scene><instance_visual_scene url="#scene"/></scene>
</COLLADA>
""".encode()


def binary_stl(triangles: np.ndarray) -> bytes:
    """A binary STL of ``triangles`` (N x 3 x 3)."""
    triangles = np.asarray(triangles, dtype="<f4").reshape(-1, 3, 3)
    parts = [b"\0" * 80, struct.pack("<I", len(triangles))]
    for triangle in triangles:
        parts.append(struct.pack("<3f", 0, 0, 1) + triangle.tobytes() + b"\0\0")
    return b"".join(parts)


#: The mast's Collada mesh: triangles over the corners of a 30 x 20 x 100 (cm) box, x from 0...
_MAST_CORNERS = np.array([[x, y, z] for x in (0, 30) for y in (-10, 10) for z in (0, 100)], dtype=float)
#: ... placed by its node 5 cm up (in the file's centimetres) and rotated 90 degrees about z.
MAST_NODE = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 5], [0, 0, 0, 1]], dtype=float)
#: The laser height: base_link at 0.1, mount 0.15 above it, laser 0.05 above the mount.
MAST_LASER_HEIGHT = 0.30
#: The robot's box, worked out on paper: the base box 0.6 x 0.4 x 0.2 centred 0.1 above
#: base_link (0.1 up): x +-0.3, y +-0.2, z 0.1 .. 0.3; the mast on the mast joint (0.1 + 0.2
#: up, x -0.2), its mesh in 0.01 m units, turned by its node (x -> y) and 0.05 up:
#: x -0.3 .. -0.1, y 0 .. 0.3, z 0.35 .. 1.35. Without the node's turn y would end at 0.2,
#: without the unit z at 105 m.
MAST_BOX = ((-0.3, -0.2, 0.0), (0.3, 0.3, 1.35))


def write_mast_robot(folder: Path, package: str = "mast_robot_description") -> Path:
    """Write the project's own xacro package into ``folder``; return the package's folder.

    ``urdf/robot.urdf.xacro`` includes ``urdf/base.xacro``, ``urdf/laser_mount.xacro`` and
    ``urdf/mast.xacro`` through ``$(find PACKAGE)``; the mast's collision geometry is
    ``meshes/mast.dae`` (centimetres, a node transform).
    """
    root = Path(folder) / package
    (root / "urdf").mkdir(parents=True)
    (root / "meshes").mkdir()
    (root / "package.xml").write_text(f'<?xml version="1.0"?>\n<package format="2"><name>{package}</name>'
                                      '<version>0.1.0</version><description>test</description>'
                                      '<maintainer email="a@b.c">t</maintainer><license>BSD</license></package>\n')
    triangles = _MAST_CORNERS[[0, 1, 2, 3, 4, 5, 6, 7, 0, 2, 4, 6, 1, 3, 5, 7, 0, 4]][:18]
    (root / "meshes" / "mast.dae").write_bytes(collada(0.01, MAST_NODE, triangles))
    xmlns = 'xmlns:xacro="http://www.ros.org/wiki/xacro"'
    (root / "urdf" / "base.xacro").write_text(f'''<?xml version="1.0"?>
<robot {xmlns}>
  <xacro:property name="base_height" value="0.2"/>
  <xacro:macro name="base" params="length width">
    <link name="base_footprint"/>
    <link name="base_link">
      <collision><origin xyz="0 0 ${{base_height / 2}}"/>
        <geometry><box size="${{length}} ${{width}} ${{base_height}}"/></geometry></collision>
    </link>
    <joint name="base_joint" type="fixed"><parent link="base_footprint"/><child link="base_link"/>
      <origin xyz="0 0 0.1"/></joint>
  </xacro:macro>
</robot>
''')
    (root / "urdf" / "laser_mount.xacro").write_text(f'''<?xml version="1.0"?>
<robot {xmlns}>
  <xacro:macro name="laser_mount" params="parent height">
    <link name="laser_mount"/>
    <joint name="laser_mount_joint" type="fixed"><parent link="${{parent}}"/><child link="laser_mount"/>
      <origin xyz="0.2 0 ${{height}}"/></joint>
    <link name="base_laser"/>
    <joint name="base_laser_joint" type="fixed"><parent link="laser_mount"/><child link="base_laser"/>
      <origin xyz="0 0 0.05"/></joint>
    <gazebo reference="base_laser"><sensor type="ray" name="front_scanner"><ray><scan><horizontal>
      <samples>720</samples><min_angle>-2.35</min_angle><max_angle>2.35</max_angle>
    </horizontal></scan></ray></sensor></gazebo>
  </xacro:macro>
</robot>
''')
    (root / "urdf" / "mast.xacro").write_text(f'''<?xml version="1.0"?>
<robot {xmlns}>
  <xacro:macro name="mast" params="parent">
    <link name="mast">
      <collision><geometry><mesh filename="package://{package}/meshes/mast.dae"/></geometry></collision>
    </link>
    <joint name="mast_joint" type="prismatic"><parent link="${{parent}}"/><child link="mast"/>
      <origin xyz="-0.2 0 ${{base_height}}"/><axis xyz="0 0 1"/>
      <limit lower="0" upper="0.4" effort="10" velocity="0.1"/></joint>
    <!-- Two Gazebo sonars: one ray each, never a base laser. -->
    <xacro:sonar name="sonar_front" parent="base_link" x="0.3"/>
    <xacro:sonar name="sonar_rear" parent="base_link" x="-0.3"/>
  </xacro:macro>
  <xacro:macro name="sonar" params="name parent x">
    <link name="${{name}}_range_link"/>
    <joint name="${{name}}_joint" type="fixed"><parent link="${{parent}}"/><child link="${{name}}_range_link"/>
      <origin xyz="${{x}} 0 0.15"/></joint>
    <gazebo reference="${{name}}_range_link"><sensor type="ray" name="${{name}}"><ray><scan><horizontal>
      <samples>1</samples><min_angle>0</min_angle><max_angle>0</max_angle></horizontal></scan></ray></sensor></gazebo>
  </xacro:macro>
</robot>
''')
    (root / "urdf" / "robot.urdf.xacro").write_text(f'''<?xml version="1.0"?>
<robot name="mast_robot" {xmlns}>
  <xacro:arg name="length" default="0.6"/>
  <xacro:include filename="$(find {package})/urdf/base.xacro"/>
  <xacro:include filename="$(find {package})/urdf/laser_mount.xacro"/>
  <xacro:include filename="$(find {package})/urdf/mast.xacro"/>
  <xacro:base length="$(arg length)" width="0.4"/>
  <xacro:laser_mount parent="base_link" height="0.15"/>
  <xacro:mast parent="base_link"/>
</robot>
''')
    return root
