"""Which effects a stage asks for, and the one definition of what AO means.

Vocabulary: ``ao``, ``direct``, ``indirect``, ``emission``. A stage requests them with
``uniform token[] gipipe:effects`` on its RenderSettings prim; otherwise they are inferred by the
rules below, each recorded with the reason that decided it. Backends compute nothing that is not
in the plan.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from gipipe.errors import StageError

EFFECTS = ("ao", "direct", "indirect", "emission")
# The effects whose values depend on a surface's BSDF: AO (below) counts escaping rays and
# emission is what a surface gives off, so neither reads a material's reflectance.
SHADED_EFFECTS = frozenset({"direct", "indirect"})

AO_DEFINITION = (
    "ao = 1 - occlusion: the cosine-weighted fraction of the hemisphere around the mesh's shading "
    "normal (interpolated vertex normals; normal maps are not applied) from which a ray of length "
    "gipipe:ao:radius (world units) escapes; 1 = unoccluded")

# When a stage authors no radius, AO uses this fraction of its bounding-box diagonal.
DEFAULT_AO_RADIUS_FRACTION = 0.1


@dataclass(frozen=True)
class EffectPlan:
    """requested: the effects to simulate; source: "authored" | "inferred"; reasons: why each
    effect is in (or out of) the plan, one sentence per effect."""

    requested: frozenset[str]
    source: str
    reasons: dict[str, str] = field(default_factory=dict)

    def __contains__(self, effect: str) -> bool:
        return effect in self.requested

    @property
    def aovs(self) -> tuple[str, ...]:
        """The AOVs this plan needs, in contract order (beauty whenever any radiance is asked)."""
        names = [e for e in EFFECTS if e in self.requested]
        if self.requested & {"direct", "indirect", "emission"}:
            names.append("beauty")
        return tuple(names)

    def to_dict(self) -> dict:
        return {"requested": [e for e in EFFECTS if e in self.requested], "source": self.source,
                "reasons": dict(self.reasons)}

    def restricted(self, effects) -> "EffectPlan":
        """The plan limited to what a backend can produce."""
        return EffectPlan(self.requested & frozenset(effects), self.source, self.reasons)


def parse_effects(tokens, file: str, prim: str | None = None) -> frozenset[str]:
    """Validate authored effect tokens; unknown ones are an error that lists the valid ones."""
    tokens = [str(t) for t in tokens]
    unknown = sorted(set(tokens) - set(EFFECTS))
    if unknown:
        raise StageError(file, f"unknown effect(s) {', '.join(unknown)} in gipipe:effects; "
                               f"valid: {', '.join(EFFECTS)}", prim)
    return frozenset(tokens)


def infer_effects(*, has_lights: bool, has_non_dome_light: bool, has_emission: bool,
                  ao_radius_authored: bool) -> EffectPlan:
    """The inference rules (docs/scene-model.md): each effect with the reason that decided it."""
    requested, reasons = set(), {}
    if has_non_dome_light or has_emission:
        requested.add("direct")
        reasons["direct"] = ("a non-dome light or an emissive surface lights the scene"
                             if has_non_dome_light else "an emissive surface lights the scene")
    else:
        reasons["direct"] = "no light other than a dome and no emissive surface"
    lit = has_lights or has_emission
    if lit:
        requested.add("indirect")
        reasons["indirect"] = "something lights the scene, so light bounces"
    else:
        reasons["indirect"] = "nothing lights the scene"
    if has_emission:
        requested.add("emission")
        reasons["emission"] = "some material or mesh light emits"
    else:
        reasons["emission"] = "no material emits"
    if ao_radius_authored or not lit:
        requested.add("ao")
        reasons["ao"] = ("gipipe:ao:radius is authored" if ao_radius_authored
                         else "nothing lights the scene, so occlusion is all there is to see")
    else:
        reasons["ao"] = "the stage is lit and authors no gipipe:ao:radius"
    return EffectPlan(frozenset(requested), "inferred", reasons)
