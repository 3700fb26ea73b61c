"""Tessellate UsdGeom gprims (Cube, Sphere, Cylinder, Cone, Capsule, Plane) with pyvista.

Each gprim becomes corner-expanded triangles in the prim's own space, with USD's conventions:
Cube of edge ``size`` centred at the origin; Sphere of ``radius``; Cylinder, Cone and Capsule
along ``axis`` with ``height`` (a Cone's apex at +height/2; a Capsule's height excludes its
caps); Plane of ``width`` x ``length`` facing +``axis``. Hard edges (cube edges, cylinder caps)
get split normals (feature angle 45 degrees).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from gipipe.errors import StageError

RESOLUTION = 32  # segments around a circle; a lone sphere has 2 * 32 * 31 triangles
SAFE_SIZE = (1e-6, 1e6)  # sizes VTK's float32 tessellation handles as they are
_AXIS_ROTATION = {  # maps pyvista's construction axis (+Z after our setup) to USD's axis
    "X": np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
    "Y": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float),
    "Z": np.eye(3),
}


@lru_cache(maxsize=256)
def _tessellate(kind: str, a: float, b: float, axis: str) -> tuple[np.ndarray, np.ndarray]:
    import pyvista as pv

    z = (0.0, 0.0, 1.0)
    if kind == "Cube":
        mesh = pv.Cube(x_length=a, y_length=a, z_length=a)
    elif kind == "Sphere":
        mesh = pv.Sphere(radius=a, theta_resolution=RESOLUTION, phi_resolution=RESOLUTION)
    elif kind == "Cylinder":
        mesh = pv.Cylinder(radius=a, height=b, direction=z, resolution=RESOLUTION, capping=True)
    elif kind == "Cone":
        mesh = pv.Cone(radius=a, height=b, direction=z, resolution=RESOLUTION, capping=True)
    elif kind == "Capsule":
        mesh = pv.Capsule(radius=a, cylinder_length=b, direction=z, resolution=RESOLUTION)
    elif kind == "Plane":
        mesh = pv.Plane(i_size=a, j_size=b, direction=z, i_resolution=1, j_resolution=1)
    else:
        raise ValueError(kind)
    mesh = mesh.triangulate().clean()
    mesh = mesh.compute_normals(point_normals=True, cell_normals=False, split_vertices=True,
                                feature_angle=45.0, auto_orient_normals=kind != "Plane",
                                consistent_normals=True)
    faces = mesh.faces.reshape(-1, 4)[:, 1:]
    rot = _AXIS_ROTATION[axis]
    points = np.asarray(mesh.points, np.float64) @ rot.T
    normals = np.asarray(mesh.point_data["Normals"], np.float64) @ rot.T
    corners = faces.ravel()
    pos, nrm = points[corners], normals[corners]
    # Make the winding agree with the outward normals (USD's right-handed front faces).
    tri = pos.reshape(-1, 3, 3)
    geometric = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", geometric, nrm.reshape(-1, 3, 3).mean(axis=1)) < 0
    order = np.arange(len(corners)).reshape(-1, 3)
    order[flip] = order[flip][:, [0, 2, 1]]
    pos, nrm = pos[order.ravel()], nrm[order.ravel()]
    pos.setflags(write=False)
    nrm.setflags(write=False)
    return pos, nrm


def tessellate_gprim(prim, time, file) -> tuple[np.ndarray, np.ndarray]:
    """(positions (3T, 3) float64, normals (3T, 3) float64) of a gprim in its own space."""
    from pxr import UsdGeom

    kind = prim.GetTypeName()
    path = str(prim.GetPath())

    def attr(name, default):
        a = prim.GetAttribute(name)
        v = a.Get(time) if a else None
        return default if v is None else v

    axis = str(attr("axis", "Z"))
    if axis not in _AXIS_ROTATION:
        raise StageError(file, f"{kind} axis {axis!r} must be X, Y or Z", path)
    if kind == "Cube":
        a, b = float(attr("size", 2.0)), 0.0
    elif kind == "Sphere":
        a, b = float(attr("radius", 1.0)), 0.0
    elif kind == "Plane":
        a, b = float(attr("width", 2.0)), float(attr("length", 2.0))
    else:
        a, b = float(attr("radius", 1.0)), float(attr("height", 2.0 if kind != "Capsule" else 1.0))
    if not (np.isfinite(a) and np.isfinite(b)) or a <= 0 or b < 0 or (kind != "Cube" and
                                                                      kind != "Sphere" and b <= 0):
        raise StageError(file, f"{kind} has a non-positive or non-finite size", path)
    _ = UsdGeom  # imported for the schema registry side effect
    # VTK builds the shapes in float32: a size near its range (1e38) overflows and a tiny one
    # (1e-30) underflows. Such sizes are tessellated at unit scale and scaled in float64 (the
    # normals do not change under a uniform scale); ordinary sizes keep the direct tessellation.
    scale = max(a, b)
    if SAFE_SIZE[0] <= scale <= SAFE_SIZE[1]:
        pos, nrm = _tessellate(kind, a, b, axis)
        return pos.copy(), nrm.copy()
    pos, nrm = _tessellate(kind, a / scale, b / scale, axis)
    return pos * scale, nrm.copy()
