"""Collision meshes: their vertices in metres, read by trimesh (pycollada for Collada).

A URDF names its collision meshes by ``package://`` IRIs or paths; :func:`read_mesh_vertices`
reads one file into its vertices in the mesh's own frame, in metres: Collada's ``<unit>``
and its node transforms applied, STL (binary or ASCII), OBJ and PLY as they are. The URDF
``scale`` is the caller's. What a mesh file can make the reader do is bounded: it is read
from bytes (never a path, so trimesh's resolver cannot open a texture or a URL beside it),
and a document declaring a DTD is refused before the XML parser sees it.

A robot's body box is the box of its meshes' vertices after each link's pose
(:func:`kb.robot.kinematics.link_extents`), which is tighter than the box of each mesh's own
box for a rotated link.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np

#: File suffix -> trimesh's file type.
MESH_TYPES = {".dae": "dae", ".stl": "stl", ".obj": "obj", ".ply": "ply"}
#: Largest mesh file read, bytes (PR2's largest collision mesh is 100 kB, TurtleBot3's 3 MB).
MAX_MESH_BYTES = 64 * 1024 * 1024


class MeshUnreadable(Exception):
    """A mesh file that cannot be read; the message says why (for the robot's warnings)."""


def read_mesh_vertices(path: Path) -> np.ndarray:
    """The vertices of the mesh in ``path``, an ``(N, 3)`` array in metres in its own frame.

    Raises
    ------
    MeshUnreadable
        An unknown format, a file too large, a Collada file with a DTD, a file the reader
        refuses, or no vertex at all, or one that is not finite.
    """
    file_type = MESH_TYPES.get(path.suffix.lower())
    if file_type is None:
        raise MeshUnreadable(f"{path.name}: not a mesh format the service reads "
                             f"({', '.join(sorted(MESH_TYPES))})")
    try:
        if path.stat().st_size > MAX_MESH_BYTES:
            raise MeshUnreadable(f"{path.name}: larger than {MAX_MESH_BYTES} bytes")
        data = path.read_bytes()
    except OSError as error:
        raise MeshUnreadable(f"{path.name}: {error.strerror}") from None
    return mesh_vertices(data, file_type, path.name)


def mesh_vertices(data: bytes, file_type: str, name: str = "mesh") -> np.ndarray:
    """:func:`read_mesh_vertices` on a file's bytes; ``file_type`` is one of :data:`MESH_TYPES`' values."""
    if file_type == "dae" and (b"<!DOCTYPE" in data or b"<!ENTITY" in data):
        raise MeshUnreadable(f"{name}: a Collada file may not declare a DTD or entities")
    import trimesh  # imported here: its import costs 0.3 s, which robots without meshes never pay

    # trimesh logs what it skips (a texture it may not load) at warning level; that is not
    # the robot's business, and the server's log is not the place for it.
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        scene = trimesh.load(io.BytesIO(data), file_type=file_type, force="scene", process=False)
    except Exception as error:  # noqa: BLE001 - any reader failure means "unreadable", said why
        raise MeshUnreadable(f"{name}: {type(error).__name__}: {str(error)[:200]}") from None
    parts = []
    for node in scene.graph.nodes_geometry:
        pose, geometry = scene.graph[node]
        vertices = np.asarray(getattr(scene.geometry[geometry], "vertices", ()), dtype=float)
        if len(vertices):
            parts.append(vertices.reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3])
    if not parts:
        raise MeshUnreadable(f"{name}: the file holds no vertex")
    vertices = np.vstack(parts)
    if scene.units:
        # Collada's <unit meter="0.0254"/>: trimesh records it and leaves the numbers alone.
        vertices = vertices * float(trimesh.units.unit_conversion(scene.units, "meters"))
    if not np.isfinite(vertices).all():
        raise MeshUnreadable(f"{name}: vertices that are not finite numbers")
    return vertices


def distinct_vertices(vertices: np.ndarray) -> np.ndarray:
    """The distinct vertices, rounded to a micrometre (a mesh repeats each vertex ~6 times)."""
    micrometres = np.round(np.asarray(vertices, dtype=float).reshape(-1, 3) * 1e6).astype(np.int64)
    # Each row's 24 bytes as one key: three times faster than np.unique(axis=0).
    keys = np.ascontiguousarray(micrometres).view(np.dtype((np.void, 24))).ravel()
    _, first = np.unique(keys, return_index=True)
    return micrometres[np.sort(first)] / 1e6
