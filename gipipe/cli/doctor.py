"""``gipipe doctor``: whether each backend can run on this machine, and why not.

Two parts, each a list of `Finding` records:

- `components`: what the backends stand on, each probed for real, not looked up:
  ``OpenGL`` (a headless OpenGL 4.3 context through EGL is created: the GL backends and the
  bake draw with it; its renderer and version are reported), ``libLLVM`` (the library Dr.Jit
  will load, major version >= `gipipe.llvm.MIN_LLVM_MAJOR`: LLVM 15 aborts Mitsuba), ``Mitsuba``
  (the reference's default variant is set and a Dr.Jit kernel is compiled and evaluated in it),
  ``xatlas`` (the bake's UV atlas) and ``Chromium`` (the report's browser tests; optional: they
  skip without it, no backend needs it).
- `backend_findings`: each registered backend's own `Backend.check_available`, the check a
  render runs before it starts: what doctor says of a backend is what ``render`` will find.

`check` returns both and the exit code: 1 when a requested backend (all registered ones by
default) cannot run, else 0. docs/cluster.md uses it to check a worker before it joins.
"""
from __future__ import annotations

import platform
import sys
from dataclasses import asdict, dataclass

from gipipe import __version__
from gipipe.backends.gl.context import get_context
from gipipe.backends.mitsuba.translate import DEFAULT_VARIANT, set_variant
from gipipe.backends.registry import available_backends, get_backend
from gipipe.browser import INSTALL_COMMAND, find_chromium
from gipipe.errors import BackendUnavailable, GipipeError
from gipipe.llvm import MIN_LLVM_MAJOR, LLVMNotFound, llvm_major, require_libllvm


@dataclass(frozen=True)
class Finding:
    """One check. name: a component (``OpenGL``) or a backend; ok: whether it can be used here;
    detail: what was found (version, path) or why not, with the fix; optional: a component no
    backend needs (a failure does not change the exit code)."""

    name: str
    ok: bool
    detail: str
    optional: bool = False


def _one_line(text) -> str:
    return " ".join(str(text).split())


def probe_opengl() -> Finding:
    """A headless OpenGL 4.3 context through EGL (`gipipe.backends.gl.context.get_context`)."""
    try:

        ctx = get_context()
    except BackendUnavailable as exc:
        return Finding("OpenGL", False, _one_line(exc))
    info = ctx.info
    return Finding("OpenGL", True, f"{info.get('GL_RENDERER', 'unknown renderer')}, OpenGL "
                                   f"{info.get('GL_VERSION', '?')} through EGL (gipipe needs 4.3)")


def probe_libllvm() -> Finding:
    """The libLLVM Dr.Jit will load (`gipipe.llvm.require_libllvm`)."""

    try:
        path = require_libllvm()
    except LLVMNotFound as exc:
        return Finding("libLLVM", False, _one_line(exc))
    major = llvm_major(path)
    return Finding("libLLVM", True, f"{path} (LLVM {major if major else 'of unknown version'}; "
                                    f"Mitsuba needs >= {MIN_LLVM_MAJOR})")


def probe_mitsuba(llvm: Finding | None = None) -> Finding:
    """The reference's default Mitsuba variant set and a Dr.Jit kernel evaluated in it. Not
    tried without a usable libLLVM (``llvm``): drjit would abort the process in LLVM 15."""

    llvm = llvm or probe_libllvm()
    if DEFAULT_VARIANT.startswith("llvm") and not llvm.ok:
        return Finding("Mitsuba", False, f"not tried: variant {DEFAULT_VARIANT} needs libLLVM "
                                         f"({llvm.detail})")
    try:
        import drjit as dr
        import mitsuba as mi
    except Exception as exc:   # ImportError, or a native library that fails to load
        return Finding("Mitsuba", False, f"cannot import mitsuba ({_one_line(exc)}); fix: "
                                         "pip install mitsuba")
    if DEFAULT_VARIANT not in mi.variants():
        return Finding("Mitsuba", False, f"variant {DEFAULT_VARIANT} is not in this build "
                                         f"(it has {', '.join(mi.variants())})")
    try:

        set_variant(DEFAULT_VARIANT)
        doubled = mi.Float([1.0, 2.0, 3.0]) * 2.0     # traced, compiled by LLVM, evaluated
        total = float(dr.sum(doubled).numpy()[0])
    except Exception as exc:
        return Finding("Mitsuba", False, f"variant {DEFAULT_VARIANT} does not run "
                                         f"({_one_line(exc)[:200]})")
    if total != 12.0:
        return Finding("Mitsuba", False, f"variant {DEFAULT_VARIANT} computed 2 x (1 + 2 + 3) "
                                         f"= {total}")
    return Finding("Mitsuba", True, f"mitsuba {mi.__version__}, variant {DEFAULT_VARIANT} "
                                    f"compiles and runs a kernel (drjit {dr.__version__})")


def probe_xatlas() -> Finding:
    """The bake's UV atlas generator."""
    try:
        import xatlas
    except ImportError as exc:
        return Finding("xatlas", False, f"{_one_line(exc)}; fix: pip install xatlas")
    return Finding("xatlas", True, f"xatlas {getattr(xatlas, '__version__', '(version unknown)')}")


def probe_chromium() -> Finding:
    """The Chromium the report's browser tests drive (`gipipe.browser.find_chromium`)."""

    path = find_chromium()
    if path is None:
        return Finding("Chromium", False, "not found: the report's browser tests skip; fix (as "
                                          f"root): {INSTALL_COMMAND}", optional=True)
    return Finding("Chromium", True, f"{path} (the report's browser tests)", optional=True)


def components() -> list[Finding]:
    """Every component, probed (module doc)."""
    llvm = probe_libllvm()
    return [probe_opengl(), llvm, probe_mitsuba(llvm), probe_xatlas(), probe_chromium()]


def backend_findings(names=None) -> list[Finding]:
    """Each backend's `Backend.check_available` (all registered ones, sorted, by default);
    an unknown name is a `GipipeError` listing the registered ones."""

    registered = available_backends()
    names = sorted(registered) if names is None else list(dict.fromkeys(names))
    unknown = [n for n in names if n not in registered]
    if unknown:
        raise GipipeError(f"--backends: unknown backend {unknown[0]!r}; registered: "
                          f"{', '.join(sorted(registered))}")
    found = []
    for name in names:
        try:
            backend = get_backend(name)
            backend.check_available()
        except GipipeError as exc:   # BackendUnavailable, or a module that fails to import
            found.append(Finding(name, False, _one_line(exc)))
            continue
        except ImportError as exc:
            found.append(Finding(name, False, f"cannot import it ({_one_line(exc)})"))
            continue
        found.append(Finding(name, True, f"effects {', '.join(sorted(backend.effects))}; "
                                         f"presets {', '.join(backend.presets)}"))
    return found


@dataclass(frozen=True)
class Report:
    """`check`'s result: the components, the requested backends and the exit code."""

    components: list[Finding]
    backends: list[Finding]

    @property
    def exit_code(self) -> int:
        return 0 if all(f.ok for f in self.backends) else 1

    def to_dict(self) -> dict:
        return {"platform": platform_line(), "components": [asdict(f) for f in self.components],
                "backends": [asdict(f) for f in self.backends], "exit_code": self.exit_code}

    def lines(self) -> list[str]:
        """The human view: one line per finding, then a summary line."""
        out = [platform_line()]
        for f in self.components:
            status = "ok" if f.ok else ("missing (optional)" if f.optional else "FAILED")
            out.append(f"  {f.name:<9} {status}: {f.detail}")
        out.append("backends:")
        width = max((len(f.name) for f in self.backends), default=0)
        for f in self.backends:
            out.append(f"  {f.name:<{width}} " + ("can run" if f.ok else "CANNOT RUN")
                       + f": {f.detail}")
        bad = [f.name for f in self.backends if not f.ok]
        out.append(f"{len(self.backends) - len(bad)} of {len(self.backends)} backends can run "
                   "here" + (f"; not {', '.join(bad)}" if bad else ""))
        return out


def platform_line() -> str:

    return (f"gipipe {__version__}, Python {platform.python_version()} on {platform.system()} "
            f"{platform.machine()} ({sys.executable})")


def check(backends=None) -> Report:
    """The components and ``backends`` (names; None: every registered one), checked here.
    Unknown names are refused before anything is probed."""
    found = backend_findings(backends)
    return Report(components(), found)
