"""Triangles of the UsdLux light shapes (sphere, rect, disk), for rasterising backends.

The AOV contract (`gipipe.backends.base`, "Light shapes") makes a sphere, rect or disk light a
real emitter: seen by the camera with its radiance in ``emission``, black (albedo 0) as a
receiver, one-sided for rect and disk (they emit along their local -Z, `gipipe.scene.lights`), and an
occluder like any other geometry for AO and shadows. The reference gets that from Mitsuba's
``sphere`` / ``rectangle`` / ``disk`` shapes (`gipipe.backends.mitsuba.translate`); the GL
G-buffer draws the triangles made here.

Every triangle winds counter-clockwise seen from its emitting side (GL's front face), and its
corner normals are the emitting direction (outward on a sphere). Tessellation: a sphere is a
``SPHERE_SEGMENTS`` x ``SPHERE_RINGS`` latitude-longitude mesh whose vertices sit on a sphere
of the *same area-equivalent* radius; a disk is a ``DISK_SEGMENTS``-gon of the disk's area.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHAPED_LIGHT_TYPES = ("sphere", "rect", "disk")
# 48 x 24 keeps the silhouette within 0.2 % of the radius; the cost (2k triangles) is nothing.
SPHERE_SEGMENTS = 48
SPHERE_RINGS = 24
DISK_SEGMENTS = 64


@dataclass(frozen=True)
class LightShape:
    """One light's triangles. positions: (3T, 3) float64 world corners; normals: (3T, 3)
    float64 unit emitting directions; radiance: (3,) W/(sr unit^2); path: the light's prim."""

    path: str
    type: str
    positions: np.ndarray
    normals: np.ndarray
    radiance: np.ndarray


def light_shapes(lights) -> list[LightShape]:
    """The `LightShape` of every sphere / rect / disk `gipipe.scene.lights.Light` with a radiance
    (treatAsPoint spheres are ``point`` lights: no shape)."""
    out = []
    for light in lights:
        if light.type not in SHAPED_LIGHT_TYPES or light.radiance is None:
            continue
        if light.type == "sphere":
            positions, normals = _sphere(np.asarray(light.position, float), float(light.radius))
        else:
            positions, normals = _planar(light)
        if len(positions):
            out.append(LightShape(light.path, light.type, positions, normals,
                                  np.asarray(light.radiance, np.float64)))
    return out


def _sphere(centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    if radius <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    theta = np.linspace(0.0, math.pi, SPHERE_RINGS + 1)
    phi = np.linspace(0.0, 2 * math.pi, SPHERE_SEGMENTS + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    grid = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], axis=-1)
    a, b = grid[:-1, :-1], grid[1:, :-1]
    c, d = grid[1:, 1:], grid[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, c], 2).reshape(-1, 3, 3),
                           np.stack([a, c, d], 2).reshape(-1, 3, 3)])
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    tris = tris[area > 1e-12]                 # the degenerate triangles at the poles
    tris = _wind_towards(tris, tris.mean(axis=1))
    # Vertices on a slightly larger sphere so the polyhedron's area is the sphere's.
    polyhedron = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]),
                                      axis=1).sum()
    grow = math.sqrt(4 * math.pi / polyhedron)
    corners = tris.reshape(-1, 3)
    return centre + radius * grow * corners, corners / np.linalg.norm(corners, axis=1, keepdims=True)


def _planar(light) -> tuple[np.ndarray, np.ndarray]:
    centre = np.asarray(light.position, float)
    u, v = np.asarray(light.axis_u, float), np.asarray(light.axis_v, float)
    normal = np.asarray(light.normal, float)
    normal = normal / max(np.linalg.norm(normal), 1e-300)
    if light.type == "rect":
        quad = [centre + u + v, centre - u + v, centre - u - v, centre + u - v]
        tris = np.array([[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]])
    else:
        n = DISK_SEGMENTS
        grow = math.sqrt((2 * math.pi / n) / math.sin(2 * math.pi / n))   # area-preserving
        angle = 2 * math.pi * np.arange(n + 1) / n
        rim = centre + grow * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v)
        tris = np.stack([np.broadcast_to(centre, (n, 3)), rim[:-1], rim[1:]], axis=1)
    tris = _wind_towards(tris, np.broadcast_to(normal, (len(tris), 3)))
    return tris.reshape(-1, 3), np.broadcast_to(normal, (3 * len(tris), 3)).copy()


def _wind_towards(tris: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Swap two corners of every triangle (t, 3, 3) whose winding normal opposes ``directions``."""
    face = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    flip = np.einsum("ij,ij->i", face, directions) < 0
    tris = tris.copy()
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris
