"""Triangle meshes (STL, PLY, OBJ, OFF), read with open3d (imported only here, when a mesh is
read) into an open3d legacy ``TriangleMesh`` in metres.

A mesh file declares no unit: the caller says it (``units``: m or mm, as session.yaml's
``objects.<name>.units``). A missing file, a directory, an empty file, an unknown suffix, a
file with no triangles, NaN coordinates or coordinates beyond 1e4 m raise FileFormatError
naming the file.
"""

from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .base import MAX_ABS_COORDINATE_M, UNIT_SCALE

#: mesh file types load_mesh reads
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


def load_mesh(path, units="m"):
    """Read a triangle mesh (STL, PLY, OBJ, OFF) as an open3d legacy ``TriangleMesh`` in metres.

    path: the file; units: 'm' or 'mm', the unit of the file's coordinates. Duplicated vertices
    are merged and degenerate triangles removed; triangle and vertex normals are computed.
    Raises :class:`FileFormatError` naming the file (see the module docstring).
    """
    import open3d as o3d

    path = Path(path)
    if units not in UNIT_SCALE:
        raise FileFormatError(path, None, f"mesh units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise FileFormatError(path, None,
                              f"unknown mesh type {path.suffix!r} (expected one of {', '.join(MESH_SUFFIXES)})")
    if path.is_dir():
        raise FileFormatError(path, None, "is a directory, expected a mesh file")
    if not path.is_file():
        raise FileFormatError(path, None, "no such mesh file")
    if path.stat().st_size == 0:
        raise FileFormatError(path, None, "mesh file is empty")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise FileFormatError(path, None, f"no triangles read ({len(mesh.vertices)} vertices): "
                                          "not a triangle mesh, or a point cloud")
    V = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(V)):
        raise FileFormatError(path, None, "mesh has NaN or infinite vertex coordinates")
    V = V * UNIT_SCALE[units]
    if np.abs(V).max() > MAX_ABS_COORDINATE_M:
        raise FileFormatError(path, None, f"mesh has a vertex {np.abs(V).max():.6g} m from the origin, beyond "
                                          f"{MAX_ABS_COORDINATE_M:g} m (wrong units?)")
    F = np.asarray(mesh.triangles)
    if F.min() < 0 or F.max() >= len(V):
        raise FileFormatError(path, None, f"a triangle refers to vertex {int(F.max())} of {len(V)}")
    mesh.vertices = o3d.utility.Vector3dVector(V)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise FileFormatError(path, None, "all triangles are degenerate (zero area)")
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    return mesh
