"""The probe bake of the ``probes`` backend: irradiance probes on a grid, traced with Mitsuba 3.

Engines light what a lightmap cannot (everything that moves, everything without lightmap UVs)
from a grid of irradiance probes: Unity's Light Probes and Adaptive Probe Volumes, Unreal's
Volumetric Lightmaps, and DDGI (Majercik, Guertin, Nowrouzezahrai, McGuire, "Dynamic Diffuse
Global Illumination with Ray-Traced Irradiance Fields", JCGT 8(2), 2019). This module bakes the
grid; `gipipe.backends.gl.probes` draws the camera view from it (docs/probes.md is the manual).

The grid (`probe_grid`): axis-aligned over the bounds of the *static* geometry, ``counts`` probes
per axis at the centres of equal cells (so no probe lies on a bounding wall); the cell side is
``spacing`` world units, or the longest axis over ``probes_per_axis``, shrunk per axis so the
cells tile the bounds exactly. An axis with no extent (a lone plane) gets two probes one cell
apart, either side of it. More than ``max_probes`` is refused in one line naming the setting.

Per probe, ``rays`` directions (a spherical Fibonacci set under a random rotation per probe:
stratified and, over the rotation, uniform, so every estimate below is unbiased):

    radiance    L(d): what the reference's path tracer (`integrators.PathIntegrator`, the same
                Mitsuba translation) returns for the ray from the probe along d, with
                ``bounces`` + 1 segments: the probe ray is the receiver's first bounce, so the
                light a receiver at the probe gets has the reference's ``bounces``. Its split
                by depth gives the two fields: light seen directly (emitters, the dome) is the
                receiver's *direct* light, the rest (reflected once or more) its *indirect*.
                Delta lights (distant, point), which no ray can hit, are added to the direct
                field by next-event estimation at the probe (``light_samples`` per probe).
    SH L2       L_lm = 4 pi / N sum_j L(d_j) Y_lm(d_j) (uniform directions: pdf 1 / (4 pi)),
                convolved with the clamped cosine (Ramamoorthi & Hanrahan 2001, eq. 8:
                A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4), so E(n) = sum_lm A_l L_lm Y_lm(n) is
                irradiance [W / unit^2]; the basis and band order are `gipipe.scene.lights`' (its
                one owner). A constant radiance L gives E = pi L exactly; one distant light of
                irradiance E_0 from l gives E_0 (1/4 + x/2 + (5/32)(3x^2 - 1)), x = n . l: the
                L2 truncation of E_0 max(x, 0) (1.0625 E_0 at x = 1, not E_0).
    moments     mean and mean square of the hit distance (world units; a miss counts as
                ``max_distance`` = 1.5 cell diagonals), per texel of a ``depth_resolution``^2
                octahedral map, each texel the rays' average weighted by
                max(0, texel_dir . d)^DEPTH_SHARPNESS (DDGI sec. 4.2: its depth sharpness 50).
    validity    a probe whose rays hit back faces more than ``backface_fraction`` of the time is
                inside geometry: invalid, and its two fields are filled from its valid
                neighbours (26-neighbourhood, 1 / distance^2 weights, repeated outwards until
                every probe that can be reached is filled), as Unity's APV dilation does. The
                counts go to the log.

Static and dynamic (`static_scene`): prims whose transforms, points or visibility are animated
(`gipipe.shot.dynamic_prims`), or that carry ``gipipe:dynamic = true``, are left out of the bake
(and of the grid's bounds): the view lights them from the probes like everything else, so a shot
whose only animation is such prims bakes once (the cache key is the static scene's digest less
the camera, `probe_key`).

Every ray starts at a probe in free space, in the camera-relative, rescaled Mitsuba frame of
`gipipe.backends.mitsuba.translate`, so a stage at scale 1e-3 or 1e3 bakes like one at unit scale.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gipipe.backends.mitsuba.translate import build_mitsuba_scene, set_variant
from gipipe.errors import GipipeError, SettingsError
from gipipe.io.atomic import atomic_path
from gipipe.io.outputs import safe_name
from gipipe.jobs import job_key
from gipipe.scene.lights import SH_BAND_SCALE, sh9
from gipipe.scene.world import world_bounds
from gipipe.shot import dynamic_prims

PROBES_VERSION = 2          # bump when a change alters baked values (invalidates caches);
                            # 2: cut-outs asked of each scene (cutouts.py)
SH_COEFFICIENTS = 9
# DDGI's depth sharpness (Majercik et al. 2019, sec. 4.2; RTXGI's default 50): the exponent of
# the cosine lobe over which each texel of the depth map averages the rays' distances.
DEPTH_SHARPNESS = 50.0
# The distance a ray that hits nothing counts as, in cell diagonals: beyond any point a probe's
# 8-cell neighbourhood shades (at most one diagonal away), so a miss never fails the test.
MAX_DISTANCE_DIAGONALS = 1.5
# Probe rays traced at once (lanes of one Dr.Jit wavefront); the path tracer's state is a few
# hundred bytes per lane, so 2^19 lanes stay near 200 MB.
MAX_LANES = 1 << 19


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ProbeGrid:
    """counts: (3,) int probes per axis; first: (3,) float64 world position of probe (0, 0, 0);
    cell: (3,) float64 world units between neighbours. Probe (i, j, k) has index
    i + nx (j + ny k) and sits at first + (i, j, k) * cell."""

    counts: tuple[int, int, int]
    first: np.ndarray
    cell: np.ndarray

    @property
    def count(self) -> int:
        return int(np.prod(self.counts))

    @property
    def positions(self) -> np.ndarray:
        """(P, 3) float64 world positions, in index order."""
        nx, ny, nz = self.counts
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        ijk = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
        return self.first + ijk * self.cell

    @property
    def max_distance(self) -> float:
        return float(MAX_DISTANCE_DIAGONALS * np.linalg.norm(self.cell))


def probe_grid(bounds, spacing: float, probes_per_axis: int, max_probes: int) -> ProbeGrid:
    """The grid over ``bounds`` ((2, 3) world min / max): module doc. ``spacing`` world units
    (0 = the longest axis over ``probes_per_axis``). `SettingsError` naming ``max_probes`` when
    the grid holds more probes than that."""
    bounds = np.asarray(bounds, np.float64)
    extent = bounds[1] - bounds[0]
    longest = float(extent.max())
    if not (longest > 0 and math.isfinite(longest)):
        raise GipipeError(f"probes: the static geometry's bounds {bounds.tolist()} have no extent")
    step = float(spacing) if spacing > 0 else longest / probes_per_axis
    flat = extent <= 1e-6 * longest
    counts = np.where(flat, 2, np.maximum(1, np.ceil(extent / step - 1e-9))).astype(np.int64)
    total = int(np.prod(counts))
    if total > max_probes:
        raise SettingsError(f"probes: a grid of {' x '.join(map(str, counts))} = {total} probes "
                            f"exceeds max_probes={max_probes}; raise max_probes or the spacing")
    cell = np.where(flat, step, extent / counts)
    centre = 0.5 * (bounds[0] + bounds[1])
    first = np.where(flat, centre - 0.5 * step, bounds[0] + 0.5 * cell)
    return ProbeGrid(tuple(int(c) for c in counts), first, cell)


# --------------------------------------------------------------------------------------------
# Static and dynamic geometry
# --------------------------------------------------------------------------------------------

def _is_dynamic(path: str, dynamic: frozenset[str]) -> bool:
    """Whether prim ``path`` or one of its ancestors is in ``dynamic`` (an animated transform
    moves every descendant)."""
    parts = path.split("/")
    return any("/".join(parts[:n]) in dynamic for n in range(2, len(parts) + 1))


def static_scene(scene):
    """(the scene less its dynamic mesh instances, their prim paths): the geometry the probes
    bake (module doc). Mesh lights on a dynamic mesh leave with it; the bounds are the static
    geometry's (the whole scene's when nothing is static)."""

    dynamic = dynamic_prims(scene.path) if scene.path and Path(scene.path).is_file() \
        else frozenset()
    if not dynamic:
        return scene, ()
    meshes, index_map, dropped = [], {}, []
    for index, mesh in enumerate(scene.meshes):
        paths = mesh.instance_paths or (mesh.path,) * len(mesh.transforms)
        keep = [k for k, p in enumerate(paths)
                if not (_is_dynamic(p, dynamic) or _is_dynamic(mesh.path, dynamic))]
        dropped += [p for k, p in enumerate(paths) if k not in keep]
        if not keep:
            continue
        if len(keep) < len(mesh.transforms):
            mesh = dataclasses.replace(mesh, transforms=mesh.transforms[keep],
                                       instance_paths=tuple(paths[k] for k in keep))
        index_map[index] = len(meshes)
        meshes.append(mesh)
    if not dropped:
        return scene, ()
    if not meshes:      # nothing static: the grid still covers the stage, and bakes its lights
        bounds = scene.bounds
    else:
        bounds = world_bounds(meshes)
    lights = [l if l.mesh_index is None else dataclasses.replace(l, mesh_index=index_map[
        l.mesh_index]) for l in scene.lights
        if l.mesh_index is None or l.mesh_index in index_map]
    # A copy made by dataclasses.replace starts without the original's cached triangles.
    static = dataclasses.replace(scene, meshes=meshes, lights=lights, bounds=bounds)
    return static, tuple(dropped)


# --------------------------------------------------------------------------------------------
# The bake
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class ProbeField:
    """A baked grid. irradiance_direct, irradiance_indirect: (P, 9, 3) float32 coefficients of
    E(n) = sum_k c_k Y_k(n) [W / unit^2] (`gipipe.scene.lights`' basis); moments:
    (P, R, R, 2) float32 mean and mean square of the hit distance (world units) per octahedral texel
    (row = v); valid: (P,) bool (False: inside geometry, filled from its neighbours)."""

    grid: ProbeGrid
    irradiance_direct: np.ndarray
    irradiance_indirect: np.ndarray
    moments: np.ndarray
    valid: np.ndarray
    key: str
    bake_ms: float
    rays: int
    dynamic: tuple[str, ...] = ()
    cached: bool = False
    log: list[str] = field(default_factory=list)

    @property
    def bytes(self) -> int:
        """What the view keeps resident: both SH fields, the depth moments and validity."""
        return int(self.irradiance_direct.nbytes + self.irradiance_indirect.nbytes
                   + self.moments.nbytes + self.valid.size)


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) float64 unit directions of a spherical Fibonacci set (equal areas, stratified)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def octahedral_encode(d: np.ndarray) -> np.ndarray:
    """(..., 3) unit directions -> (..., 2) octahedral coordinates in [0, 1]^2 (the view's
    ``pr_oct_encode``: Cigolle et al. 2014)."""
    d = d / np.sum(np.abs(d), axis=-1, keepdims=True)
    xy = d[..., :2].copy()
    sign = np.where(xy >= 0, 1.0, -1.0)
    folded = (1.0 - np.abs(xy[..., ::-1])) * sign
    xy = np.where(d[..., 2:3] < 0, folded, xy)
    return 0.5 * xy + 0.5


def octahedral_decode(uv: np.ndarray) -> np.ndarray:
    """Inverse of `octahedral_encode`: (..., 2) in [0, 1]^2 -> (..., 3) unit directions."""
    xy = 2.0 * np.asarray(uv, np.float64) - 1.0
    z = 1.0 - np.abs(xy[..., 0]) - np.abs(xy[..., 1])
    sign = np.where(xy >= 0, 1.0, -1.0)
    folded = (1.0 - np.abs(xy[..., ::-1])) * sign
    xy = np.where(z[..., None] < 0, folded, xy)
    d = np.concatenate([xy, z[..., None]], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def texel_directions(resolution: int) -> np.ndarray:
    """(R, R, 3) the direction at each octahedral texel's centre (row = v, column = u)."""
    c = (np.arange(resolution) + 0.5) / resolution
    u, v = np.meshgrid(c, c)
    return octahedral_decode(np.stack([u, v], axis=-1))


def sh_irradiance_basis(directions: np.ndarray) -> np.ndarray:
    """(..., 9): Y_k(d) times the clamped-cosine convolution A_l (R&H 2001): projecting radiance
    onto it (times the solid angle) gives the irradiance coefficients directly."""

    return sh9(directions) * (math.pi * SH_BAND_SCALE)


def evaluate_sh(coefficients: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """E(n) (..., 3) of irradiance coefficients (9, 3) at unit normals (..., 3)."""

    return sh9(np.asarray(normals, np.float64)) @ np.asarray(coefficients, np.float64)


def _random_rotations(count: int, seed: int) -> np.ndarray:
    """(count, 3, 3) uniformly random rotations (Shoemake's quaternion method), seeded."""
    rng = np.random.default_rng([seed, 0x9E3779B9])
    u1, u2, u3 = rng.random((3, count))
    q = np.stack([np.sqrt(1 - u1) * np.sin(2 * math.pi * u2), np.sqrt(1 - u1) * np.cos(2 * math.pi * u2),
                  np.sqrt(u1) * np.sin(2 * math.pi * u3), np.sqrt(u1) * np.cos(2 * math.pi * u3)],
                 axis=1)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1)],
        axis=1)


def _trace_batch(ts, integrator, origins, directions, seed: int, light_samples: int):
    """Trace one batch: (n probes, N rays). Returns (direct radiance (n, N, 3), indirect
    radiance (n, N, 3), hit distance (n, N) in Mitsuba units (inf on a miss), back face (n, N)
    bool, delta-light SH (n, 9, 3) irradiance coefficients), float64 numpy."""
    import drjit as dr
    import mitsuba as mi

    from gipipe.backends.mitsuba.cutouts import intersect_opaque

    n, rays = directions.shape[:2]
    o = np.repeat(origins.astype(np.float32), rays, axis=0)
    d = directions.reshape(-1, 3).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(dr.opaque(mi.UInt32, seed & 0xFFFFFFFF), n * rays)
    _, _, aovs = integrator.sample(ts.mi_scene, sampler, ray)
    seen = [aovs[i] for i in range(3)]                             # depth 0: emitters, the dome
    bounced = [aovs[3 + i] + aovs[6 + i] for i in range(3)]        # reflected once or more
    si = intersect_opaque(ts.mi_scene, mi.Ray3f(ray))
    distance = dr.select(si.is_valid(), si.t, dr.inf)
    back = si.is_valid() & (dr.dot(si.n, ray.d) > 0)
    dr.eval(seen, bounced, distance, back)
    direct = np.stack([np.asarray(c, np.float64) for c in seen], axis=1).reshape(n, rays, 3)
    indirect = np.stack([np.asarray(c, np.float64) for c in bounced], axis=1).reshape(n, rays, 3)
    distance = np.asarray(distance, np.float64).reshape(n, rays)
    back = np.asarray(back, bool).reshape(n, rays)

    # Delta lights by next-event estimation at the probe: Mitsuba's emitter sampling returns
    # E / (selection pdf) for a delta light; area lights and the dome come through the rays.
    delta_sh = np.zeros((n, SH_COEFFICIENTS, 3))
    if any(mi.has_flag(e.flags(), mi.EmitterFlags.Delta) for e in ts.mi_scene.emitters()):
        k = light_samples
        p = np.repeat(origins.astype(np.float32), k, axis=0)
        it = dr.zeros(mi.Interaction3f, n * k)
        it.p = mi.Point3f(p[:, 0], p[:, 1], p[:, 2])
        light_sampler = mi.load_dict({"type": "independent"})
        light_sampler.seed(dr.opaque(mi.UInt32, (seed * 0x85EBCA6B + 1) & 0xFFFFFFFF), n * k)
        ds, weight = ts.mi_scene.sample_emitter_direction(it, light_sampler.next_2d(), True)
        keep = ds.delta & (ds.pdf > 0)
        values = [dr.select(keep, weight[i], 0.0) for i in range(3)]
        dr.eval(values, ds.d)
        e = np.stack([np.asarray(c, np.float64) for c in values], axis=1).reshape(n, k, 3)
        towards = np.stack([np.asarray(c, np.float64) for c in ds.d], axis=1).reshape(n, k, 3)
        towards /= np.maximum(np.linalg.norm(towards, axis=-1, keepdims=True), 1e-30)
        # A delta of irradiance E from l projects to E Y_k(l); convolved, A_l E Y_k(l).
        delta_sh = np.einsum("nkc,nkb->nbc", e, sh_irradiance_basis(towards)) / k
    return direct, indirect, distance, back, delta_sh


def _fill_invalid(grid: ProbeGrid, valid: np.ndarray, fields: list[np.ndarray]) -> int:
    """Fill every invalid probe's ``fields`` (arrays (P, ...)) from its valid or already filled
    neighbours, ring by ring (module doc); returns how many were filled."""
    nx, ny, nz = grid.counts
    have = valid.reshape(nz, ny, nx).copy()
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
               if (a, b, c) != (0, 0, 0)]
    filled = 0
    while True:
        todo = np.argwhere(~have)
        if not len(todo):
            break
        updates = []
        for kz, jy, ix in todo:
            weights, sources = [], []
            for dz, dy, dx in offsets:
                z, y, x = kz + dz, jy + dy, ix + dx
                if 0 <= x < nx and 0 <= y < ny and 0 <= z < nz and have[z, y, x]:
                    offset = np.array([dx, dy, dz]) * grid.cell
                    weights.append(1.0 / max(float(offset @ offset), 1e-300))
                    sources.append(x + nx * (y + ny * z))
            if sources:
                updates.append((ix + nx * (jy + ny * kz), np.array(weights) / sum(weights),
                                sources, (kz, jy, ix)))
        if not updates:
            break                                  # no valid probe anywhere: left as baked
        for index, weights, sources, at in updates:
            for f in fields:
                f[index] = np.tensordot(weights, f[sources], axes=1)
            have[at] = True
            filled += 1
    return filled


def probe_key(static, settings, grid: ProbeGrid) -> str:
    """The content hash of a bake: the static scene's digest without its camera (a moving
    camera bakes once), the grid and every setting the bake reads."""

    digest = dataclasses.replace(static, camera=None).digest()
    return job_key(probes=[PROBES_VERSION, digest, list(grid.counts), grid.first, grid.cell,
                           settings.rays, settings.bounces, settings.rr_depth,
                           settings.light_samples, settings.depth_resolution,
                           settings.backface_fraction, settings.seed])[:32]


_memory_cache: dict[str, ProbeField] = {}


def clear_memory_cache() -> None:
    """Forget every probe field baked in this process (tests use it to force a re-bake)."""
    _memory_cache.clear()


def probe_folder(output_dir: str, stage: str, preset: str) -> Path:

    return Path(output_dir) / safe_name(stage) / "probes" / safe_name(preset)


def _write(folder: Path, f: ProbeField) -> None:

    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / "probes.npz") as tmp:
        with open(tmp, "wb") as out:
            np.savez_compressed(out, key=f.key, counts=np.array(f.grid.counts),
                                first=f.grid.first, cell=f.grid.cell,
                                irradiance_direct=f.irradiance_direct,
                                irradiance_indirect=f.irradiance_indirect, moments=f.moments,
                                valid=f.valid, bake_ms=f.bake_ms, rays=f.rays)


def _read(folder: Path, key: str) -> ProbeField | None:
    path = folder / "probes.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            if str(data["key"]) != key:
                return None
            grid = ProbeGrid(tuple(int(c) for c in data["counts"]), data["first"], data["cell"])
            return ProbeField(grid, data["irradiance_direct"], data["irradiance_indirect"],
                              data["moments"], data["valid"].astype(bool), key,
                              float(data["bake_ms"]), int(data["rays"]), cached=True)
    except (OSError, KeyError, ValueError):
        return None


def bake_probes(scene, settings) -> ProbeField:
    """Bake (or read from the cache) ``scene``'s probe field with ``settings``
    (`gipipe.backends.gl.probes.ProbeSettings`): module doc. Cached by `probe_key` in this
    process, and in DIR/<stage>/probes/<preset>/probes.npz when ``settings.output_dir`` is set.
    """
    s = settings
    static, dynamic = static_scene(scene)
    grid = probe_grid(static.bounds, s.spacing, s.probes_per_axis, s.max_probes)
    key = probe_key(static, s, grid)
    folder = probe_folder(s.output_dir, scene.name, s.preset) if s.output_dir else None
    found = _memory_cache.get(key) or (_read(folder, key) if folder is not None else None)
    if found is not None:
        _memory_cache[key] = found
        return dataclasses.replace(found, cached=True, dynamic=dynamic, log=[
            f"probes: {grid.count} from the cache ({key[:12]}), baked in {found.bake_ms:.0f} ms"])


    started = time.perf_counter()
    mi = set_variant()
    from gipipe.backends.mitsuba import integrators  # noqa: F401  (registers gipipe_path)

    ts = build_mitsuba_scene(static, with_emitters=True, materials="diffuse")
    # The probe ray is the receiver's first bounce: bounces + 1 segments give a receiver at the
    # probe the reference's bounces + 2 (PathIntegrator's depth counts intersections).
    integrator = mi.load_dict({"type": "gipipe_path", "max_depth": int(s.bounces) + 1,
                               "rr_depth": int(s.rr_depth)})
    positions = grid.positions
    count, rays = grid.count, s.rays
    base = fibonacci_directions(rays)
    rotations = _random_rotations(count, s.seed)
    texels = texel_directions(s.depth_resolution).reshape(-1, 3)
    max_distance = grid.max_distance
    direct_sh = np.zeros((count, SH_COEFFICIENTS, 3))
    indirect_sh = np.zeros((count, SH_COEFFICIENTS, 3))
    moments = np.zeros((count, len(texels), 2))
    backface = np.zeros(count)
    per_batch = max(1, MAX_LANES // rays)
    for batch, start in enumerate(range(0, count, per_batch)):
        sl = slice(start, min(start + per_batch, count))
        directions = np.einsum("pij,nj->pni", rotations[sl], base)           # (n, N, 3)
        direct, indirect, distance, back, delta_sh = _trace_batch(
            ts, integrator, ts.to_mitsuba(positions[sl]), directions,
            s.seed * 7919 + batch, s.light_samples)
        basis = sh_irradiance_basis(directions) * (4.0 * math.pi / rays)     # (n, N, 9)
        direct_sh[sl] = np.einsum("pnk,pnc->pkc", basis, direct) + delta_sh
        indirect_sh[sl] = np.einsum("pnk,pnc->pkc", basis, indirect)
        world = np.minimum(distance * ts.scale, max_distance)
        lobe = np.maximum(np.einsum("tj,pnj->ptn", texels, directions), 0.0) ** DEPTH_SHARPNESS
        total = np.maximum(lobe.sum(axis=2), 1e-30)
        moments[sl, :, 0] = np.einsum("ptn,pn->pt", lobe, world) / total
        moments[sl, :, 1] = np.einsum("ptn,pn->pt", lobe, world * world) / total
        backface[sl] = back.mean(axis=1)
    valid = backface <= s.backface_fraction
    filled = _fill_invalid(grid, valid, [direct_sh, indirect_sh])
    bake_ms = (time.perf_counter() - started) * 1e3
    r = s.depth_resolution
    baked = ProbeField(grid, direct_sh.astype(np.float32), indirect_sh.astype(np.float32),
                       moments.reshape(count, r, r, 2).astype(np.float32), valid, key, bake_ms,
                       count * rays, dynamic)
    baked.log.append(
        f"probes: {' x '.join(map(str, grid.counts))} = {count} probes, cell "
        f"{' x '.join(f'{c:.4g}' for c in grid.cell)} world units, {rays} rays each, "
        f"{int(valid.sum())} valid, {count - int(valid.sum())} invalid (more than "
        f"{s.backface_fraction:g} of their rays hit back faces), {filled} filled from "
        f"neighbours; baked in {bake_ms:.0f} ms")
    if dynamic:
        shown = ", ".join(dynamic[:3]) + (f" and {len(dynamic) - 3} more" if len(dynamic) > 3
                                          else "")
        baked.log.append(f"probes: {len(dynamic)} dynamic prim instance(s) left out of the "
                         f"bake and lit by the probes: {shown}")
    _memory_cache[key] = dataclasses.replace(baked, log=[])
    if folder is not None:
        _write(folder, baked)
    return baked
