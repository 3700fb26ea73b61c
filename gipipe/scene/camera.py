"""The camera every backend shares: one window, one pixel grid, one set of matrices.

Conventions (the single owner of them; the raster and the reference both derive from here):
- Matrices are numpy float64, column-vector convention: ``p_world = camera_to_world @ [p, 1]``.
  (USD's Gf matrices are row-vector; `gipipe.scene` transposes them on read.)
- The camera's transform gives its position and orientation only, as in usd-core (GfCamera ->
  GfFrustum): a scale in it (a camera under a scaled parent) scales neither the clipping range
  nor the aperture, which stay in world units. `camera_frame` is the one owner of that rule;
  `Camera.frame` is its result and every renderer draws through it.
- View space is USD's camera space: the camera looks down -Z, +Y up, +X right.
- ``window = (left, right, bottom, top)`` is the image rectangle on the plane z = -1 for a
  perspective camera (tangent units), or in world units for an orthographic one, after the
  aperture offsets and the aspect-ratio conform policy were applied.
- Pixel (i, j), row j = 0 at the top, is the box [i, i+1] x [j, j+1]; its centre maps to
  x = left + (i + 0.5) / w * (right - left),  y = top - (j + 0.5) / h * (top - bottom).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

# GfCamera expresses apertures and focal length in tenths of a stage unit (GfCamera::APERTURE_UNIT).
APERTURE_UNIT = 0.1
CONFORM_POLICIES = ("expandAperture", "cropAperture", "adjustApertureWidth",
                    "adjustApertureHeight", "adjustPixelAspectRatio")
# Relative tolerance below which the camera axes count as equally long and orthogonal (a float32
# authored scale or rotation is exact to ~1e-7; anything larger was authored on purpose).
_DISTORTION_TOL = 1e-6


def camera_frame(camera_to_world) -> tuple[np.ndarray, str | None]:
    """The camera's rigid frame, with the meaning usd-core gives a camera transform.

    camera_to_world: (4, 4) float64, column vectors, as authored (``UsdGeom.Camera.GetCamera()
    .transform``: the prim's local-to-world, so any scale of its parents is in it).
    Returns (frame, dropped): frame (4, 4) float64, a rotation (det +1) and the translation;
    dropped is None, or one line saying what of the matrix was not used.

    The frame is GfFrustum's own (`Gf.Frustum.SetPositionAndRotationFromMatrix`, which
    `GfCamera.frustum` calls): position = the translation; orientation = the matrix made
    right-handed by negating the camera X axis if its determinant is negative, then
    orthonormalised (`GfMatrix4d::Orthonormalize`, an iterative symmetric Gram-Schmidt).
    What that means for each kind of scale (USD's meaning, so a stage renders as usd-core and
    its frustum say it does):
        uniform scale      removed; clipping range and aperture stay in world units (no warning:
                           a camera under a scaled root is ordinary authoring)
        non-uniform scale  removed along the camera axes: the image is not stretched (warned)
        shear              the orientation is the orthonormalised axes; the image is not sheared
                           (warned)
        mirror (det < 0)   the camera X axis is negated first, so the image is not mirrored
                           (warned)
    """
    from pxr import Gf

    m = np.asarray(camera_to_world, np.float64)
    frustum = Gf.Frustum()
    frustum.SetPositionAndRotationFromMatrix(Gf.Matrix4d(m.T.tolist()))
    frame = np.array(frustum.ComputeViewInverse(), np.float64).T
    frame[:3, 3] = m[:3, 3]          # exactly the authored position (no round trip)
    axes = m[:3, :3]
    lengths = np.linalg.norm(axes, axis=0)
    cosines = (axes.T @ axes) / np.outer(lengths, lengths)
    dropped = []
    if np.linalg.det(axes) < 0:
        dropped.append("a mirror (negative determinant; the camera X axis is negated, so the "
                       "image is not mirrored)")
    if np.abs(cosines - np.eye(3)).max() > _DISTORTION_TOL:
        dropped.append("a shear (the orientation is the orthonormalised axes)")
    elif lengths.max() > lengths.min() * (1.0 + _DISTORTION_TOL):
        dropped.append("a non-uniform scale (%s along the camera X, Y, Z axes; the image is not "
                       "stretched)" % ", ".join(f"{x:.6g}" for x in lengths))
    if not dropped:
        return frame, None
    return frame, ("the camera transform has " + " and ".join(dropped) + "; as in USD's "
                   "GfFrustum, only its position and orientation are used")


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera. Shapes and units in each field's comment."""

    path: str                      # prim path of the UsdGeom.Camera
    projection: str                # "perspective" | "orthographic"
    camera_to_world: np.ndarray    # (4, 4) float64, column vectors, as authored: may include
                                   # scale, shear or mirror (`frame` is what is rendered)
    window: tuple[float, float, float, float]  # (left, right, bottom, top), see module doc
    near: float                    # clipping range, view-space distance along -Z, world units
    far: float
    resolution: tuple[int, int]    # (width, height) in pixels
    focal_length: float = 50.0     # as authored (tenths of a unit), informative only

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    @cached_property
    def frame(self) -> np.ndarray:
        """(4, 4) float64 rigid camera-to-world (rotation + translation): `camera_frame`."""
        return camera_frame(self.camera_to_world)[0]

    @property
    def position(self) -> np.ndarray:
        return self.frame[:3, 3].copy()

    @property
    def view_direction(self) -> np.ndarray:
        """(3,) world unit vector the camera looks along (its -Z axis)."""
        return -self.frame[:3, 2].copy()

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) view-from-world: the exact inverse of the rigid `frame`."""
        out = np.eye(4)
        out[:3, :3] = self.frame[:3, :3].T
        out[:3, 3] = -self.frame[:3, :3].T @ self.frame[:3, 3]
        return out

    @property
    def fov_x_deg(self) -> float:
        """Full horizontal field of view of the window (perspective), degrees."""
        left, right, _, _ = self.window
        return float(np.degrees(np.arctan(right) - np.arctan(left)))

    @property
    def fov_y_deg(self) -> float:
        _, _, bottom, top = self.window
        return float(np.degrees(np.arctan(top) - np.arctan(bottom)))

    def pixel_centres_view(self) -> np.ndarray:
        """(h, w, 2) float64: window coordinates (x, y) of every pixel centre."""
        left, right, bottom, top = self.window
        w, h = self.resolution
        xs = left + (np.arange(w) + 0.5) / w * (right - left)
        ys = top - (np.arange(h) + 0.5) / h * (top - bottom)
        return np.stack(np.meshgrid(xs, ys), axis=-1)

    def primary_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space (origins, unit directions) through every pixel centre, each (h, w, 3)."""
        xy = self.pixel_centres_view()
        h, w = xy.shape[:2]
        m = self.frame
        if self.projection == "perspective":
            d_view = np.concatenate([xy, -np.ones((h, w, 1))], axis=-1)
            o = np.broadcast_to(m[:3, 3], (h, w, 3)).copy()
        else:
            d_view = np.broadcast_to([0.0, 0.0, -1.0], (h, w, 3))
            o = np.concatenate([xy, np.zeros((h, w, 1))], axis=-1) @ m[:3, :3].T + m[:3, 3]
        d = d_view @ m[:3, :3].T
        return o, d / np.linalg.norm(d, axis=-1, keepdims=True)

    def projection_matrix(self, near: float | None = None, far: float | None = None) -> np.ndarray:
        """(4, 4) OpenGL clip-from-view matrix (glFrustum / glOrtho) for this window."""
        n = self.near if near is None else near
        f = self.far if far is None else far
        left, right, bottom, top = self.window
        p = np.zeros((4, 4))
        if self.projection == "perspective":
            l, r, b, t = left * n, right * n, bottom * n, top * n
            p[0, 0] = 2 * n / (r - l)
            p[0, 2] = (r + l) / (r - l)
            p[1, 1] = 2 * n / (t - b)
            p[1, 2] = (t + b) / (t - b)
            p[2, 2] = -(f + n) / (f - n)
            p[2, 3] = -2 * f * n / (f - n)
            p[3, 2] = -1.0
        else:
            l, r, b, t = left, right, bottom, top
            p[0, 0] = 2 / (r - l)
            p[0, 3] = -(r + l) / (r - l)
            p[1, 1] = 2 / (t - b)
            p[1, 3] = -(t + b) / (t - b)
            p[2, 2] = -2 / (f - n)
            p[2, 3] = -(f + n) / (f - n)
            p[3, 3] = 1.0
        return p

    def view_matrix(self) -> np.ndarray:
        """(4, 4) view-from-world matrix (the inverse of the rigid `frame`)."""
        return self.world_to_camera

    def with_resolution(self, resolution: tuple[int, int], policy: str = "expandAperture",
                        aperture_window: tuple[float, float, float, float] | None = None) -> "Camera":
        """The same camera for another resolution (window conformed again)."""
        window = conform_window(aperture_window or self.window, resolution, policy)
        return Camera(self.path, self.projection, self.camera_to_world, window, self.near,
                      self.far, (int(resolution[0]), int(resolution[1])), self.focal_length)


def aperture_window(projection: str, focal_length: float, h_aperture: float, v_aperture: float,
                    h_offset: float = 0.0, v_offset: float = 0.0) -> tuple[float, float, float, float]:
    """The window (left, right, bottom, top) before conforming to the image aspect."""
    if projection == "perspective":
        s = 1.0 / focal_length          # tangent units on the z = -1 plane
    else:
        s = APERTURE_UNIT               # tenths of a unit -> world units
    return ((-0.5 * h_aperture + h_offset) * s, (0.5 * h_aperture + h_offset) * s,
            (-0.5 * v_aperture + v_offset) * s, (0.5 * v_aperture + v_offset) * s)


def conform_window(window, resolution, policy: str = "expandAperture"):
    """Fit the window's aspect ratio to the image's (UsdRenderSettings aspectRatioConformPolicy).

    The window keeps its centre; "expandAperture" grows the short side, "cropAperture" shrinks
    the long side, "adjustApertureWidth"/"Height" change that side only.
    "adjustPixelAspectRatio" is treated as "expandAperture" (gipipe has square pixels only).
    """
    left, right, bottom, top = window
    w, h = resolution
    image_aspect = w / h
    cx, cy = 0.5 * (left + right), 0.5 * (bottom + top)
    ww, wh = right - left, top - bottom
    if abs(ww / wh - image_aspect) > 1e-9:
        if policy in ("expandAperture", "adjustPixelAspectRatio"):
            if ww / wh > image_aspect:
                wh = ww / image_aspect
            else:
                ww = wh * image_aspect
        elif policy == "cropAperture":
            if ww / wh > image_aspect:
                ww = wh * image_aspect
            else:
                wh = ww / image_aspect
        elif policy == "adjustApertureWidth":
            ww = wh * image_aspect
        elif policy == "adjustApertureHeight":
            wh = ww / image_aspect
    return (cx - 0.5 * ww, cx + 0.5 * ww, cy - 0.5 * wh, cy + 0.5 * wh)
