"""The one shape every backend has (docs/contributing.md, "Backends").

A backend is a class with a ``name``, a frozen ``Settings`` dataclass, named ``presets``, the set
of effects it can produce, and ``_render(scene, settings, plan, *, ao_radius) -> RenderResult``,
its passes. Its ``monte_carlo`` and ``screen_space`` flags (with ``effects``) are what the tests
select it by. A backend may declare its passes (`Backend.passes`, `gipipe.backends.passes`):
what each reads and writes, so `Backend.schedule` runs only those the plan's AOVs need (the GL
backends do). docs/adding-a-backend.md walks through one.

Settings declare themselves: each field is one `setting` (default, unit, range or choices,
one-line doc), from which `Settings` derives validation, ``--set`` coercion, the stage
attributes ``gipipe:<backend>:<camelCase>`` (`stage_settings`) and docs/settings.md
(`settings_table`, `settings_markdown`). The registry (`gipipe.backends.registry`) sits below
this module: it names the backends, and the stage-wide checks here ask it for the others'
settings. `Backend.render` is the template every caller goes through: it prunes the
plan, resolves the AO radius (`resolve_ao_radius`), and gives the result its preset's name,
the units of `AOV_UNITS` and a finiteness check, once for every backend.

AOV contract (identical in every backend; `gipipe.scene.effects.AO_DEFINITION` is its one owner):
    ao        (h, w)    1 = unoccluded; cosine-weighted hemisphere visibility about the mesh's
                        shading normal (a normal map tilts the light's shading, not AO), rays
                        bounded by the stage's ``gipipe:ao:radius`` (world units).
    direct    (h, w, 3) radiance from direct lighting with shadows [W / (sr unit^2)].
    indirect  (h, w, 3) the rest of the reflected radiance (bounces >= 1).
    emission  (h, w, 3) radiance emitted by the visible surface itself.
    beauty    (h, w, 3) direct + indirect + emission: all the radiance the camera sees.
                        Emission is always part of it, whether or not the plan asks for the
                        ``emission`` AOV (as a path tracer's beauty has it).
Images are row 0 = top, column 0 = left, pixel (i, j) centred at (i + 0.5, j + 0.5) on the
camera window (`gipipe.scene.camera.Camera`).

Conventions every backend keeps (the one place they are written; tests/test_conventions.py
checks each in every registered backend):

Background. Where the camera ray hits nothing: ao = 1 (nothing occludes), direct = indirect =
    0, emission = beauty = the dome's radiance (`gipipe.scene.lights.dome_radiance`; 0 without a
    DomeLight; along the ray, `gipipe.scene.lights.dome_background`, for a textured dome).
Light shapes. A sphere, rect or disk light is a real emitter in the scene: the camera sees it
    with its radiance in ``emission`` (rect and disk from their front only, the side they emit
    to, `gipipe.scene.lights`; seen from behind they are black), it is black as a receiver
    (albedo 0: direct = indirect = 0 on it), and it occludes like any geometry: shadows of the other
    lights and AO rays (not its own light). Its AO is that of any surface. Mitsuba's sphere /
    rectangle / disk shapes give this in the reference and the bake; the GL G-buffer draws
    `gipipe.scene.lightshapes` triangles. Point and distant lights have no shape.
Back faces. A face seen from behind is shaded about its normal turned towards the viewer. On a
    single-sided mesh (``doubleSided = false``, USD's default) it reflects nothing and emits
    nothing (direct = indirect = emission = 0, as Mitsuba's one-sided BSDFs and emitters) but
    still occludes; its ``ao`` is the AO about that viewer-facing normal, as the reference's AO
    integrator takes it (the bake keeps an ``ao_back`` lightmap for it). On a double-sided mesh
    the back is shaded like a front.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import numbers
import re
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from gipipe.backends.registry import available_backends, get_backend
from gipipe.errors import BackendUnavailable, GipipeError, SettingsError, StageError
from gipipe.llvm import LLVMNotFound, require_libllvm

AOV_NAMES = ("ao", "direct", "indirect", "emission", "beauty")
SCALAR_AOVS = frozenset({"ao"})

# The unit of every AOV, written here only: `Backend.render` stamps them on each result, so a
# backend adds its images without units. AO is a fraction of the hemisphere (dimensionless);
# radiance is per steradian and per square stage unit (`gipipe.scene.lights`).
RADIANCE_UNIT = "W/(sr unit^2)"
AOV_UNITS = {"ao": "1", "direct": RADIANCE_UNIT, "indirect": RADIANCE_UNIT,
             "emission": RADIANCE_UNIT, "beauty": RADIANCE_UNIT, "bent_normal": "1"}

# The gipipe attributes of the RenderSettings prim that are not backend settings (`gipipe.scene`
# reads them). Any other ``gipipe:*`` attribute there must be ``gipipe:<backend>:<setting>``.
STAGE_ATTRIBUTES = ("gipipe:effects", "gipipe:ao:radius", "gipipe:bake:uvPrimvar")


# --------------------------------------------------------------------------------------------
# Settings that declare themselves
# --------------------------------------------------------------------------------------------

_RANGE = re.compile(r"^\s*([\[(])\s*([-+0-9.e]+|-inf)\s*,\s*([-+0-9.e]+|inf)\s*([\])])\s*$")


@dataclass(frozen=True)
class Range:
    """An interval written as in maths: ``"[1, 32]"``, ``"(0, 1]"``, ``"[0, inf)"``."""

    text: str
    low: float
    high: float
    low_open: bool
    high_open: bool

    @classmethod
    def parse(cls, text: str) -> "Range":
        match = _RANGE.match(text)
        if match is None:
            raise ValueError(f"range {text!r}: expected e.g. [1, 32], (0, 1] or [0, inf)")
        left, low, high, right = match.groups()
        return cls(text.strip(), float(low), float(high), left == "(", right == ")")

    def __contains__(self, value) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return bool(above and below)


@dataclass(frozen=True)
class Declaration:
    """What one `setting` declares: the field's unit, range or choices, and its one-line doc.

    stage: settable by the stage's ``gipipe:<backend>:<camelCase>`` attribute (False for what
    names this machine or run rather than the picture: folders, the Mitsuba variant).
    preset: compared when naming the preset some settings match (False for where and how long
    rather than how: the AO radius, the number of frames).
    role: what the pipeline reads or sets it as, whatever the field's name: "ao_radius" (0 = the
    stage's ``gipipe:ao:radius``, resolved by `Backend.render`), "preset" (`Backend.settings_for`
    writes the preset's name into it), "seed" (a Monte Carlo estimate's seed, which ``--seed``
    sets), "spp" (samples per pixel), "cache" (a cache folder; "off" disables it),
    "pixel_sampling" (where camera rays go in a pixel), else "".
    tune: the values ``gipipe tune`` tries for it (ascending for numbers), None when it is not
    tuned; cost: one of the fields that set a frame's cost, whose values' product is the
    search's grid (docs/tuning.md).
    """

    doc: str
    unit: str = ""
    range: Range | None = None
    choices: tuple[str, ...] | None = None
    stage: bool = True
    preset: bool = True
    role: str = ""
    tune: tuple | None = None
    cost: bool = False


_DECLARATION = "gipipe.setting"


def setting(default, *, doc: str, unit: str = "", range: str | None = None,
            choices: tuple[str, ...] | None = None, stage: bool = True, preset: bool = True,
            role: str = "", tune: tuple | bool | None = None, cost: bool = False):
    """One field of a backend's `Settings`, declared once: its default, ``unit``, ``range``
    (``"[1, 32]"``, ``"(0, 1]"``, ``"[0, inf)"``) or ``choices``, and a one-line ``doc``.

    From it `Settings` derives validation, the coercion of ``--set KEY=VALUE`` strings, the
    stage attribute ``gipipe:<backend>:<camelCase>``, the table of docs/settings.md and the
    search space of ``gipipe tune``: ``tune`` is the values it tries (``True``: every value the
    declaration allows, a flag's two or the choices), ``cost=True`` marks a field that sets the
    frame's cost (the grid's). Say why a default is what it is in a comment above the field (or
    in the doc when it is short).
    """
    parsed = Range.parse(range) if range is not None else None
    choices = tuple(choices) if choices is not None else None
    if tune is True:
        tune = (False, True) if isinstance(default, bool) else choices
    if tune is not None:
        tune = tuple(tune)
        outside = [v for v in tune if (parsed is not None and v not in parsed)
                   or (choices is not None and v not in choices)]
        if len(tune) < 2 or outside:
            raise ValueError(f"tune={tune!r}: needs two values or more, each within "
                             f"{parsed.text if parsed else choices}")
    elif cost:
        raise ValueError("cost=True marks a tuned field: give it tune=")
    declared = Declaration(doc, unit, parsed, choices, stage, preset, role, tune, cost)
    return field(default=default, metadata={_DECLARATION: declared})


def ao_radius_setting(doc: str = "AO ray length; 0 = the stage's gipipe:ao:radius"):
    """The AO radius field: world units, 0 = the stage's ``gipipe:ao:radius``, resolved once by
    `Backend.render` (`resolve_ao_radius`)."""
    return setting(0.0, unit="world units", range="[0, inf)", doc=doc, preset=False,
                   role="ao_radius")


def frames_setting(default: int = 3):
    """The timed frames of a real-time backend (each pass reports its median over them)."""
    return setting(default, unit="frames", range="[1, 100]", preset=False,
                   doc="timed frames; each pass reports the median over them")


def warmup_setting(default: int = 1):
    """Untimed frames before the timed ones (shader compilation, uploads, caches)."""
    return setting(default, unit="frames", range="[0, 10]", preset=False,
                   doc="untimed frames first (shader compilation, uploads)")


def frames_metadata(settings) -> dict[str, int]:
    """``metadata["frames"]`` of a real-time backend's result: the timed and warm-up frames
    (`frames_setting`, `warmup_setting`), one shape for every backend."""
    return {"timed": int(settings.frames), "warmup": int(getattr(settings, "warmup", 0))}


def snake_case(camel: str) -> str:
    """``shadowMapSize`` -> ``shadow_map_size``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", camel).lower()


def camel_case(snake: str) -> str:
    """``shadow_map_size`` -> ``shadowMapSize`` (the name of a stage attribute)."""
    head, *rest = snake.split("_")
    return head + "".join(word[:1].upper() + word[1:] for word in rest)


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(hint) -> str:
    return getattr(hint, "__name__", str(hint))


def _coerce(hint, value):
    """``value`` as the declared type (strings from the CLI, numbers from the stage); raises
    ValueError when it is not one. Integer-valued floats are ints; 0 / 1 are bools."""
    if isinstance(value, np.generic):
        value = value.item()
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ValueError(value)
    if hint is int:
        if isinstance(value, bool):
            raise ValueError(value)
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(value)
        return int(value)
    if hint is float:
        if isinstance(value, bool):
            raise ValueError(value)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(value)
        return value
    return value


def _problem(name: str, hint, declared: Declaration | None, value) -> str | None:
    """What is wrong with ``value`` for field ``name`` (``"name=value is outside [1, 32]"``),
    or None."""
    kinds = {bool: (bool, np.bool_), int: numbers.Integral, float: numbers.Real, str: str}
    if hint in kinds and (not isinstance(value, kinds[hint])
                          or (hint in (int, float) and isinstance(value, (bool, np.bool_)))):
        return f"setting {name}={value!r} is not a {_type_name(hint)}"
    if declared is None:
        return None
    if isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)):
        if not math.isfinite(value):
            return f"{name}={value!r} is not finite" + (
                f" (range {declared.range.text})" if declared.range else "")
        if declared.range is not None and value not in declared.range:
            return f"{name}={value!r} is outside {declared.range.text}"
    if declared.choices is not None and value not in declared.choices:
        return f"{name}={value!r} is not one of {', '.join(declared.choices)}"
    return None


@dataclass(frozen=True)
class Settings:
    """Base for backend settings: frozen, validated, unknown keys rejected, round-trips through
    dicts. Declare each field with `setting` (unit, range or choices, one-line doc); a rule
    between fields goes in `check`."""

    def __post_init__(self):
        declared = self.declarations()
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            problem = _problem(f.name, hints.get(f.name), declared.get(f.name),
                               getattr(self, f.name))
            if problem is not None:
                raise SettingsError(f"{type(self).__qualname__}: {problem}")
        self.check()

    def check(self) -> None:
        """Rules between fields (an option that needs another one off); raise `SettingsError`."""

    @classmethod
    def declarations(cls) -> dict[str, Declaration]:
        """{field name: `Declaration`} of the fields declared with `setting`."""
        return {f.name: f.metadata[_DECLARATION] for f in dataclasses.fields(cls)
                if _DECLARATION in f.metadata}

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def field_with_role(cls, role: str) -> str | None:
        """The field declared with ``role`` (`Declaration`), or None."""
        return next((n for n, d in cls.declarations().items() if d.role == role), None)

    def role_value(self, role: str, default: Any = None) -> Any:
        """The value of the field declared with ``role``; ``default`` without one."""
        name = self.field_with_role(role)
        return default if name is None else getattr(self, name)

    def replace_role(self, role: str, value: Any):
        """A copy with the field declared with ``role`` set to ``value`` (`SettingsError`
        without one)."""
        name = self.field_with_role(role)
        if name is None:
            raise SettingsError(f"{type(self).__name__} declares no {role} setting")
        return self.replace(**{name: value})

    @classmethod
    def coerce(cls, name: str, value: Any) -> Any:
        """``value`` (a ``--set`` string, a stage or preset value) as field ``name``'s type;
        `SettingsError` naming the setting when it is not one."""
        hint = _hints(cls).get(name)
        try:
            return _coerce(hint, value)
        except (TypeError, ValueError):
            raise SettingsError(f"{cls.__qualname__}: setting {name}={value!r} is not a "
                                f"{_type_name(hint)}") from None

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None, **overrides: Any):
        merged = dict(values or {}, **overrides)
        names = cls.names()
        unknown = sorted(set(merged) - set(names))
        if unknown:
            raise SettingsError(
                f"{cls.__qualname__}: unknown setting(s) {', '.join(unknown)}; "
                f"valid: {', '.join(sorted(names))}")
        return cls(**{k: cls.coerce(k, v) for k, v in merged.items()})

    @classmethod
    def from_stage(cls, backend: str, attribute: str, value: Any, file, prim) -> tuple[str, Any]:
        """(field name, value) of the stage attribute ``gipipe:<backend>:<camelCase>``;
        `StageError` naming the file, the prim and the attribute when no stage-settable field
        has that name or the value does not fit it."""
        camel = attribute.split(":")[-1]
        name = snake_case(camel)
        declared = cls.declarations()
        settable = sorted(n for n in cls.names() if declared.get(n, Declaration("")).stage)
        if name not in settable or camel_case(name) != camel:
            valid = [f"gipipe:{backend}:{camel_case(n)}" for n in settable]
            close = difflib.get_close_matches(attribute, valid, n=1)
            raise StageError(file, f"unknown attribute {attribute}"
                             + (f" (did you mean {close[0]}?)" if close else "")
                             + f"; backend {backend}'s are {', '.join(valid)}", prim)
        hint = _hints(cls).get(name)
        try:
            value = _coerce(hint, value)
            problem = _problem(name, hint, declared.get(name), value)
        except (TypeError, ValueError):
            problem = f"setting {name}={value!r} is not a {_type_name(hint)}"
        if problem is not None:
            raise StageError(file, f"{attribute}: {problem}", prim)
        return name, value

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any):
        return type(self).from_dict(self.to_dict(), **changes)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @property
    def preset_label(self) -> str | None:
        """The preset `Backend.settings_for` built these settings from (None otherwise).
        Not a field: two presets may give equal settings, and equal settings compare equal."""
        return self.__dict__.get("_preset")


def settings_table(settings_class: type[Settings]) -> str:
    """The Markdown table of a Settings class, one row per field: its name, stage attribute
    (``gipipe:<backend>:`` + this), type, default, unit, range or choices, the values
    ``gipipe tune`` tries (``grid``: a cost field) and doc."""
    declared = settings_class.declarations()
    hints = _hints(settings_class)

    def cell(text) -> str:
        return str(text).replace("|", "\\|")

    tunes = any(d.tune is not None for d in declared.values())   # the column only where used
    head = ["setting", "stage attribute", "type", "default", "unit", "range"]
    head += ["tuned over", "meaning"] if tunes else ["meaning"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for f in dataclasses.fields(settings_class):
        d = declared.get(f.name, Declaration(""))
        allowed = ", ".join(d.choices) if d.choices else d.range.text if d.range else ""
        stage = f"`{camel_case(f.name)}`" if d.stage else "(not read)"
        cells = [f"`{f.name}`", stage, _type_name(hints.get(f.name)), f"`{f.default!r}`",
                 cell(d.unit), cell(allowed)]
        if tunes:
            cells.append("" if d.tune is None else cell(", ".join(map(str, d.tune))
                                                        + (" (grid)" if d.cost else "")))
        rows.append("| " + " | ".join(cells + [cell(d.doc)]) + " |")
    return "\n".join(rows) + "\n"


def resolve_ao_radius(setting_value: float, stage_radius: float) -> float:
    """The AO radius in world units: a setting of 0 means the stage's ``gipipe:ao:radius``
    (which `gipipe.scene` defaults to 0.1 x the scene diagonal when the stage authors none)."""
    radius = float(setting_value) if setting_value > 0 else float(stage_radius)
    if not (math.isfinite(radius) and radius > 0):
        raise SettingsError(f"AO radius {radius} is not a positive length")
    return radius


SETTINGS_DOC_INTRO = """# Backend settings

Generated by `scripts/settings_table.py` from each backend's `Settings` declarations
(`gipipe.backends.base.setting`): do not edit by hand; tests/test_settings.py checks that this
file is what the declarations give.

A setting comes, the later winning, from the backend's preset (`--preset`), from the stage's
RenderSettings prim (`gipipe:<backend>:<camelCase>`, e.g. `custom uniform int
gipipe:gtao:slices = 4`) and from the command line (`--set slices=4`). Every value is checked
against its type and range; a stage attribute gipipe does not know, or out of range, stops the
render naming the file, the prim and the attribute. Besides these, the stage's RenderSettings
prim may hold `gipipe:effects`, `gipipe:ao:radius` and `gipipe:bake:uvPrimvar`
(docs/scene-model.md). An AO radius of 0 means the stage's `gipipe:ao:radius`.

*Tuned over* lists the values `gipipe tune` tries for a field (docs/tuning.md); *(grid)* marks
the fields that set a frame's cost, whose values' product is the search's first round.
"""


def settings_markdown() -> str:
    """docs/settings.md: one table per registered backend, generated from its declarations."""
    parts = [SETTINGS_DOC_INTRO]
    for name in sorted(available_backends()):
        backend = get_backend(name)
        parts.append(f"\n## {name}\n\n{backend.description}. Stage attributes "
                     f"`gipipe:{name}:<camelCase>`; presets: "
                     f"{', '.join(f'`{p}`' for p in backend.presets)}.\n\n"
                     + settings_table(backend.Settings))
    return "".join(parts)


def stage_settings(scene) -> dict[str, dict[str, Any]]:
    """{backend: {setting: value}} of every ``gipipe:<backend>:<camelCase>`` attribute on the
    stage's RenderSettings prim. Every ``gipipe:*`` attribute there is checked, whichever
    backend renders: an unknown name or a value out of range is a `StageError` naming the file,
    the prim and the attribute."""
    file, prim = scene.path, scene.settings.prim
    backends = available_backends()
    found: dict[str, dict[str, Any]] = {}
    for attribute, value in sorted(scene.settings.attributes.items()):
        if attribute in STAGE_ATTRIBUTES:
            continue
        parts = attribute.split(":")
        if len(parts) != 3 or parts[1] not in backends:
            close = difflib.get_close_matches(attribute, STAGE_ATTRIBUTES, n=1)
            raise StageError(file, f"unknown attribute {attribute}"
                             + (f" (did you mean {close[0]}?)" if close else "")
                             + "; gipipe reads "
                             f"{', '.join(STAGE_ATTRIBUTES)} and gipipe:<backend>:<setting> "
                             f"for the backends {', '.join(sorted(backends))}", prim)
        name, value = get_backend(parts[1]).Settings.from_stage(parts[1], attribute, value,
                                                                file, prim)
        found.setdefault(parts[1], {})[name] = value
    return found


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------

@dataclass
class AOV:
    """One named image. ``data``: (h, w) for scalar AOVs, (h, w, 3) for colour; float32."""

    name: str
    data: np.ndarray
    unit: str = ""
    variance: np.ndarray | None = None  # same shape as data: per-pixel variance of the estimate

    @property
    def channels(self) -> int:
        return 1 if self.data.ndim == 2 else self.data.shape[2]


# Passes whose work one render does for many (`RenderResult.bake_ms`): the bake's lightmaps
# (``bake*``) and what a shot or sweep shares because nothing it reads moves (``static_*``:
# raster's static shadow maps, `gipipe.backends.gl.shadow_cache`).
ONE_OFF_PREFIXES = ("bake", "static_")


def is_one_off_pass(name: str) -> bool:
    """Whether pass ``name`` is a one-off cost rather than a per-frame one."""
    return name.startswith(ONE_OFF_PREFIXES)


@dataclass
class RenderResult:
    """What a backend returns, and the one result the pipeline scores, writes
    (`gipipe.render.write_result`) and reads back (`gipipe.render.read_result`): named AOVs,
    per-pass timings (ms) and free-form metadata. One-off passes (`is_one_off_pass`: ``bake*``,
    ``static_*``) are precomputation (`bake_ms`), the others the per-frame cost (`frame_ms`). A mean of two
    independent renders (`mean_of`) keeps both as ``halves``."""

    backend: str
    preset: str
    settings: Settings
    aovs: dict[str, AOV] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    clock: str = "wall"  # how timings were measured ("wall" or "gpu-timer-query")
    metadata: dict[str, Any] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)  # e.g. which integrators ran and why
    halves: tuple["RenderResult", "RenderResult"] | None = None  # a mean: its two renders

    def add(self, name: str, data: np.ndarray, unit: str | None = None,
            variance: np.ndarray | None = None):
        """Add an AOV; its unit is `AOV_UNITS`' unless given (an AOV the contract lacks)."""
        self.aovs[name] = AOV(name, np.ascontiguousarray(data, dtype=np.float32),
                              AOV_UNITS.get(name, "") if unit is None else unit,
                              None if variance is None else np.ascontiguousarray(variance, np.float32))

    @property
    def time_ms(self) -> float:
        return float(sum(self.timings_ms.values()))

    @property
    def cached(self) -> bool:
        """Read from a cache: the timings measure the read, not the render."""
        return self.metadata.get("cache") == "hit"

    @property
    def bake_ms(self) -> float | None:
        """One-off precomputation (`is_one_off_pass`); None when unknown (cached)."""
        return None if self.cached else sum(v for k, v in self.timings_ms.items()
                                            if is_one_off_pass(k))

    @property
    def frame_ms(self) -> float | None:
        """The per-frame cost: every pass but the one-off passes; None when unknown (cached)."""
        return None if self.cached else self.time_ms - self.bake_ms

    @property
    def images(self) -> dict[str, np.ndarray]:
        return {name: aov.data for name, aov in self.aovs.items()}

    @property
    def variances(self) -> dict[str, np.ndarray]:
        return {name: aov.variance for name, aov in self.aovs.items() if aov.variance is not None}

    @property
    def settings_json(self) -> str:
        return self.settings.to_json()

    def non_finite(self) -> dict[str, int]:
        """{aov: non-finite values}: those the backend replaced (``metadata["non_finite"]``,
        the reference's guard) plus those still in the image."""
        replaced = self.metadata.get("non_finite", {})
        return {name: int(replaced.get(name, 0)) + int(np.count_nonzero(~np.isfinite(aov.data)))
                for name, aov in self.aovs.items()}

    @classmethod
    def mean_of(cls, first: "RenderResult", second: "RenderResult") -> "RenderResult":
        """The mean of two independent renders: images (r1 + r2) / 2, variances (v1 + v2) / 4
        (the variance of the mean), labelled as the first; timings and non-finite counts are
        the two renders' sums; keeps both as ``halves``."""
        mean = cls(first.backend, first.preset, first.settings, halves=(first, second),
                   clock=first.clock)
        for name, aov in first.aovs.items():
            other = second.aovs.get(name)
            if other is None:
                continue
            data = ((aov.data.astype(np.float64) + other.data) / 2).astype(np.float32)
            variance = None
            if aov.variance is not None and other.variance is not None:
                variance = ((aov.variance.astype(np.float64) + other.variance) / 4) \
                    .astype(np.float32)
            mean.aovs[name] = AOV(name, data, aov.unit, variance)
        for part in (first, second):
            for name, ms in part.timings_ms.items():
                mean.timings_ms[name] = mean.timings_ms.get(name, 0.0) + ms
        if first.cached or second.cached:
            mean.metadata["cache"] = "hit"
        counts = [first.non_finite(), second.non_finite()]
        mean.metadata["non_finite"] = {   # replaced = both renders' counts less what the mean holds
            name: counts[0].get(name, 0) + counts[1].get(name, 0)
            - int(np.count_nonzero(~np.isfinite(aov.data))) for name, aov in mean.aovs.items()}
        return mean


# --------------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------------

def require_ray_tracing(backend: str, modules: tuple[str, ...] = ("mitsuba",)) -> None:
    """`gipipe.errors.BackendUnavailable` unless Mitsuba's LLVM backend can run here (libLLVM
    >= 16, `gipipe.llvm`) and ``modules`` import: the check a backend that precomputes with
    Mitsuba runs before its GL view's own (`gipipe.backends.gl.context.get_context`)."""
    import importlib


    try:
        require_libllvm()
        for module in modules:
            importlib.import_module(module)
    except LLVMNotFound as exc:
        raise BackendUnavailable(f"{backend}: {exc}") from None
    except ImportError as exc:
        raise BackendUnavailable(f"{backend}: {exc}; fix: pip install {' '.join(modules)}") \
            from None


@dataclass(frozen=True)
class ContractProfile:
    """How the contract tests (tests/test_conventions.py) render a backend: the cheapest
    settings that still show every convention, and what they may ask of those renders. A
    backend declares its own (`Backend.contract_profile`), so a new one is tested the day it is
    registered with no edit to a shared test file."""

    preset: str = "default"
    overrides: Mapping[str, Any] = field(default_factory=dict)   # as ``--set``: fewer samples
    # How much AO a nearby occluder must at least take off a lone plane there: ray-traced AO
    # sees the ~0.2 the geometry gives, screen-space AO at a low preset a few percent, which
    # still tells a drawn occluder from an undrawn one (AO exactly 1).
    ao_drop: float = 0.02

    def settings(self, backend: "Backend", scene=None) -> Settings:
        """``backend``'s settings for this profile (on ``scene``'s stage attributes)."""
        return backend.settings_for(self.preset, scene, **self.overrides)


class Backend:
    """Interface every backend implements. Subclasses set the class attributes and `_render`.

    `render` is the template every backend runs through; a backend writes only its passes.
    """

    name: ClassVar[str]
    Settings: ClassVar[type[Settings]]
    presets: ClassVar[dict[str, dict[str, Any]]] = {"default": {}}
    effects: ClassVar[frozenset[str]] = frozenset()  # effects it can produce
    # "principled": shades materials as authored (metallic, roughness); "diffuse": every
    # material Lambertian, so `gipipe.scoring.score` compares it with a materials=diffuse reference.
    shading: ClassVar[str] = "principled"
    monte_carlo: ClassVar[bool] = False   # a Monte Carlo estimate, noisy with a known variance
    screen_space: ClassVar[bool] = False  # sees only what the camera's G-buffer holds
    description: ClassVar[str] = ""
    # The version of this backend's code, for a backend whose output is kept across runs (a
    # cache, recorded jobs): bumped when a change alters its output for the same inputs. Every
    # declared version is part of every `gipipe.jobs.job_key`; None: nothing to declare.
    code_version: ClassVar[int | None] = None
    contract_profile: ClassVar[ContractProfile] = ContractProfile()

    def settings_for(self, preset: str = "default", scene=None, *,
                     preset_values: Mapping[str, Any] | None = None,
                     **overrides: Any) -> Settings:
        """Settings of a named preset, then the stage's ``gipipe:<name>:*`` attributes, then
        ``overrides`` (the CLI's ``--set``): the later wins. ``preset_values``: the values of a
        preset from a file (`gipipe.presets`), labelled ``preset``, in place of a built-in one."""
        if preset_values is not None:
            values = dict(preset_values)
        elif preset not in self.presets:
            raise SettingsError(
                f"backend {self.name}: unknown preset {preset!r}; valid: {', '.join(self.presets)}")
        else:
            values = dict(self.presets[preset])
        if scene is not None:
            values.update(self.stage_overrides(scene))
        values.update(overrides)
        preset_field = self.Settings.field_with_role("preset")
        if preset_field is not None:
            values[preset_field] = preset
        settings = self.Settings.from_dict(values)
        object.__setattr__(settings, "_preset", preset)
        return settings

    def stage_overrides(self, scene) -> dict[str, Any]:
        """Settings the stage authors for this backend (``gipipe:<name>:<camelCase>``)."""
        return stage_settings(scene).get(self.name, {})

    def preset_name(self, settings: Settings) -> str:
        """The preset ``settings`` came from (`settings_for`: a built-in one or a preset
        file's label), else the first preset whose values they equal (fields declared
        ``preset=False`` aside), else "custom"."""
        if settings.preset_label is not None:
            return settings.preset_label
        compared = [n for n in settings.names()
                    if settings.declarations().get(n, Declaration("")).preset]
        for name, values in self.presets.items():
            expected = self.Settings.from_dict(values)
            if all(getattr(settings, n) == getattr(expected, n) for n in compared):
                return name
        return "custom"

    @staticmethod
    def ao_radius(scene, settings: Settings) -> float:
        """The AO radius this render uses, world units (`resolve_ao_radius`); the stage's for
        a backend without an AO radius setting. `render` passes it to `_render` as
        ``ao_radius``: a backend's passes use that value and never resolve it again."""
        name = settings.field_with_role("ao_radius")
        return resolve_ao_radius(getattr(settings, name) if name else 0.0, scene.ao_radius)

    def check_available(self) -> None:
        """Raise `gipipe.errors.BackendUnavailable` with the reason and the fix, if it cannot run."""

    def render(self, scene, settings: Settings, plan, **options) -> RenderResult:
        """Render the effects of ``plan`` this backend produces. Done here, once for every
        backend: the plan is pruned to `effects` (nothing runs for an empty one), the AO radius
        is resolved, and the result gets the preset's name, ``metadata["frames"]`` (a backend
        with a ``frames`` setting: `frames_metadata`), the units of `AOV_UNITS` and a check that
        every AOV is finite. ``options`` go to `_render` (e.g. gtao's ``camera``).
        """
        plan = plan.restricted(self.effects)
        if not plan.aovs:
            result = RenderResult(self.name, self.preset_name(settings), settings)
            result.log.append(f"{self.name}: the plan asks for nothing this backend produces")
            return result
        result = self._render(scene, settings, plan, ao_radius=self.ao_radius(scene, settings),
                              **options)
        result.preset = self.preset_name(settings)
        if "frames" in settings.names():   # a real-time backend's timed frames, one shape
            result.metadata["frames"] = frames_metadata(settings)
        for aov in result.aovs.values():
            aov.unit = AOV_UNITS.get(aov.name, aov.unit)
            bad = int(np.count_nonzero(~np.isfinite(aov.data)))
            if bad:   # a bug, never an image: say so loudly
                raise GipipeError(f"{self.name}: {bad} non-finite value(s) in the {aov.name} "
                                  f"AOV of {scene.name}")
        return result

    def passes(self, scene, settings: Settings, plan):
        """The passes of this render, declared (`gipipe.backends.passes.PassGraph`: what each
        reads and writes, and what each AOV of ``plan`` reads); None for a backend that
        declares none. `schedule` is what of it runs."""
        return None

    def schedule(self, scene, settings: Settings, plan) -> tuple[str, ...] | None:
        """The names of the passes ``plan`` needs, in the order they run (the timings a render
        reports); None for a backend that declares no passes."""
        graph = self.passes(scene, settings, plan)
        return None if graph is None else graph.schedule(plan.aovs)

    def _render(self, scene, settings: Settings, plan, *, ao_radius: float,
                **options) -> RenderResult:
        """The backend's passes: the AOVs of ``plan.aovs`` (already limited to `effects`),
        with ``ao_radius`` the resolved AO radius (world units)."""
        raise NotImplementedError

    @staticmethod
    def run_frames(settings: Settings, timer, render_frame):
        """``render_frame(timer, read)`` for ``settings.warmup`` untimed then ``settings.frames``
        timed frames (``read`` on the last only: frames are bit-identical, so the images are read
        back once); ``timer`` (e.g. `gipipe.backends.gl.context.PassTimer`) keeps the timed
        frames' samples only. Returns the last frame's value."""
        warmup = getattr(settings, "warmup", 0)
        count = warmup + settings.frames
        value = None
        for frame in range(count):
            if frame == warmup:
                timer.reset()
            value = render_frame(timer, frame == count - 1)
        return value
