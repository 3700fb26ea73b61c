"""``gipipe preview``: an overview picture of what gipipe understood of a stage (pyvista).

The picture is taken from *outside* the stage camera (behind it, above, and to the side), far
enough back that the scene's bounds and the camera's frustum are both inside it (`_view`), so a
camera far from the geometry, or geometry far outside the frustum, still shows. It shows:

- the world-space triangles of `Scene.triangles()`, each in its material's diffuse colour;
  ordinary single-sided triangles are back-face culled, which gives a cut-away view into
  interiors (highlighted and double-sided triangles are always drawn);
- **orange**: single-sided triangles whose front faces away from the stage camera (the camera
  sees their back: usually a wall wound the wrong way);
- **magenta**: triangles whose shading normals point against their geometric normal (flipped
  normals, or a winding that disagrees with the authored normals);
- the stage camera's frustum (white lines, from the eye to a distance of half the scene
  diagonal, or the far clipping plane when nearer);
- every light as a gizmo: point and sphere lights as yellow spheres, rect and disk lights as
  their outline with an arrow along the emission axis, distant lights as an arrow travelling
  along the light direction into the scene, a dome light as a faint wireframe sphere around it,
  emissive meshes drawn bright yellow;
- with ``--probes``, a probe grid (`gipipe.backends.probeview.ProbeView`, from the registered
  backend that declares ``probe_view``): each valid probe a small sphere whose every point shows
  the probe's irradiance E(n) at that point's normal, as a white Lambertian sphere lit by it would
  look (E / pi, one exposure for the whole grid: the brightest probe's mean at 0.8), so the light
  a probe holds and where it comes from read at a glance; each invalid probe (inside geometry,
  filled from its neighbours) a red cross.

Off-screen through EGL (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` unless the user chose
another window class), so no X server is needed.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import GipipeError
from gipipe.scene import load_stage

BACK_FACING_RGB = (1.0, 0.55, 0.0)   # orange
FLIPPED_RGB = (1.0, 0.0, 1.0)        # magenta
EMITTER_RGB = (1.0, 0.95, 0.3)
BACKGROUND_RGB = (0.12, 0.12, 0.14)
PROBE_INVALID_RGB = (1.0, 0.1, 0.1)  # red: the crosses of invalid probes
# A probe sphere's radius, in nearest-neighbour probe distances: neighbours never touch, and at
# the default 8 probes along the longest axis a sphere is still several pixels wide.
PROBE_RADIUS_SPACINGS = 0.15
PROBE_DISPLAY_WHITE = 0.8           # display value of the brightest valid probe's mean shading
PROBE_SPHERE_RINGS, PROBE_SPHERE_SEGMENTS = 8, 16


def classify_triangles(scene) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle (T,) bool: (back-facing as seen by the stage camera, flipped normals).

    Back-facing is only reported for single-sided triangles the camera can see: not those
    wholly nearer than its near clipping plane (a ceiling the near plane cuts away in a
    cut-away view). For an orthographic camera the view direction is the camera's -Z axis.
    """
    tri = scene.triangles()
    p = tri.positions.reshape(-1, 3, 3)
    geometric = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    shading = tri.normals.reshape(-1, 3, 3).astype(np.float64).sum(axis=1)
    flipped = np.einsum("ij,ij->i", geometric, shading) < 0
    back = np.zeros(len(p), bool)
    cam = scene.camera
    if cam is not None:
        centre = p.mean(axis=1)
        if cam.projection == "perspective":
            to_eye = cam.position - centre
        else:
            to_eye = np.broadcast_to(cam.camera_to_world[:3, 2], centre.shape)
        world_to_camera = np.linalg.inv(cam.camera_to_world)
        depth = -(p @ world_to_camera[:3, :3].T + world_to_camera[:3, 3])[..., 2]   # (T, 3)
        clipped = np.all(depth < cam.near, axis=1)
        back = (np.einsum("ij,ij->i", geometric, to_eye) < 0) & ~tri.double_sided & ~clipped
    return back, flipped


def _frustum_lines(cam, distance: float) -> np.ndarray:
    """(n, 2, 3) world-space segments outlining the camera frustum out to ``distance``."""
    left, right, bottom, top = cam.window
    m = cam.camera_to_world
    corners_2d = [(left, bottom), (right, bottom), (right, top), (left, top)]
    if cam.projection == "perspective":
        near = [np.array([x, y, -1.0]) * cam.near for x, y in corners_2d]
        far = [np.array([x, y, -1.0]) * distance for x, y in corners_2d]
        eye = [np.zeros(3)] * 4
    else:
        near = [np.array([x, y, -cam.near]) for x, y in corners_2d]
        far = [np.array([x, y, -distance]) for x, y in corners_2d]
        eye = near
    segs = []
    for i in range(4):
        j = (i + 1) % 4
        segs += [(eye[i], far[i]), (far[i], far[j]), (near[i], near[j])]
    pts = np.array(segs)
    return pts @ m[:3, :3].T + m[:3, 3]


OVERVIEW_VIEW_ANGLE_DEG = 30.0   # VTK's default vertical view angle, set explicitly
OVERVIEW_MARGIN = 1.08           # the framed points stay this much inside the picture's edges


def _view_direction(scene, diagonal: float) -> tuple[np.ndarray, np.ndarray]:
    """(unit direction from the focus to the overview's eye, up): behind the stage camera,
    above it and to its side (a 3/4 view of the bounds without a camera)."""
    up = np.array([0.0, 0.0, 1.0]) if scene.up_axis == "Z" else np.array([0.0, 1.0, 0.0])
    cam = scene.camera
    if cam is not None:
        back = cam.camera_to_world[:3, 2] / np.linalg.norm(cam.camera_to_world[:3, 2])
        side = cam.camera_to_world[:3, 0] / np.linalg.norm(cam.camera_to_world[:3, 0])
    else:
        back, side = np.array([1.0, 0.0, 1.0]), np.zeros(3)
    direction = back + 0.6 * up + 0.5 * side
    if np.linalg.norm(np.cross(direction, up)) < 1e-6 * np.linalg.norm(direction):
        direction = direction + 0.1 * (side if side.any() else np.array([1.0, 0.0, 0.0]))
    return direction / np.linalg.norm(direction), up


def framed_points(scene, diagonal: float) -> np.ndarray:
    """(n, 3) world points the overview must show: the corners of the bounds, and with a
    camera its eye and its frustum's segment ends (`_frustum_lines` at `_frustum_reach`)."""
    lo, hi = np.asarray(scene.bounds, np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    if scene.camera is None:
        return corners
    cam = scene.camera
    segs = _frustum_lines(cam, _frustum_reach(scene, diagonal)).reshape(-1, 3)
    return np.vstack([corners, segs, cam.position[None]])


def _frustum_reach(scene, diagonal: float) -> float:
    cam = scene.camera
    centre = scene.bounds.mean(axis=0)
    return min(cam.far, 0.5 * diagonal + float(np.linalg.norm(cam.position - centre)))


def _view(scene, diagonal: float, aspect: float = 4 / 3):
    """(eye, focus, up) of the overview: from `_view_direction`, far enough back that every
    `framed_points` point is inside a pinhole view of `OVERVIEW_VIEW_ANGLE_DEG` (vertical)
    at ``aspect`` = width / height: the geometry and the frustum both."""
    points = framed_points(scene, diagonal)
    focus = 0.5 * (points.min(axis=0) + points.max(axis=0))
    direction, up = _view_direction(scene, diagonal)
    right = np.cross(up, direction)
    right /= np.linalg.norm(right)
    true_up = np.cross(direction, right)
    rel = points - focus
    x, y, z = rel @ right, rel @ true_up, rel @ direction   # z: towards the eye
    tan_v = math.tan(math.radians(OVERVIEW_VIEW_ANGLE_DEG) / 2) / OVERVIEW_MARGIN
    tan_h = tan_v * aspect
    distance = float(np.max(np.maximum(z + np.abs(x) / tan_h, z + np.abs(y) / tan_v)))
    distance = max(distance, 1e-6 * max(diagonal, 1e-30))
    return focus + direction * distance, focus, up


# --------------------------------------------------------------------------------------------
# Probe grids
# --------------------------------------------------------------------------------------------

def unit_sphere(rings: int = PROBE_SPHERE_RINGS,
                segments: int = PROBE_SPHERE_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """((v, 3) float64 points on the unit sphere, which are also their normals; (t, 3) int
    triangles, counter-clockwise seen from outside): a latitude-longitude sphere."""
    theta = np.linspace(0.0, math.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring_points = np.stack([np.sin(t) * np.cos(p), np.cos(t), -np.sin(t) * np.sin(p)], -1)
    points = np.vstack([[0.0, 1.0, 0.0], ring_points.reshape(-1, 3), [0.0, -1.0, 0.0]])
    south = len(points) - 1

    def at(ring, segment):
        return 1 + ring * segments + segment % segments

    triangles = []
    for j in range(segments):
        triangles.append((0, at(0, j), at(0, j + 1)))
        triangles.append((south, at(rings - 2, j + 1), at(rings - 2, j)))
        for i in range(rings - 2):
            a, b, c, d = at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)
            triangles += [(a, b, c), (a, c, d)]
    return points, np.asarray(triangles, np.int64)


def probe_spacing(positions: np.ndarray) -> float | None:
    """The smallest distance between two distinct probes (world units); None for fewer than
    two distinct positions."""
    from scipy.spatial import cKDTree

    unique = np.unique(np.asarray(positions, np.float64), axis=0)
    if len(unique) < 2:
        return None
    distance, _ = cKDTree(unique).query(unique, k=2)
    return float(distance[:, 1].min())


def _srgb_bytes(linear: np.ndarray) -> np.ndarray:
    """Display values in [0, 1] (linear) -> sRGB-encoded uint8."""
    x = np.clip(linear, 0.0, 1.0)
    encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(encoded * 255).astype(np.uint8)


@dataclass(frozen=True)
class ProbeGlyphs:
    """What the preview draws of a `ProbeView`, in world units.

    sphere_points (m * v, 3) and sphere_triangles (m * t, 3): one sphere per valid probe;
    sphere_rgb (m * v, 3) uint8: each point's shading (module doc); crosses (k, 3, 2, 3): three
    axis segments per invalid probe; radius: the spheres' radius; exposure: the factor from
    E / pi to display values."""

    sphere_points: np.ndarray
    sphere_triangles: np.ndarray
    sphere_rgb: np.ndarray
    crosses: np.ndarray
    radius: float
    exposure: float


def probe_glyphs(view, radius: float | None = None, diagonal: float = 1.0) -> ProbeGlyphs:
    """The spheres and crosses of ``view`` (a `gipipe.backends.probeview.ProbeView`). radius:
    world units (default `PROBE_RADIUS_SPACINGS` nearest-neighbour distances, or 1 % of
    ``diagonal`` for a single probe). Each sphere point shows exposure * E(n) / pi at its
    normal n, sRGB-encoded; exposure puts the brightest valid probe's mean at
    `PROBE_DISPLAY_WHITE` (1 when every valid probe is black)."""
    if radius is None:
        spacing = probe_spacing(view.positions)
        radius = PROBE_RADIUS_SPACINGS * spacing if spacing else 0.01 * diagonal
    normals, triangles = unit_sphere()
    valid = np.flatnonzero(view.valid)
    shading = np.maximum(view.irradiance(normals, valid), 0.0) / math.pi     # (m, v, 3)
    brightest = float(shading.mean(axis=(1, 2)).max()) if len(valid) else 0.0
    exposure = PROBE_DISPLAY_WHITE / brightest if brightest > 0 else 1.0
    points = view.positions[valid, None, :] + radius * normals[None]
    offsets = (np.arange(len(valid)) * len(normals))[:, None, None]
    axes = np.eye(3)[None, :, None, :] * np.array([-1.5, 1.5])[None, None, :, None] * radius
    crosses = view.positions[~view.valid][:, None, None, :] + axes
    return ProbeGlyphs(points.reshape(-1, 3), (triangles[None] + offsets).reshape(-1, 3),
                       _srgb_bytes(shading * exposure).reshape(-1, 3), crosses, float(radius),
                       exposure)


def probes_of(scene):
    """The `ProbeView` of the first registered backend (by name) that declares ``probe_view``,
    with its default preset's settings for ``scene``; `GipipeError` when none does."""

    for name in sorted(available_backends()):
        try:
            backend = get_backend(name)
        except GipipeError:
            continue
        if callable(getattr(backend, "probe_view", None)):
            backend.check_available()
            return backend.probe_view(scene, backend.settings_for("default", scene))
    raise GipipeError(f"{scene.path or scene.name}: --probes: no registered backend bakes a "
                      "probe grid (one that declares probe_view)")


def _draw_probes(plotter, view, centre: np.ndarray, diagonal: float) -> str:
    """Add ``view``'s spheres and crosses (recentred on ``centre``) to a pyvista plotter; the
    caption's words for them."""
    import pyvista as pv

    glyphs = probe_glyphs(view, diagonal=diagonal)
    if len(glyphs.sphere_points):
        faces = np.column_stack([np.full(len(glyphs.sphere_triangles), 3),
                                 glyphs.sphere_triangles]).ravel()
        spheres = pv.PolyData((glyphs.sphere_points - centre).astype(np.float32), faces)
        spheres.point_data["rgb"] = glyphs.sphere_rgb
        # Unlit: the colour is the probe's irradiance itself, not a shading of the sphere.
        plotter.add_mesh(spheres, scalars="rgb", rgb=True, lighting=False, show_edges=False)
    if len(glyphs.crosses):
        segments = (glyphs.crosses - centre).reshape(-1, 3).astype(np.float32)
        plotter.add_mesh(pv.line_segments_from_points(segments), color=PROBE_INVALID_RGB,
                         line_width=3)
    invalid = view.count - int(view.valid.sum())
    return f"; probes: {view.count - invalid} valid (spheres), {invalid} invalid (red crosses)"


def preview_stage(stage_path: str | os.PathLike, out: str | os.PathLike, *,
                  window_size: tuple[int, int] = (960, 720), time: float | None = None,
                  camera: str | None = None, probes=False) -> Path:
    """Write the overview PNG of a stage to ``out``; returns its path. ``probes``: True draws
    the grid of the backend that bakes one (`probes_of`), or a
    `gipipe.backends.probeview.ProbeView` to draw.

    VTK's EGL render window terminates the EGL display when it closes, which destroys every
    other EGL context in the process (gipipe's moderngl context among them), so the pyvista
    part runs in a child process of its own (the probes are baked here, before it starts).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    _check_png(out)
    if probes is True:

        probes = probes_of(load_stage(stage_path, time=time, camera=camera,
                                      require_camera=False))
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_preview_in_this_process, stage_path, out, window_size=window_size,
                           time=time, camera=camera, probes=probes or None).result()


def _check_png(out) -> Path:
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise GipipeError(f"--out {out}: expected a .png file name")
    return out


def _preview_in_this_process(stage_path: str | os.PathLike, out: str | os.PathLike, *,
                             window_size: tuple[int, int] = (960, 720), time: float | None = None,
                             camera: str | None = None, probes=None) -> Path:
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

    scene = load_stage(stage_path, time=time, camera=camera, require_camera=False)
    out = _check_png(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        import pyvista as pv
    except ImportError as exc:  # pragma: no cover - pyvista is a runtime dependency
        raise GipipeError(f"preview needs pyvista ({exc}); pip install pyvista") from None

    tri = scene.triangles()
    diagonal = scene.diagonal if scene.diagonal > 0 else 1.0
    centre = scene.bounds.mean(axis=0)
    # Recentre in float64 before VTK's float32, so far-from-origin stages stay precise.
    points = (tri.positions - centre).astype(np.float32)
    faces = np.column_stack([np.full(tri.count, 3), np.arange(3 * tri.count).reshape(-1, 3)])
    back, flipped = classify_triangles(scene)
    colours = np.array([np.clip(m.diffuse, 0, 1) if m.diffuse_texture is None
                        else np.clip(m.diffuse_texture.mean_rgb, 0, 1)
                        for m in scene.materials] or [np.full(3, 0.5)])[tri.material]
    emitter_meshes = {l.mesh_index for l in scene.lights if l.type == "mesh"}
    if emitter_meshes:
        colours[np.isin(tri.mesh, list(emitter_meshes))] = EMITTER_RGB
    colours[back] = BACK_FACING_RGB
    colours[flipped] = FLIPPED_RGB

    plotter = pv.Plotter(off_screen=True, window_size=list(window_size))
    plotter.set_background(BACKGROUND_RGB)
    poly = pv.PolyData(points, faces.ravel())
    poly.cell_data["rgb"] = (colours * 255).astype(np.uint8)
    # Ordinary single-sided triangles are back-face culled (a cut-away view into interiors);
    # double-sided and highlighted ones are always drawn, so a problem is never hidden.
    culled = ~tri.double_sided & ~back & ~flipped
    for mask, culling in ((culled, "back"), (~culled, None)):
        if mask.any():
            part = poly.extract_cells(np.flatnonzero(mask))
            plotter.add_mesh(part, scalars="rgb", rgb=True, culling=culling, show_edges=False,
                             lighting=True)

    gizmo = 0.03 * diagonal
    if scene.camera is not None:
        cam = scene.camera
        segs = _frustum_lines(cam, _frustum_reach(scene, diagonal)) - centre
        lines = pv.line_segments_from_points(segs.reshape(-1, 3).astype(np.float32))
        plotter.add_mesh(lines, color="white", line_width=2)
        plotter.add_mesh(pv.Sphere(radius=gizmo * 0.5, center=cam.position - centre),
                         color="white")
    for light in scene.lights:
        pos = np.asarray(light.position, float) - centre
        if light.type in ("point", "sphere"):
            plotter.add_mesh(pv.Sphere(radius=max(light.radius, gizmo), center=pos),
                             color=EMITTER_RGB)
        elif light.type in ("rect", "disk"):
            u, v = np.asarray(light.axis_u), np.asarray(light.axis_v)
            if light.type == "rect":
                outline = [pos - u - v, pos + u - v, pos + u + v, pos - u + v]
            else:
                ang = np.linspace(0, 2 * np.pi, 33)[:-1]
                outline = [pos + np.cos(a) * u + np.sin(a) * v for a in ang]
            ring = np.array(outline + outline[:1])
            plotter.add_mesh(pv.lines_from_points(ring), color=EMITTER_RGB, line_width=3)
            plotter.add_mesh(pv.Arrow(start=pos, direction=light.normal, scale=4 * gizmo),
                             color=EMITTER_RGB)
        elif light.type == "distant":
            direction = np.asarray(light.normal, float)
            start = -direction * 0.6 * diagonal
            plotter.add_mesh(pv.Arrow(start=start, direction=direction, scale=0.15 * diagonal),
                             color=EMITTER_RGB)
        elif light.type == "dome":
            plotter.add_mesh(pv.Sphere(radius=0.75 * diagonal, center=(0, 0, 0)),
                             style="wireframe", color=(0.4, 0.6, 1.0), opacity=0.25)

    caption = "" if probes is None else _draw_probes(plotter, probes, centre, diagonal)
    eye, focus, up = _view(scene, diagonal, window_size[0] / window_size[1])
    plotter.camera_position = [tuple(eye - centre), tuple(focus - centre), tuple(up)]
    plotter.camera.view_angle = OVERVIEW_VIEW_ANGLE_DEG
    plotter.reset_camera_clipping_range()
    plotter.add_text(f"{scene.name}: {scene.triangle_count} triangles, "
                     f"{len(scene.lights)} light(s); orange = back-facing, magenta = flipped "
                     f"normals{caption}", font_size=9, color="white")
    try:
        plotter.screenshot(str(out))
    except Exception as exc:  # no GL context at all: say so in one line
        raise GipipeError(f"preview: off-screen rendering failed ({type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:200]})") from None
    finally:
        plotter.close()
    return out
