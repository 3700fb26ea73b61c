"""Shots: the frames of a stage that ``gipipe render`` and ``gipipe score`` evaluate.

A shot is a list of USD time codes. It comes from ``--frames START:END[:STEP]`` (END included,
as USD's time ranges) or ``--frames stage``: the stage's own time range (``startTimeCode`` ..
``endTimeCode``, step 1). Without ``--frames`` a stage is one frame, as ``usdrecord`` renders
one: the stage's start time code (or the default time), with no frame component in any path and
an empty ``frame`` column. When such a stage animates something gipipe reads (`animation`: a
camera path, a moving object or light, ...), one line says so and how to render the shot;
animation gipipe does not read (skinning: meshes are drawn at their rest pose) is named in that
line and never makes a shot of its own.

Every frame is loaded on its own (`gipipe.scene.load_stage` with ``time=``): time-sampled
transforms, points, lights and cameras are all read at that time code by the one loader
(a few ms per frame on the built-in shots, against hundreds for rendering it; docs/scoring.md).

Frame labels (`frame_label`) are the path component of a frame: ``f0003`` for time code 3,
``f0003.5`` for 3.5, ``f-0002`` for -2.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gipipe.errors import GipipeError, StageError
from gipipe.io.csv import FRAME_AGGREGATES
from gipipe.scene.layers import open_stage
from gipipe.scoring.metrics import higher_is_better

log = logging.getLogger("gipipe")

# ``--frames stage``: the stage's own time range.
STAGE_RANGE = "stage"
class ShotFrame(NamedTuple):
    """One frame of a shot as a unit of a batch (`gipipe.jobs.run_local` / ``run_dask`` take
    stage paths): os.PathLike and ``str`` as its stage file, so everything that names or opens
    the stage sees the file, and it carries the time code and label its graph loads and
    writes under (`gipipe.scoring.score.StageJobs`)."""

    path: str
    time: float
    label: str

    def __fspath__(self) -> str:
        return self.path

    def __str__(self) -> str:
        return self.path


def shot_units(paths, frames: str | None = None) -> list:
    """The batch units of ``paths``: a stage that is a shot (`stage_shot`) becomes one
    `ShotFrame` per frame, any other stays its path. A stage that cannot be opened stays its
    path too (its graph reports it, one line)."""
    units = []
    for path in paths:
        try:
            shot = stage_shot(path, frames)
        except StageError:
            shot = None
        if shot is None:
            units.append(path)
        else:
            units += [ShotFrame(str(path), t, label) for t, label in zip(shot.times, shot.labels)]
    return units


# A shot longer than this is refused: a typo (0:100000) should not start days of rendering.
MAX_FRAMES = 10_000


@dataclass(frozen=True)
class Shot:
    """times: the time codes, in order; source: "--frames" or "time range" (the stage's)."""

    times: tuple[float, ...]
    source: str

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(frame_label(t) for t in self.times)

    def __len__(self) -> int:
        return len(self.times)


def frame_index(scene) -> int:
    """The integer frame index of a loaded scene: its time code rounded down (0 for the default
    time). The one place a backend with per-frame state (noise rotated per frame) reads it."""
    return 0 if scene.time is None else int(math.floor(scene.time))


def parse_frames(text: str) -> tuple[float, ...]:
    """``START:END[:STEP]`` -> the time codes START, START + STEP, ... <= END (END included).

    A single number is one frame. STEP defaults to 1 and must be > 0; END >= START.
    ``stage`` (`STAGE_RANGE`) gives (): the stage's own range, which `stage_shot` reads.
    Bad text raises `GipipeError` (exit 2) naming the flag."""
    if str(text) == STAGE_RANGE:
        return ()
    parts = str(text).split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if not 1 <= len(values) <= 3 or not all(math.isfinite(v) for v in values):
        raise GipipeError(f"--frames {text!r}: expected START:END[:STEP] (time codes), e.g. "
                          f"0:15, or {STAGE_RANGE} (the stage's time range)")
    if len(values) == 1:
        return (values[0],)
    start, end = values[0], values[1]
    step = values[2] if len(values) == 3 else 1.0
    if step <= 0:
        raise GipipeError(f"--frames {text!r}: STEP must be > 0")
    if end < start:
        raise GipipeError(f"--frames {text!r}: END must be >= START")
    count = int(math.floor((end - start) / step + 1e-9)) + 1
    if count > MAX_FRAMES:
        raise GipipeError(f"--frames {text!r}: {count} frames, more than {MAX_FRAMES}")
    return tuple(start + i * step for i in range(count))


def frame_label(time: float) -> str:
    """The path component of the frame at ``time``: f0003, f0003.5, f-0002."""
    sign = "-" if time < 0 else ""
    whole, _, fraction = f"{abs(float(time)):.6f}".rstrip("0").partition(".")
    return f"f{sign}{int(whole):04d}" + (f".{fraction}" if fraction else "")


# What gipipe reads at a time code, by kind (`gipipe.scene.load_stage` with ``time=``), and what
# it does not: skinning (UsdSkel: skeletons, their animations, joint bindings and blend shapes)
# is drawn at the rest pose.
READ_KINDS = ("transforms", "points", "geometry", "cameras", "lights", "visibility",
              "material inputs")
SKINNING = "skinning"


@dataclass(frozen=True)
class Animation:
    """What a stage animates (attributes with more than one time sample), by kind: ``read``,
    the `READ_KINDS` gipipe reads at each frame's time code; ``unread``, the kinds it draws at one
    pose whatever the time (``skinning``, or ``other attributes`` it never reads)."""

    read: tuple[str, ...] = ()
    unread: tuple[str, ...] = ()


def animation_kind(prim, name: str) -> str:
    """The kind of animation of attribute ``name`` on ``prim`` (`READ_KINDS`, `SKINNING`, or
    ``other attributes``)."""
    from pxr import UsdGeom, UsdLux, UsdShade, UsdSkel

    if name.startswith(("skel:", "primvars:skel:")) or prim.IsA(UsdSkel.Skeleton) \
            or prim.IsA(UsdSkel.Animation) or prim.IsA(UsdSkel.BlendShape):
        return SKINNING
    if name.startswith("xformOp:") or name == "xformOpOrder":
        return "transforms"
    if name == "visibility":
        return "visibility"
    if prim.IsA(UsdGeom.Camera):
        return "cameras"
    if prim.HasAPI(UsdLux.LightAPI):
        return "lights"
    if prim.IsA(UsdShade.Shader) or prim.IsA(UsdShade.NodeGraph):
        return "material inputs"
    if prim.IsA(UsdGeom.PointBased) and name in ("points", "normals"):
        return "points"
    if prim.IsA(UsdGeom.Gprim) or prim.IsA(UsdGeom.PointInstancer) or prim.IsA(UsdGeom.Subset):
        return "geometry"
    return "other attributes"


def animation(stage) -> Animation:
    """What the composed ``stage`` animates (`Animation`), from every attribute with more than
    one time sample."""
    from pxr import Usd

    kinds: set[str] = set()
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        for attribute in prim.GetAttributes():
            if attribute.GetNumTimeSamples() > 1:
                kinds.add(animation_kind(prim, attribute.GetName()))
    return Animation(tuple(k for k in READ_KINDS if k in kinds),
                     tuple(sorted(kinds - set(READ_KINDS))))


# What moves a prim's geometry: an animated transform (on it or an ancestor), animated points
# or topology, animated visibility. Probes and other precomputation bake everything else once.
DYNAMIC_KINDS = ("transforms", "points", "geometry", "visibility")
# A prim attribute that marks a prim dynamic whatever its animation (``bool gipipe:dynamic``).
DYNAMIC_ATTRIBUTE = "gipipe:dynamic"


def dynamic_prims(path) -> frozenset[str]:
    """The paths of the prims of the stage at ``path`` whose geometry moves (`DYNAMIC_KINDS`
    with more than one time sample) or that author ``gipipe:dynamic = true``; a descendant of
    one moves with it. `StageError` (one line) when the stage cannot be opened."""
    from pxr import Usd


    stage = open_stage(path)
    found = set()
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if prim.IsPseudoRoot():
            continue
        marker = prim.GetAttribute(DYNAMIC_ATTRIBUTE)
        if marker and marker.HasAuthoredValue() and bool(marker.Get()):
            found.add(str(prim.GetPath()))
            continue
        for attribute in prim.GetAttributes():
            if attribute.GetNumTimeSamples() > 1 and \
                    animation_kind(prim, attribute.GetName()) in DYNAMIC_KINDS:
                found.add(str(prim.GetPath()))
                break
    return frozenset(found)


def animates_shadows(stage) -> bool:
    """Whether the composed ``stage`` animates anything a shadow map reads (an attribute with
    more than one time sample, of a kind gipipe reads): a light, the points, geometry or
    material inputs of anything, or the transform or visibility of a prim with a gprim, a
    point instancer or a light at or below it. A moving camera alone leaves every shadow map
    as it was: a renderer may render them once for the whole shot."""
    from pxr import Usd, UsdGeom, UsdLux

    def holds_casters(prim) -> bool:
        return any(p.IsA(UsdGeom.Gprim) or p.IsA(UsdGeom.PointInstancer)
                   or p.HasAPI(UsdLux.LightAPI)
                   for p in Usd.PrimRange(prim, Usd.TraverseInstanceProxies()))

    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        for attribute in prim.GetAttributes():
            if attribute.GetNumTimeSamples() <= 1:
                continue
            kind = animation_kind(prim, attribute.GetName())
            if kind not in READ_KINDS or kind == "cameras":
                continue
            if kind not in ("transforms", "visibility") or holds_casters(prim):
                return True
    return False


def _time_range(stage, path) -> tuple[float, float] | None:
    """(start, end) of the stage's authored time range when it spans more than one time code."""
    if not stage.HasAuthoredTimeCodeRange():
        return None
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    if not (math.isfinite(start) and math.isfinite(end)):
        raise StageError(Path(path), f"time range {start}..{end} is not finite")
    return (start, end) if end > start else None


def one_frame_line(path, start: float, end: float, found: Animation) -> str | None:
    """The line a stage rendered as one frame prints when it animates something (None when it
    animates nothing): what gipipe reads and how to render the shot, and what it does not read."""
    name = Path(path).name
    count = int(math.floor(end - start + 1e-9)) + 1
    unread = ", ".join(f"{kind} (drawn at the rest pose)" if kind == SKINNING else kind
                       for kind in found.unread)
    if found.read:
        line = (f"{name} animates {', '.join(found.read)} over time codes {start:g}..{end:g}; "
                f"rendering one frame (time code {start:g}): for the shot give --frames "
                f"{STAGE_RANGE} ({count} frames) or --frames START:END[:STEP]")
        return f"{line}; also animated, not read by gipipe: {unread}" if unread else line
    if found.unread:
        return (f"{name} animates only what gipipe does not read: {unread}; rendering one "
                f"frame (time code {start:g}), as every frame would look the same")
    return None


def stage_shot(path: str | Path, frames: str | None = None) -> Shot | None:
    """The shot of a stage: ``--frames`` text when given (``stage``: its time range, None when
    it has none of two frames or more), else None: one frame, with `one_frame_line` logged when
    the stage animates something. A stage that cannot be opened raises `StageError` (one line
    naming it)."""
    if frames is not None and frames != STAGE_RANGE:
        return Shot(parse_frames(frames), "--frames")

    stage = open_stage(Path(path))
    found = _time_range(stage, path)
    if found is None:
        return None
    start, end = found
    if frames is None:
        line = one_frame_line(path, start, end, animation(stage))
        if line:
            log.info("%s", line)
        return None
    count = int(math.floor(end - start + 1e-9)) + 1
    if count > MAX_FRAMES:
        raise StageError(Path(path), f"time range {start:g}..{end:g} has {count} frames, more "
                                     f"than {MAX_FRAMES}; choose some with --frames START:END")
    return Shot(tuple(start + i for i in range(count)), "time range")


AGGREGATES = FRAME_AGGREGATES   # the frame column of a shot's aggregate rows


def shot_aggregates(rows: list[dict]) -> list[dict]:
    """Per-shot aggregates of per-frame metric rows (each with a ``frame`` label): for every
    (stage, backend, preset, aov, region, metric) in every frame, a ``mean`` row (the mean over
    frames; ``resolved`` only when every frame is) and a ``worst`` row (the worst frame's value:
    the lowest PSNR / SSIM, the highest of any other metric, with that frame's ``resolved`` and
    ``noise_band``). Other columns come from the first frame's row; ``time_ms`` is the mean."""

    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        if row.get("frame") in (None, "", *AGGREGATES):
            continue
        key = tuple(row.get(c) for c in ("stage", "backend", "preset", "aov", "region",
                                         "metric"))
        groups.setdefault(key, []).append(row)
    frames = {row["frame"] for group in groups.values() for row in group}
    out = []
    for key, group in groups.items():
        if len(group) < len(frames):   # a frame failed: no aggregate that hides it
            continue
        values = [float(r["value"]) for r in group]
        mean = dict(group[0], frame="mean", value=float(np.mean(values)))
        times = [r.get("time_ms") for r in group]
        mean["time_ms"] = None if any(t is None for t in times) else float(np.mean(times))
        verdicts = [r.get("resolved") for r in group]
        mean["resolved"] = None if any(v is None for v in verdicts) else all(verdicts)
        bands = [r.get("noise_band") for r in group]
        mean["noise_band"] = None if any(b is None for b in bands) else float(np.mean(bands))
        pick = min if higher_is_better(key[-1]) else max
        worst_row = pick(group, key=lambda r: float(r["value"]))
        worst = dict(worst_row, frame="worst", time_ms=mean["time_ms"])
        out += [mean, worst]
    return out
