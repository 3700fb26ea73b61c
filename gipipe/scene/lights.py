"""UsdLux -> radiometric quantities. The one owner of light units in gipipe (docs/lights.md).

Every backend takes its light brightness from the `Light` records made here; none re-reads
``inputs:intensity``. gipipe works in RGB "radiometric" units: a UsdLux nit is 1 W / (sr m^2),
and areas are world-space areas in stage units^2, so a scene scaled uniformly renders the same.

With ``s = intensity * 2**exposure * color`` (color includes colorTemperature when enabled):
    sphere, rect, disk  radiance  L = s                  (normalize: L = s / surface area)
    sphere treatAsPoint intensity I = s * pi r^2         (normalize: I = s / 4)
    distant             irradiance on a perpendicular surface
                        E = s * pi sin^2(angle / 2)      (normalize, or angle == 0: E = s)
    dome                radiance  L = s                  (from every direction)
    dome with texture   radiance  L(d) = s * T(d)        (T: linear lat-long image, see below)
    emissive mesh       radiance  L = emissiveColor      (UsdPreviewSurface, one-sided)
Rect and disk lights emit from their front face only (along their local -Z).

Dome textures (``inputs:texture:file``, ``inputs:texture:format`` latlong) follow UsdLux, which
follows OpenEXR's latitude-longitude map in the dome's frame (+Y the top pole): the image's left
column is longitude +pi, its right column -pi, its top row latitude +pi/2, and the direction of
(latitude, longitude) is (cos lat sin lon, sin lat, cos lat cos lon): the image's centre looks
down +Z, a quarter from its left edge +X. Mitsuba's ``envmap`` uses the same map in its local
frame (u = atan2(x, -z) / 2 pi, v = acos(y) / pi), so the dome's world rotation is its
``to_world`` unchanged. `Light.frame` is that rotation (world from dome, (3, 3)); for
DomeLight_1 with ``poleAxis`` Z (or "scene" on a Z-up stage) it includes the turn of +Y onto +Z.

The real-time backends light a surface of normal n by the dome's irradiance over pi,
E(n) / pi = (1 / pi) integral L(d) max(0, n.d) dd: the reflected radiance of a white unoccluded
Lambertian surface (a constant dome gives L). `dome_ambient_sh` prefilters it to nine
spherical-harmonic coefficients (Ramamoorthi and Hanrahan, "An Efficient Representation for
Irradiance Environment Maps", SIGGRAPH 2001, eq. 7-8 and 12).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LIGHT_TYPES = ("distant", "sphere", "point", "rect", "disk", "dome", "mesh")


@dataclass(frozen=True)
class LightInputs:
    """The UsdLux attributes that decide brightness, as authored (see `radiometric`)."""

    intensity: float = 1.0
    exposure: float = 0.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    normalize: bool = False
    enable_color_temperature: bool = False
    color_temperature: float = 6500.0


@dataclass(frozen=True, eq=False)
class Light:
    """One light in world space. Exactly one of radiance / irradiance / intensity is set.

    position: (3,) world; normal: (3,) unit emission axis (local -Z) for rect/disk/distant (for
    distant it is the direction light travels); axis_u, axis_v: (3,) world half-extent vectors of
    a rect (half width, half height) or the radius vectors of a disk; radius: world units.
    radiance: (3,) W/(sr unit^2); irradiance: (3,) W/unit^2 (distant); intensity: (3,) W/sr (point).
    """

    path: str
    type: str
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    axis_u: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis_v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.0
    angle_deg: float = 0.0
    radiance: np.ndarray | None = None
    irradiance: np.ndarray | None = None
    intensity: np.ndarray | None = None
    mesh_index: int | None = None   # for type "mesh": index into Scene.meshes
    texture: np.ndarray | None = None   # dome: (h, w, 3) float32 linear lat-long multiplier of
    #                                     radiance (module doc); None for a constant dome.
    #                                     rect: the RectLight texture divided by its mean, row 0
    #                                     = top of the file = local +Y edge, columns along +X;
    #                                     ``radiance`` is then the rectangle's mean radiance
    texture_path: str = ""               # dome, rect: the resolved texture asset (for messages)
    frame: np.ndarray = field(default_factory=lambda: np.eye(3))   # dome: world from dome

    @property
    def area(self) -> float:
        """World-space emitting area (units^2) of sphere/rect/disk lights; 0 otherwise."""
        if self.type == "sphere":
            return 4.0 * np.pi * self.radius ** 2
        if self.type == "rect":
            return 4.0 * float(np.linalg.norm(np.cross(self.axis_u, self.axis_v)))
        if self.type == "disk":
            return np.pi * float(np.linalg.norm(self.axis_u) * np.linalg.norm(self.axis_v))
        return 0.0

    def power(self) -> np.ndarray | None:
        """Emitted power (3,) in W for finite lights (pi L A for Lambertian emitters, 4 pi I)."""
        if self.type == "point":
            return 4.0 * np.pi * self.intensity
        if self.type in ("sphere", "rect", "disk") and self.radiance is not None:
            return np.pi * self.radiance * self.area
        return None

    def emits(self) -> bool:
        """Whether the light gives any light: some channel of its radiance, irradiance or
        intensity above 0 (with its texture, where it has one, somewhere above 0). Renderers
        leave a light that does not out: intensity 0 is valid, and its answer is the scene
        without that light (Mitsuba's envmap of an all-zero image has no sampling
        distribution, and every sample of it was NaN)."""
        value = next((v for v in (self.radiance, self.irradiance, self.intensity)
                      if v is not None), None)
        if value is None or not np.any(np.asarray(value, np.float64) > 0):
            return False
        if self.texture is not None:
            scaled = np.asarray(self.texture, np.float64) * np.asarray(value, np.float64)
            return bool(np.any(scaled > 0))
        return True

    def describe(self) -> dict:
        """JSON-ready summary (used by ``gipipe info``)."""
        out: dict = {"path": self.path, "type": self.type}
        if self.power() is not None:
            out["power"] = [float(x) for x in self.power()]
        for key in ("radiance", "irradiance", "intensity"):
            value = getattr(self, key)
            if value is not None:
                out[key] = [float(x) for x in value]
        if self.texture is not None:
            out["texture"] = self.texture_path
            # A rect's record radiance is its texture's mean already (the texture over its mean).
            mean = dome_mean_radiance(self) if self.type == "dome" else self.radiance
            out["mean_radiance"] = [float(x) for x in mean]
        return out


def blackbody_rgb(kelvin: float) -> np.ndarray:
    """Linear Rec.709 colour of a blackbody, normalised so 6500 K is white (approximation).

    Uses the Planckian-locus fit of Kang et al. (2002) to CIE xy, then XYZ -> linear sRGB.
    """
    t = float(np.clip(kelvin, 1000.0, 10000.0))

    def xy(temp: float):
        if temp <= 4000:
            x = -0.2661239e9 / temp**3 - 0.2343589e6 / temp**2 + 0.8776956e3 / temp + 0.179910
        else:
            x = -3.0258469e9 / temp**3 + 2.1070379e6 / temp**2 + 0.2226347e3 / temp + 0.240390
        if temp <= 2222:
            y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
        elif temp <= 4000:
            y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
        else:
            y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
        return x, y

    def rgb(temp: float) -> np.ndarray:
        x, y = xy(temp)
        xyz = np.array([x / y, 1.0, (1 - x - y) / y])
        m = np.array([[3.2404542, -1.5371385, -0.4985314],
                      [-0.9692660, 1.8760108, 0.0415560],
                      [0.0556434, -0.2040259, 1.0572252]])
        return np.maximum(m @ xyz, 0.0)

    return rgb(t) / rgb(6500.0)


def scaled_emission(inputs: LightInputs) -> np.ndarray:
    """``s = intensity * 2^exposure * color`` (3,) float64, the quantity every light type starts
    from. Exact where the result is: 2^exposure is applied last, as a power-of-two scaling, so
    ``exposure = 1100`` (2^1100 overflows float64) with intensity 0 is 0, a value beyond float64
    is inf (`range_problem` refuses it), and nothing raises."""
    color = np.asarray(inputs.color, dtype=np.float64)
    if inputs.enable_color_temperature:
        color = color * blackbody_rgb(inputs.color_temperature)
    whole = math.floor(inputs.exposure)
    fraction = 2.0 ** (inputs.exposure - whole)                      # in [1, 2)
    return np.array([_ldexp(inputs.intensity * c * fraction, whole) for c in color])


def _ldexp(value: float, exponent: int) -> float:
    """value * 2^exponent, signed inf where that is beyond float64 (math.ldexp raises)."""
    try:
        return math.ldexp(value, exponent)
    except OverflowError:
        return math.copysign(math.inf, value)


def radiometric(light_type: str, inputs: LightInputs, *, area: float = 0.0, radius: float = 0.0,
                angle_deg: float = 0.0) -> dict[str, np.ndarray]:
    """Convert UsdLux inputs to the radiometric quantity of ``light_type`` (module doc table).

    area: world-space emitting area (units^2) for sphere/rect/disk; radius: world radius of a
    sphere treated as a point. Returns ``{"radiance"|"irradiance"|"intensity": (3,) float64}``.
    """
    with np.errstate(over="ignore"):   # a quantity beyond float64 is inf: `range_problem`
        return _radiometric(light_type, scaled_emission(inputs), inputs.normalize, area,
                            radius, angle_deg)


def _radiometric(light_type: str, s: np.ndarray, normalize: bool, area: float, radius: float,
                 angle_deg: float) -> dict[str, np.ndarray]:
    if light_type in ("sphere", "rect", "disk"):
        return {"radiance": s / area if (normalize and area > 0) else s}
    if light_type == "point":
        return {"intensity": s / 4.0 if normalize else s * np.pi * np.float64(radius) ** 2}
    if light_type == "distant":
        if normalize or angle_deg <= 0.0:
            return {"irradiance": s}
        return {"irradiance": s * np.pi * np.sin(np.radians(angle_deg) / 2.0) ** 2}
    if light_type == "dome":
        return {"radiance": s}
    raise ValueError(f"unknown light type {light_type!r}")


# The largest radiance, irradiance or intensity (any channel, with its texture's brightest
# texel) a light may have. Renderers and the scorer hold pixels in float32 and square them (the
# MSE's squared differences, a reference pixel's variance over its samples), and a pixel lit by
# a light is about as bright as its quantity (L for an area or dome light, E / pi for a distant
# one): (2 x 1e16)^2 x 2^16 samples = 2.6e37 stays below float32's 3.4e38, where 5e29 nits made
# every MSE inf. 1e16 is ten million times the sun's disc (1.6e9 nits).
MAX_LIGHT_QUANTITY = 1e16


def range_problem(light: Light) -> str | None:
    """Why ``light`` cannot be rendered (the text of the loader's one-line error), or None: a
    radiance, irradiance or intensity (times its texture's brightest texel) that is not finite
    or above `MAX_LIGHT_QUANTITY` in magnitude. A light of quantity 0 is valid (`Light.emits`)."""
    for key in ("radiance", "irradiance", "intensity"):
        value = getattr(light, key)
        if value is None:
            continue
        value = np.abs(np.asarray(value, np.float64))
        if light.texture is not None and light.texture.size:
            value = value * float(np.max(np.abs(light.texture)))
        largest = float(np.max(value)) if np.all(np.isfinite(value)) else math.inf
        if largest > MAX_LIGHT_QUANTITY:
            # Three digits, or as many as it takes to tell it from the bound (an authored 1e16
            # is 1.00000003e16 once stored as a float32).
            what = "beyond float64" if largest == math.inf else next(
                text for text in (f"{largest:.{d}g}" for d in (3, 9, 17))
                if float(text) > MAX_LIGHT_QUANTITY)
            textured = " times its texture's brightest texel" if light.texture is not None \
                else ""
            return (f"light {key}{textured} is {what}; at most {MAX_LIGHT_QUANTITY:.0e} fits "
                    f"what renderers and scores hold in float32 (docs/lights.md, Range)")
    return None


def dome_radiance(lights) -> np.ndarray:
    """(3,) float64 radiance of the background: the summed DomeLight radiance (zeros without a
    dome); a textured dome adds its mean over the sphere (`dome_mean_radiance`). What every
    backend puts in ``emission`` (and ``beauty``) where a camera ray hits nothing
    (`gipipe.backends.base`, "Background")."""
    total = np.zeros(3)
    for light in lights:
        if light.type == "dome" and light.radiance is not None:
            total += dome_mean_radiance(light)
    return total


def latlong_directions(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (h, w, 3) in the dome's frame of each texel centre of a lat-long map
    (module doc), and each texel's solid angle (h, 1) [sr]."""
    lat = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    lon = np.pi - 2 * np.pi * (np.arange(width) + 0.5) / width
    cl = np.cos(lat)[:, None]
    d = np.stack(np.broadcast_arrays(cl * np.sin(lon)[None, :], np.sin(lat)[:, None],
                                     cl * np.cos(lon)[None, :]), axis=-1)
    edges = np.pi / 2 - np.pi * np.arange(height + 1) / height     # exact per-row solid angle
    solid_angle = ((np.sin(edges[:-1]) - np.sin(edges[1:])) * (2 * np.pi / width))[:, None]
    return d, solid_angle


def dome_mean_radiance(light: Light) -> np.ndarray:
    """(3,) the dome's radiance averaged over the sphere of directions (L for a constant dome)."""
    s = np.asarray(light.radiance, np.float64)
    if light.texture is None:
        return s
    h, w = light.texture.shape[:2]
    _, solid_angle = latlong_directions(h, w)
    weighted = (np.asarray(light.texture, np.float64) * solid_angle[..., None]).sum((0, 1))
    return s * weighted / (4 * np.pi)


def dome_lookup(light: Light, directions: np.ndarray) -> np.ndarray:
    """Radiance (n, 3) of a dome light arriving from world ``directions`` (n, 3) (unit vectors
    pointing away from the scene, towards the sky), nearest texel."""
    s = np.asarray(light.radiance, np.float64)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    if light.texture is None:
        return np.broadcast_to(s, d.shape).copy()
    local = d @ np.asarray(light.frame, np.float64)      # frame.T @ d for each row
    h, w = light.texture.shape[:2]
    u = np.mod(np.arctan2(local[:, 0], -local[:, 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(local[:, 1], -1.0, 1.0)) / np.pi
    col = np.minimum((u * w).astype(np.int64), w - 1)
    row = np.minimum((v * h).astype(np.int64), h - 1)
    return s * np.asarray(light.texture, np.float64)[row, col, :3]


def dome_background(lights, directions: np.ndarray) -> np.ndarray | None:
    """Radiance (..., 3) of the dome lights seen along world ``directions`` (..., 3), or None
    when no dome has a texture (the background is then the constant `dome_radiance`)."""
    domes = [l for l in lights if l.type == "dome" and l.radiance is not None]
    if not any(l.texture is not None for l in domes):
        return None
    d = np.asarray(directions, np.float64)
    total = np.zeros((d.reshape(-1, 3).shape[0], 3))
    for light in domes:
        total += dome_lookup(light, d.reshape(-1, 3))
    return total.reshape(d.shape)


def sh9(d: np.ndarray) -> np.ndarray:
    """The nine real spherical harmonics (..., 9) at unit directions d (..., 3)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
                     1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1),
                     1.092548 * x * z, 0.546274 * (x * x - y * y)], axis=-1)


# Ramamoorthi and Hanrahan's convolution with the clamped cosine, divided by pi (irradiance ->
# reflected radiance of a white Lambertian surface): A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4.
SH_BAND_SCALE = np.array([1.0, 2 / 3, 2 / 3, 2 / 3, 0.25, 0.25, 0.25, 0.25, 0.25])


def dome_ambient_sh(lights) -> np.ndarray:
    """(9, 3) spherical-harmonic coefficients, in world space, of E(n) / pi summed over the dome
    lights (module doc): ``ambient(n) = sh9(n) @ coefficients``. A constant dome L gives
    coefficient 0 = L / 0.282095 and zeros elsewhere, so ambient(n) = L exactly."""
    total = np.zeros((9, 3))
    for light in lights:
        if light.type != "dome" or light.radiance is None:
            continue
        s = np.asarray(light.radiance, np.float64)
        if light.texture is None:
            total[0] += s / 0.282095
            continue
        h, w = light.texture.shape[:2]
        d, solid_angle = latlong_directions(h, w)
        world = d @ np.asarray(light.frame, np.float64).T
        weights = np.asarray(light.texture, np.float64)[..., :3] * solid_angle[..., None]
        projected = np.einsum("hwk,hwc->kc", sh9(world), weights)   # c_lm = sum T Y dw
        total += projected * s * SH_BAND_SCALE[:, None]
    return total


def dome_ambient(lights, normals: np.ndarray) -> np.ndarray:
    """E(n) / pi (n, 3) of the dome lights at world unit ``normals`` (n, 3) (module doc)."""
    return sh9(np.asarray(normals, np.float64).reshape(-1, 3)) @ dome_ambient_sh(lights)
