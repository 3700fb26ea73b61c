"""HBAO: image-space horizon-based ambient occlusion on the shared G-buffer.

Bavoil, Sainz and Dimitrov 2008, "Image-Space Horizon-Based Ambient Occlusion" (SIGGRAPH 2008
talk; ShaderX7 chapter), with the step, jitter and attenuation conventions of NVIDIA's HBAO
samples; the method GTAO (`gipipe.backends.gl.gtao`) refines. In XeGTAO's split
(docs/contributing.md, "Backends"): an `HBAOSettings` dataclass the user edits, an
`HBAOConstants` struct the shader sees, and one pure function, `hbao_constants`, deriving the
second from the first plus the camera and viewport. The
algorithm is ``shaders/hbao.frag.glsl``; the blur and half-resolution upsample are the SSAO
backends' (``blur.py``, `gipipe.backends.gl.screen_space`).

Per pixel (the paper): the zenith is the view vector V; ``directions`` (N_d) screen directions
over the full circle, the set rotated per pixel by a random angle; along each, ``steps`` (N_s)
depth samples R_px / (N_s + 1) pixels apart, the first jittered by a random fraction of a step
(R_px: the AO radius projected at the pixel's depth); samples farther than R from the pixel are
ignored. The tangent angle t is the tangent plane's elevation (from the G-buffer normal) raised by
``angle_bias``; each sample that raises the horizon h adds W(r) (sin h_new - sin h_old) with
W(r) = 1 - r^2 / R^2, and

    ao = 1 - (strength / N_d) sum_directions sum_samples W(r) (sin h_new - sin h_old),

the paper's AO = 1 - 1/N_d sum (sin h - sin t) W with NVIDIA's per-sample attenuation.

How ``ao`` maps to the contract (`gipipe.scene.effects.AO_DEFINITION`: 1 = unoccluded,
cosine-weighted, rays bounded by the AO radius in world units): 1 = unoccluded, and R is the
contract's radius (``radius`` 0 = the stage's ``gipipe:ao:radius``), so nothing beyond R occludes.
It is not rescaled into a cosine-weighted value: gipipe scores approximations against the reference,
and this one's bias is the method's. With steps -> inf and no bias, the paper's integral weights
directions by solid angle, not by cos(theta), and W by the first hit's distance d:

    HBAO:      ao = 1 - 1/(2 pi) int_hemisphere W(d(w)) dw,       W = 1 - d^2 / R^2 (0 beyond R)
    contract:  ao = 1 - 1/pi     int_hemisphere [d(w) < R] cos(theta) dw

so the closed forms of the analytic stages differ (tests/test_hbao.py checks HBAO's own, c = the
distance over R, measured figures there):
- a lone plane: 1 in both (no sample rises above the tangent plane);
- the foot of an infinite wall (c = 0): 0.5 in both; at distance c from it HBAO gives
  1 - (1 - c)^2 / 2 (0.875 at c = 0.5) where the contract gives 1 - (acos c - c sqrt(1 - c^2))
  / pi (0.804): HBAO's occlusion fades faster with distance (W), so it reads brighter;
- parallel planes a gap h apart: 1 - (1 - h/R)^2 (0.75 at R = 2h) against the contract's
  (h/R)^2 (0.25). Without W (``attenuation`` 0) these are 1 - (1 - c) / 2 and h / R.
Like every depth-buffer method it sees only what the camera sees and treats the depth buffer as a
height field; the directions are uniform in screen angle, not in azimuth around V (exact on the
camera axis and for an orthographic camera, as GTAO's slices).

Where this departs from the paper and NVIDIA's samples, and why:
- the zenith is the per-pixel view vector, as the paper's derivation states (the samples take the
  camera axis, which is exact only at the image centre);
- the tangent elevation is computed per sample, from the G-buffer normal, in the sample's own
  azimuth (NVIDIA's samples recompute the tangent per snapped sample from depth derivatives), so a
  coplanar sample never occludes and a lone plane is 1 to float rounding at any bias;
- the bias is added to the angle t (the paper's "tangent angle bias"), not to tan t as NVIDIA's
  samples do; default 0 (the samples: 30 degrees) because gipipe's normals are the mesh's: the
  bias exists against the false occlusion of coarse tessellation, and every degree of it removes
  true occlusion (measured in docs/realtime.md, "HBAO");
- samples off the image are skipped, not clamped to the edge texel (no dark border);
- the per-pixel (rotation, jitter) pairs are a seeded hash over a ``noise_size`` tile, not a
  texture; the blur is the SSAO backends' geometry-aware Gaussian (NVIDIA's samples: a
  cross-bilateral blur), and no contrast renormalisation by 1 / (1 - sin bias).

Settings: `HBAOSettings`, each field declared once with its unit, range and meaning (stage
attributes ``gipipe:hbao:<camelCaseName>``; the table is docs/settings.md, generated from the
declarations).

Presets: ``low`` 4x4, ``medium`` 8x4 (HBAO+'s 8 directions x 4 steps), ``high`` 8x6 (= ``default``,
NVIDIA's D3D11 HBAO sample: 8 directions x 6 steps), ``ultra`` 16x8 directions x steps;
``high-half`` runs ``high`` at half resolution; ``high-hardcut`` is ``high`` without W (a hard
cut at R); ``nvidia`` is ``high`` with NVIDIA's sample's angle bias of 30 degrees.
Passes timed: ``gbuffer``, [``downsample``], ``ao``, ``blur``, [``upsample``].
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gipipe.backends.base import RenderResult, Settings, ao_radius_setting, setting
from gipipe.backends.gl import blur as filters
from gipipe.backends.gl.context import load_program
from gipipe.backends.gl.frames import Frame
from gipipe.backends.gl.screen_space import (ScreenSpaceBackend, ScreenSpaceSettings, ao_passes,
                                             blur_and_upsample, gbuffer_pass, read_outputs)
from gipipe.backends.passes import PassGraph

# ---- Defaults, each with why -----------------------------------------------------------------
# NVIDIA's D3D11 HBAO sample: 8 directions x 6 steps (NUM_DIRECTIONS, NUM_STEPS).
DEFAULT_DIRECTIONS = 8
DEFAULT_STEPS = 6
# No bias: the tangent is taken per sample from the mesh normal, so coplanar samples never occlude
# without one, and bias removes true occlusion (wall_foot, 96 px, 8x6, no blur: foot 0.583 at
# 0 degrees, 0.651 at 10, 0.786 at 30; AO MSE against the reference up on cornell_box, hallway and
# wall_foot with every degree, docs/realtime.md "HBAO"). NVIDIA's 30 degrees hides the faceting
# of coarse meshes: preset ``nvidia``.
DEFAULT_ANGLE_BIAS_DEG = 0.0
NVIDIA_ANGLE_BIAS_DEG = 30.0
# The paper's W(r) = 1 - r^2 / R^2: full weight at the pixel, none at R.
DEFAULT_ATTENUATION = 1.0
MAX_DIRECTIONS = 32
MAX_STEPS = 32


@dataclass(frozen=True)
class HBAOSettings(ScreenSpaceSettings):
    """What the user edits; docs/settings.md tables every field (generated from these). The
    blur, noise tile, seed and frames are `ScreenSpaceSettings`', as SSAO's."""

    directions: int = setting(DEFAULT_DIRECTIONS, unit="directions",
                              range=f"[1, {MAX_DIRECTIONS}]", tune=(4, 8, 16), cost=True,
                              doc="directions per pixel over the full circle: the paper's N_d")
    steps: int = setting(DEFAULT_STEPS, unit="samples", range=f"[1, {MAX_STEPS}]",
                         tune=(2, 4, 6, 8), cost=True,
                         doc="samples per direction: the paper's N_s (fewer where R spans "
                             "fewer pixels)")
    radius: float = ao_radius_setting()
    angle_bias: float = setting(DEFAULT_ANGLE_BIAS_DEG, unit="degrees", range="[0, 60]",
                                tune=(0.0, 10.0, 20.0, 30.0),
                                doc="added to the tangent angle t: horizons below t + bias do "
                                    "not occlude")
    attenuation: float = setting(DEFAULT_ATTENUATION, range="[0, 1]", tune=(0.0, 0.5, 1.0),
                                 doc="W(r) = 1 - attenuation r^2 / R^2 (1 = the paper's W, "
                                     "0 = a hard cut at R)")
    strength: float = setting(1.0, range="(0, 4]", tune=(0.8, 1.0, 1.25, 1.5),
                              doc="ao = 1 - strength x occlusion (NVIDIA's contrast; 1 = the "
                                  "paper's estimator)")
    # Tuned as SSAO's, but not a grid field: directions x steps x blur already set the cost.
    downsampling: int = setting(0, range="[0, 2]", tune=(0, 1),
                                doc="AO at 1/2^downsampling resolution, then the depth-aware "
                                    "upsample")


@dataclass(frozen=True)
class HBAOConstants:
    """What ``hbao.frag.glsl`` sees (uniforms and defines), derived by `hbao_constants`."""

    size: tuple[int, int]          # (w, h) pixels of the AO target
    orthographic: bool
    radius: float                  # R, world units
    radius_pixels: float           # R in pixels at view depth 1 (perspective) / any depth (ortho)
    attenuation: float
    angle_bias: tuple[float, float]  # (cos, sin) of the bias
    strength: float
    noise_size: int
    seed: int
    directions: int
    steps: int

    @property
    def defines(self) -> dict[str, int]:
        return {"HBAO_DIRECTIONS": self.directions, "HBAO_STEPS": self.steps,
                "HBAO_ORTHOGRAPHIC": int(self.orthographic)}

    @property
    def uniforms(self) -> dict[str, Any]:
        return {"u_size": self.size, "u_radius": self.radius,
                "u_radius_pixels": self.radius_pixels, "u_attenuation": self.attenuation,
                "u_angle_bias": self.angle_bias, "u_strength": self.strength,
                "u_noise_size": self.noise_size, "u_seed": self.seed}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def hbao_constants(settings: HBAOSettings, projection: np.ndarray, size: tuple[int, int], *,
                   orthographic: bool, radius: float) -> HBAOConstants:
    """Settings + camera + viewport -> the constants the shader sees (no GL, no side effects).

    projection: (4, 4) clip-from-view matrix of the G-buffer (no shear); size: (w, h) of the AO
    target in pixels; radius: the AO radius in world units, as `Backend.render` resolved it
    (`gipipe.backends.base.Backend.ao_radius`, which refuses one that is not a positive length).
    """
    w, h = (int(x) for x in size)
    # x_ndc = p00 x / -z (perspective) or p00 x (+ offset): one pixel is 2 / (p00 w) wide at depth
    # 1 (or everywhere), so R spans R p00 w / 2 pixels there.
    radius_pixels = radius * float(np.asarray(projection, np.float64)[0, 0]) * w / 2.0
    bias = math.radians(settings.angle_bias)
    return HBAOConstants(
        size=(w, h), orthographic=bool(orthographic), radius=float(radius),
        radius_pixels=float(radius_pixels), attenuation=float(settings.attenuation),
        angle_bias=(math.cos(bias), math.sin(bias)), strength=float(settings.strength),
        noise_size=int(settings.noise_size), seed=int(settings.seed),
        directions=int(settings.directions), steps=int(settings.steps))


class HBAOBackend(ScreenSpaceBackend):
    """``hbao``: horizon-based AO (Bavoil, Sainz & Dimitrov 2008). AOV: ``ao``."""

    name: ClassVar[str] = "hbao"
    Settings: ClassVar[type[Settings]] = HBAOSettings
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "low": {"directions": 4, "steps": 4},
        "medium": {"directions": 8, "steps": 4},
        "high": {"directions": 8, "steps": 6},
        "ultra": {"directions": 16, "steps": 8},
        "high-half": {"directions": 8, "steps": 6, "downsampling": 1},
        "high-hardcut": {"directions": 8, "steps": 6, "attenuation": 0.0},
        "nvidia": {"directions": 8, "steps": 6, "angle_bias": NVIDIA_ANGLE_BIAS_DEG},
        "default": {"directions": 8, "steps": 6},
    }
    effects: ClassVar[frozenset[str]] = frozenset({"ao"})
    screen_space = True
    description: ClassVar[str] = "HBAO (Bavoil, Sainz & Dimitrov 2008) on the moderngl G-buffer"

    def passes(self, scene, settings: HBAOSettings, plan):
        return PassGraph(self.name, [gbuffer_pass(), *ao_passes(settings)],
                         {"ao": ("ao_effect",)})

    def _render(self, scene, settings: HBAOSettings, plan, *, ao_radius: float,
                camera=None) -> RenderResult:
        """AO of ``scene`` through ``camera`` (default ``scene.camera``): ``settings.warmup``
        untimed frames, then ``settings.frames`` timed ones; the AOV is the last frame's."""
        constants = {}

        def body(frame: Frame, read: bool):
            targets, gbuffer, timer = frame.targets, frame.gbuffer, frame.timer
            position, normal = frame.geometry(settings.downsampling)
            c = hbao_constants(settings, gbuffer.projection, position.size,
                               orthographic=gbuffer.orthographic, radius=ao_radius)
            constants.update(c.to_dict())
            program = load_program(filters.VERTEX_SHADER, "hbao.frag.glsl", c.defines)
            raw = targets.texture(position.size)
            with timer("ao"):
                filters.draw(targets, program, [raw],
                             {"u_position": position, "u_normal": normal}, c.uniforms)
            ao = blur_and_upsample(targets, raw, None, gbuffer, settings, ao_radius, timer,
                                   packed=True)
            aovs = read_outputs({"ao": (ao, 0)}, plan) if read else {}
            return aovs, [f"hbao {settings.directions}x{settings.steps}, radius "
                          f"{ao_radius:g} world units, angle bias {settings.angle_bias:g} "
                          f"deg, at {c.size[0]}x{c.size[1]} (downsampling "
                          f"{settings.downsampling}), blur {settings.blur}"]

        result = self.frames_result(scene, settings, plan, body, camera=camera)
        result.metadata["hbao"] = constants
        return result
