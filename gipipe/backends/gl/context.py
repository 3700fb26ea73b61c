"""The shared GL layer: one headless moderngl context, shader loading, pass timing.

Every GL backend (raster, ssao, ssdo, gtao) draws through the one context `get_context()` makes
(EGL, Mesa llvmpipe on a CPU machine, the vendor driver on a GPU). Shaders are ``.glsl`` files
in ``shaders/`` beside this module, one stage per file (``name.vert.glsl``, ``name.frag.glsl``),
loaded with `load_program`, which resolves ``#include "file.glsl"`` from the same folder and
injects ``#define``s right after ``#version``.

Timing of every real-time backend: on llvmpipe GL timer queries return numbers that
mean nothing (a 92 ms full-screen pass reported 0.4 ms), so `PassTimer` measures wall time around
``ctx.finish()`` there and uses timer queries only on a real GPU driver; ``timer.clock`` says
which, for ``timings.json``.
"""
from __future__ import annotations

import re
import statistics
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

from gipipe.errors import BackendUnavailable

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
GLSL_VERSION = "#version 430 core"   # llvmpipe offers 4.5 core; 4.3 gives SSBOs and compute
_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([^"]+)"[ \t]*$', re.M)

_context = None
_context_error: str | None = None


def get_context():
    """The process-wide headless moderngl context (created on first use, then reused).

    Raises `BackendUnavailable` with the reason and a fix when no EGL/GL 4.3 driver is found.
    """
    global _context, _context_error
    if _context is not None:
        return _context
    if _context_error is not None:
        raise BackendUnavailable(_context_error)
    try:
        import moderngl
    except ImportError as exc:  # keep the import error, raise it only when GL is used
        _context_error = (f"moderngl is not installed ({exc}); fix: pip install moderngl")
        raise BackendUnavailable(_context_error) from None
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl", require=430)
    except Exception as exc:
        reason = " ".join(str(exc).split())[:200]
        _context_error = (f"no headless OpenGL 4.3 context via EGL ({reason}); fix: install "
                          "Mesa's EGL driver (apt install libegl1 libgl1-mesa-dri) or a GPU driver")
        raise BackendUnavailable(_context_error) from None
    # GL objects are freed when their Python objects are collected: a long batch (or a test
    # session, or a Dask worker) renders many stages in one context and must not leak buffers.
    ctx.gc_mode = "auto"
    _context = ctx
    return ctx


def context_id() -> int | None:
    """An id of this process's context, None before the first GL job (diagnostics: a
    long-lived process, such as a Dask worker, keeps one context for its lifetime)."""
    return None if _context is None else id(_context)


def renderer_name() -> str:
    """The GL_RENDERER string of the shared context (e.g. "llvmpipe (LLVM 15.0.6, 256 bits)")."""
    return str(get_context().info.get("GL_RENDERER", "unknown"))


def is_software_renderer() -> bool:
    """True on Mesa's CPU rasterisers (llvmpipe, softpipe, swrast), where passes are wall-timed."""
    name = renderer_name().lower()
    return any(word in name for word in ("llvmpipe", "softpipe", "swrast", "software"))


# --------------------------------------------------------------------------------------------
# Shaders
# --------------------------------------------------------------------------------------------

def shader_source(name: str, defines: dict | None = None) -> str:
    """Source of ``shaders/<name>`` with includes resolved and ``defines`` after ``#version``.

    A file may start with its own ``#version`` line (it is replaced by `GLSL_VERSION`).
    Define values: True -> ``#define K 1``, False -> ``0``, numbers and strings as written.
    """
    text = _resolve_includes(name, ())
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#version")]
    header = [GLSL_VERSION]
    for key, value in (defines or {}).items():
        if isinstance(value, bool):
            value = int(value)
        header.append(f"#define {key} {value}")
    # Keep line numbers of compile errors meaningful: the body starts on a known line.
    header.append("#line 1")
    return "\n".join(header + lines) + "\n"


def _resolve_includes(name: str, stack: tuple[str, ...]) -> str:
    path = SHADER_DIR / name
    if name in stack:
        raise RuntimeError(f"shader include cycle: {' -> '.join(stack + (name,))}")
    if not path.is_file():
        where = f" (included from {stack[-1]})" if stack else ""
        raise FileNotFoundError(f"no shader {path}{where}")
    text = path.read_text()
    return _INCLUDE.sub(lambda m: _resolve_includes(m.group(1), stack + (name,)), text)


_program_cache: dict = {}


def load_program(vertex: str, fragment: str, defines: dict | None = None):
    """A moderngl Program from two shader files in ``shaders/`` (compiled once per defines)."""
    key = (vertex, fragment, tuple(sorted((defines or {}).items())))
    program = _program_cache.get(key)
    if program is None:
        ctx = get_context()
        try:
            program = ctx.program(vertex_shader=shader_source(vertex, defines),
                                  fragment_shader=shader_source(fragment, defines))
        except Exception as exc:
            raise RuntimeError(f"cannot compile {vertex} + {fragment}: {exc}") from None
        _program_cache[key] = program
    return program


def fullscreen_quad(ctx, program):
    """A VertexArray drawing one screen-covering triangle (``fullscreen.vert.glsl``).

    The vertex shader builds the corners from ``gl_VertexID``; no buffer is bound.
    ``vao.render()`` draws it.
    """
    vao = ctx.vertex_array(program, [])
    vao.vertices = 3
    return vao


# --------------------------------------------------------------------------------------------
# Texture units
# --------------------------------------------------------------------------------------------

def bind_textures(program, textures: dict) -> dict[str, int]:
    """Bind ``textures`` (sampler uniform name -> moderngl texture) for ``program``'s next draw.

    The one owner of texture units: units are numbered 0, 1, ... in the order given, for the
    samplers the compiler kept (unused ones are optimised away), and each sampler uniform is
    set to its unit. GL texture units are context-wide state, so a unit bound by one pass stays
    bound until another pass binds over it; every pass therefore calls this right before its
    draw with *all* its samplers, never before running another pass (the bake's view renders
    the G-buffer, which binds material textures, between its own set-up and its draw).
    Returns {name: unit} of what was bound.
    """
    units: dict[str, int] = {}
    for name, texture in textures.items():
        if texture is None or name not in program:
            continue
        unit = len(units)
        texture.use(location=unit)
        program[name].value = unit
        units[name] = unit
    return units


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------

def timed(timer: "PassTimer | None", name: str):
    """``with timed(timer, "ao"):`` times the pass with ``timer``; without one, times nothing
    (the passes a caller may run untimed)."""
    return timer(name) if timer is not None else nullcontext()


class PassTimer:
    """Per-pass timings in ms: ``with timer("ao"): ...``; ``timer.ms`` -> {pass: median ms}.

    clock "wall": ``ctx.finish()`` before and after, `time.perf_counter` between (llvmpipe).
    clock "gpu-timer-query": a GL_TIME_ELAPSED query around the pass (real GPU drivers).
    A pass timed several times (N frames) reports the median of its samples.
    """

    def __init__(self, ctx=None, clock: str | None = None):
        self.ctx = ctx or get_context()
        if clock is None:
            clock = "wall" if is_software_renderer() else "gpu-timer-query"
        if clock not in ("wall", "gpu-timer-query"):
            raise ValueError(f"unknown clock {clock!r}")
        self.clock = clock
        self.samples: dict[str, list[float]] = {}
        # Facts about the passes for the result's metadata (raster: shadow maps rendered or
        # reused); the last frame's.
        self.notes: dict = {}

    @contextmanager
    def __call__(self, name: str):
        if self.clock == "wall":
            self.ctx.finish()
            start = time.perf_counter()
            yield
            self.ctx.finish()
            elapsed = (time.perf_counter() - start) * 1e3
        else:
            query = self.ctx.query(time=True)
            with query:
                yield
            elapsed = query.elapsed * 1e-6  # ns -> ms
        self.samples.setdefault(name, []).append(elapsed)

    def add(self, name: str, ms: float) -> None:
        """Record one sample of pass ``name`` measured elsewhere (a pass timed in parts and
        summed, or the cost of a reused output as first measured)."""
        self.samples.setdefault(name, []).append(float(ms))

    def reset(self) -> None:
        """Forget all samples (e.g. after a warm-up frame)."""
        self.samples.clear()

    @property
    def ms(self) -> dict[str, float]:
        return {name: float(statistics.median(values)) for name, values in self.samples.items()}
