"""The reference's integrators, written in Python/Dr.Jit and registered with Mitsuba.

``gipipe_ao``   ambient occlusion with the one meaning gipipe gives it
                (`gipipe.scene.effects.AO_DEFINITION`): cosine-weighted hemisphere visibility around
                the shading normal, rays bounded by the AO radius, 1 = unoccluded.
``gipipe_path`` a unidirectional path tracer (Mitsuba's ``path`` with next-event estimation and
                MIS, ported line by line) that splits each sample's radiance into the
                ``emission`` / ``direct`` / ``indirect`` AOVs, with ``beauty`` their sum.

Both are vectorised over every sample of every pixel (one Dr.Jit kernel, no Python loop over
rays) and spawn their secondary rays with `gipipe.backends.mitsuba.rays` instead of Mitsuba's
absolute epsilon (offsets bounded by the hit point's and its triangle's rounding error). They
are kept deliberately simple: they exist to validate everything else.

Both work with ``mi.render`` (AO comes back as a grey image, the path tracer's AOVs as extra
channels); `render_moments` is the render loop the reference uses, which keeps per-pixel sums of
each sample value and its square so every AOV gets a variance estimate (in the same kernel
as the integrator).

Parameters (Mitsuba properties):
    gipipe_ao:    radius (float, Mitsuba-space length, default 1.0)
    gipipe_path:  max_depth (int, path segments, default 10 = 8 diffuse bounces: one segment to
                  the first surface, one to the light, one per bounce), rr_depth (int, default 5:
                  Russian roulette from that depth on, as Mitsuba's ``path``)
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from gipipe.backends.mitsuba.cutouts import intersect_opaque, presence_seed, ray_test_opaque
from gipipe.backends.mitsuba.estimators import ao_sample, mis_weight
from gipipe.backends.mitsuba.rays import hit_error, spawn_ray, spawn_shadow_ray

PATH_AOVS = ("emission", "direct", "indirect", "beauty")
_variant = mi.variant()  # the classes below subclass this variant's SamplingIntegrator


def _facing(si, ray):
    """Geometric and shading normals turned towards the incoming ray (either side may be seen)."""
    ng, ns = si.n, si.sh_frame.n
    flip = dr.dot(ng, -ray.d) < 0
    return dr.select(flip, -ng, ng), dr.select(flip, -ns, ns)


class AOIntegrator(mi.SamplingIntegrator):
    """Ambient occlusion: one cosine-distributed visibility ray per camera sample
    (`estimators.ao_sample`). Camera rays that hit nothing give 1 (nothing occludes)."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.radius = float(props.get("radius", 1.0))

    def aov_names(self):
        return ["ao"]

    def sample(self, scene, sampler, ray, medium=None, active=True):
        ray = mi.Ray3f(ray)
        seed = presence_seed(scene, sampler.next_1d)
        si = intersect_opaque(scene, ray, mi.Bool(active), seed, ray_flags=mi.RayFlags.All,
                              coherent=True)
        hit = mi.Bool(active) & si.is_valid()
        ng, ns = _facing(si, ray)
        ao = dr.select(hit, ao_sample(scene, si.p, ng, ns, sampler.next_2d(), self.radius,
                                      hit_error(si, hit), hit, back=-ray.d * si.t,
                                      seed=seed), 1.0)
        return mi.Spectrum(ao), mi.Bool(True), [mi.Float(ao)]

    def to_string(self):
        return f"AOIntegrator[radius={self.radius}]"


class PathIntegrator(mi.SamplingIntegrator):
    """Path tracing with NEE + MIS, each contribution sorted by the depth it came from.

    Depth d counts intersections along the camera path (d = 0: the visible surface). A light
    found by a hit at depth d, or by next-event estimation at depth d - 1, is ``emission`` for
    d = 0, ``direct`` for d = 1 and ``indirect`` for d >= 2.
    """

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.max_depth = int(props.get("max_depth", 10))
        self.rr_depth = int(props.get("rr_depth", 5))

    def aov_names(self):
        return [f"{name}.{c}" for name in PATH_AOVS[:3] for c in "RGB"]

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        bsdf_ctx = mi.BSDFContext()
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        throughput = mi.Spectrum(1.0)
        result = mi.Spectrum(0.0)       # everything; indirect = result - emission - direct
        emission = mi.Spectrum(0.0)
        direct = mi.Spectrum(0.0)
        depth = mi.UInt32(0)
        prev_si = dr.zeros(mi.Interaction3f)
        prev_bsdf_pdf = mi.Float(1.0)
        prev_bsdf_delta = mi.Bool(True)
        max_depth = self.max_depth
        rr_depth = self.rr_depth
        seed = presence_seed(scene, sampler.next_1d)   # None without partial opacity

        while dr.hint(active, max_iterations=-1, label="gipipe_path"):
            si = intersect_opaque(scene, ray, active, seed, ray_flags=mi.RayFlags.All,
                                  coherent=(depth == 0))

            # ---- a light hit by the previous BSDF sample (or seen directly), MIS-weighted ----
            ds = mi.DirectionSample3f(scene, si, prev_si)
            em_pdf = dr.select(~prev_bsdf_delta,
                               scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta), 0.0)
            mis_bsdf = mis_weight(prev_bsdf_pdf, em_pdf)
            le = throughput * ds.emitter.eval(si, active & (prev_bsdf_pdf > 0)) * mis_bsdf
            result += le
            emission += dr.select(depth == 0, le, 0.0)
            direct += dr.select(depth == 1, le, 0.0)

            active_next = active & (depth + 1 < max_depth) & si.is_valid()
            bsdf = si.bsdf(ray)
            ng = dr.select(dr.dot(si.n, -ray.d) < 0, -si.n, si.n)
            p_error = hit_error(si, active_next)
            back = -ray.d * si.t        # free space: the segment this ray arrived along

            # ---- next-event estimation, with gipipe's own shadow ray ----
            active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, active_em)
            active_em &= ds.pdf != 0
            active_em &= ~ray_test_opaque(scene, spawn_shadow_ray(si.p, ng, ds, p_error, back),
                                          active_em, seed)
            wo = si.to_local(ds.d)

            sample_1 = sampler.next_1d()
            sample_2 = sampler.next_2d()
            bsdf_val, bsdf_pdf, bsdf_sample, bsdf_weight = bsdf.eval_pdf_sample(
                bsdf_ctx, si, wo, sample_1, sample_2, active_next)
            mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf))
            lr = dr.select(active_em, throughput * bsdf_val * em_weight * mis_em, 0.0)
            result += lr
            direct += dr.select(depth == 0, lr, 0.0)

            # ---- continue the path along the BSDF sample ----
            d_next = si.to_world(bsdf_sample.wo)
            ray = spawn_ray(si.p, ng, d_next, p_error=p_error, back=back)
            throughput *= bsdf_weight
            prev_si = mi.Interaction3f(si.t, si.time, si.wavelengths, si.p, si.n)
            prev_bsdf_pdf = bsdf_sample.pdf
            prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)
            depth[si.is_valid()] += 1

            throughput_max = dr.max(throughput)
            rr_prob = dr.minimum(throughput_max, 0.95)
            rr_active = depth >= rr_depth
            rr_continue = sampler.next_1d() < rr_prob
            throughput[rr_active] *= dr.rcp(rr_prob)
            active = active_next & (~rr_active | rr_continue) & (throughput_max != 0)

        indirect = dr.maximum(result - emission - direct, 0.0)  # float rounding: never < 0
        aovs = [c for part in (emission, direct, indirect) for c in (part[0], part[1], part[2])]
        return result, mi.Bool(True), aovs

    def to_string(self):
        return f"PathIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}]"


mi.register_integrator("gipipe_ao", lambda props: AOIntegrator(props))
mi.register_integrator("gipipe_path", lambda props: PathIntegrator(props))


# --------------------------------------------------------------------------------------------
# The render loop: per-pixel sums of each sample and of its square
# --------------------------------------------------------------------------------------------

def _values(integrator, aovs_out, spectrum) -> dict:
    """The integrator's per-sample values by AOV name: (n,) Float or (3 channels) lists."""
    if isinstance(integrator, AOIntegrator):
        return {"ao": [aovs_out[0]]}
    parts = {name: aovs_out[3 * i:3 * i + 3] for i, name in enumerate(PATH_AOVS[:3])}
    parts["beauty"] = [spectrum[0], spectrum[1], spectrum[2]]
    return parts



def _add_sums(sums: dict[str, list[np.ndarray]], parts: dict) -> None:
    """Add one pass' per-pixel (sum, sum of squares) per AOV into ``sums`` (in place)."""
    for name, (s1, s2) in parts.items():
        if name in sums:
            sums[name][0] += s1
            sums[name][1] += s2
        else:
            sums[name] = [s1, s2]


def render_moments(mi_scene, sensor, integrator, spp: int, seed: int,
                   max_wavefront: int = 1 << 23, pixel_sampling: str = "box") -> tuple[dict, int]:
    """Trace ``spp`` samples in every pixel; returns ({aov: (sum, sum_sq)}, spp).

    sum, sum_sq: (h, w) or (h, w, 3) float64 numpy arrays of the per-pixel sums of the sample
    values and of their squares. ``pixel_sampling`` "box": camera samples uniform over each
    pixel's square (the box filter); "centre": every camera ray through the pixel centre
    (what a rasteriser samples). Work is split into passes of at most ``max_wavefront``
    samples; each pass has its own seed.
    """
    film = sensor.film()
    w, h = (int(v) for v in film.size())
    per_pass = max(1, min(spp, max_wavefront // max(w * h, 1)))
    sums: dict[str, list[np.ndarray]] = {}
    done, index = 0, 0
    while done < spp:
        n_spp = min(per_pass, spp - done)
        parts = _trace_pass(mi_scene, sensor, integrator, w, h, n_spp,
                            _mix_seed(seed, index), pixel_sampling == "centre")
        _add_sums(sums, parts)
        done += n_spp
        index += 1
    return {k: (v[0], v[1]) for k, v in sums.items()}, spp


def _mix_seed(seed: int, index: int) -> int:
    """A 32-bit seed per (user seed, pass), well apart for consecutive values."""
    x = (int(seed) * 0x9E3779B1 + int(index) * 0x85EBCA77 + 0x27D4EB2F) & 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    return x ^ (x >> 15)


def _trace_pass(mi_scene, sensor, integrator, w: int, h: int, spp: int, seed: int,
                at_centre: bool = False) -> dict:
    """One wavefront: every pixel's ``spp`` samples, reduced into per-pixel sums in the same
    kernel (scatter-adds; Dr.Jit pre-reduces them per thread, so there is no contention and
    the per-sample values never reach memory)."""
    n = w * h * spp
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(dr.opaque(mi.UInt32, seed), n)
    index = dr.arange(mi.UInt32, n)
    pixel = index // dr.opaque(mi.UInt32, spp)
    return _trace_samples(mi_scene, sensor, integrator, w, h, pixel, sampler, at_centre)


def _trace_samples(mi_scene, sensor, integrator, w: int, h: int, pixel, sampler,
                   at_centre: bool) -> dict:
    """Trace one sample per lane of ``pixel`` (mi.UInt32 pixel indices, row-major) drawing from
    ``sampler``; returns {aov: (sum, sum_sq)} per pixel as (h, w[, 3]) float64 arrays."""
    x = pixel % dr.opaque(mi.UInt32, w)
    y = pixel // dr.opaque(mi.UInt32, w)
    # The pixel offset is drawn in both modes, so the integrator sees the same random numbers
    # and the modes differ only in where camera rays go.
    offset = sampler.next_2d()
    if at_centre:
        offset = mi.Point2f(0.5, 0.5)
    position = (mi.Point2f(mi.Float(x), mi.Float(y)) + offset) \
        * mi.ScalarVector2f(1.0 / w, 1.0 / h)
    ray, _ = sensor.sample_ray(mi.Float(0.0), sampler.next_1d(), position, sampler.next_2d())
    spectrum, _, aovs = integrator.sample(mi_scene, sampler, ray)
    values = _values(integrator, aovs, spectrum)
    sums = {}
    for name, channels in values.items():
        pair = ([], [])
        for c in channels:
            for target, value in zip(pair, (c, c * c)):
                buffer = dr.zeros(mi.Float, w * h)
                dr.scatter_reduce(dr.ReduceOp.Add, buffer, value, pixel)
                target.append(buffer)
        sums[name] = pair
    dr.eval(sums)
    out = {}
    for name, (s1, s2) in sums.items():
        a = np.stack([np.asarray(c, np.float64) for c in s1], axis=-1).reshape(h, w, -1)
        b = np.stack([np.asarray(c, np.float64) for c in s2], axis=-1).reshape(h, w, -1)
        out[name] = (a[..., 0], b[..., 0]) if a.shape[-1] == 1 else (a, b)
    return out


# --------------------------------------------------------------------------------------------
# Per-pixel sample counts: each sample's random numbers from (seed, pixel, sample index) alone
# --------------------------------------------------------------------------------------------

class SampleStreamSampler:
    """The sampler of `render_pixel_moments`: each lane draws from its own PCG32 stream, seeded
    by `sample_streams` from (seed, pixel, sample index). Duck-types the two calls the gipipe
    integrators and the camera make (``next_1d``, ``next_2d``); a Dr.Jit PyTree
    (``DRJIT_STRUCT``), so symbolic loops carry its state."""

    DRJIT_STRUCT = {"rng": mi.PCG32}

    def __init__(self, rng=None):
        self.rng = rng if rng is not None else mi.PCG32()

    def next_1d(self, active=True):
        return self.rng.next_float32(active)

    def next_2d(self, active=True):
        return mi.Point2f(self.rng.next_float32(active), self.rng.next_float32(active))


def sample_streams(seed: int, pixel, sample) -> SampleStreamSampler:
    """A `SampleStreamSampler` whose lane i draws the stream of sample ``sample[i]`` of pixel
    ``pixel[i]`` (mi.UInt32 each) under ``seed``. Two TEA encryptions: (pixel, sample) -> 64
    bits, xor the seed's 64-bit hash, encrypt again. For one seed the map is a bijection (no two
    samples share a stream); across seeds a shared stream needs a 64-bit coincidence."""
    # opaque: one kernel serves every seed (a literal would compile one per seed)
    k0, k1 = (dr.opaque(mi.UInt32, _mix_seed(seed, i)) for i in (0x51A7, 0x51A8))
    u0, u1 = mi.sample_tea_32(pixel, sample)
    v0, v1 = mi.sample_tea_32(u0 ^ k0, u1 ^ k1)
    rng = mi.PCG32()
    rng.seed(mi.UInt64(v0), mi.UInt64(v1))
    return SampleStreamSampler(rng)


def render_pixel_moments(mi_scene, sensor, integrator, counts: np.ndarray, first: np.ndarray,
                         seed: int, max_wavefront: int = 1 << 23,
                         pixel_sampling: str = "box") -> dict:
    """Trace ``counts[y, x]`` samples in each pixel, sample indices ``first[y, x]`` ..
    ``first + counts - 1``; returns {aov: (sum, sum_sq)} as `render_moments` does.

    counts, first: (h, w) non-negative integers. Each sample's random numbers depend on the
    seed, its pixel and its index only (`sample_streams`), never on which other samples are
    traced with it, how they are split into passes of at most ``max_wavefront`` samples, or the
    vector width: a frame rendered in one call or in batches that continue each pixel's indices
    sums the same samples (to the float32 rounding of the per-pass sums).
    """
    film = sensor.film()
    w, h = (int(v) for v in film.size())
    counts, first = np.asarray(counts), np.asarray(first)
    if counts.shape != (h, w) or first.shape != (h, w) or (counts < 0).any() or \
            (first < 0).any():
        raise ValueError(f"render_pixel_moments: counts and first must be ({h}, {w}) arrays "
                         f"of non-negative integers (got {counts.shape}, {first.shape})")
    counts, first = counts.astype(np.int64).reshape(-1), first.astype(np.int64).reshape(-1)
    pixels = np.repeat(np.arange(w * h, dtype=np.int64), counts)
    starts = np.cumsum(counts) - counts           # lane of each pixel's first sample
    samples = first[pixels] + (np.arange(pixels.size, dtype=np.int64) - starts[pixels])
    sums: dict[str, list[np.ndarray]] = {}
    for begin in range(0, pixels.size, max(1, int(max_wavefront))):
        end = min(pixels.size, begin + max(1, int(max_wavefront)))
        pixel = mi.UInt32(pixels[begin:end].astype(np.uint32))
        sampler = sample_streams(seed, pixel, mi.UInt32(samples[begin:end].astype(np.uint32)))
        parts = _trace_samples(mi_scene, sensor, integrator, w, h, pixel, sampler,
                               pixel_sampling == "centre")
        _add_sums(sums, parts)
    if not sums:   # nothing traced: zero sums of the integrator's AOVs
        zero = {"ao": ((h, w), 1)} if isinstance(integrator, AOIntegrator) else \
            {name: ((h, w, 3), 3) for name in PATH_AOVS}
        return {name: (np.zeros(shape), np.zeros(shape)) for name, (shape, _) in zero.items()}
    return {k: (v[0], v[1]) for k, v in sums.items()}
