"""Run Dr.Jit's LLVM backend at another vector width, so one machine tests what others compute.

The LLVM JIT compiles for the host's vector ISA: 16 float lanes with AVX-512, 8 with AVX2, 4 with
SSE/NEON. Reductions and the lanes' FMA contraction follow that width, so a Monte Carlo image can
differ between CPUs in its last bits, and a path that grazes an edge can branch the other way. A
verdict that must hold on every machine is tested here at every width this CPU can run.

Dr.Jit exports ``jit_llvm_set_target(cpu, features, width)`` from ``libdrjit-core.so`` (an
internal C++ API, so it is used by the tests only, through ctypes, and a test skips with a message
where the symbol is missing). It must be called after the Mitsuba variant is set and before the
first kernel compiles; a fresh ``DRJIT_CACHE_DIR`` keeps kernels of another width out.

As a script it runs the gipipe CLI at a width::

    python tests/drjit_width.py 8 score STAGE ... --out DIR
"""
from __future__ import annotations

import ctypes
import os
import sys

NATIVE_CPU_FOR_4 = b"haswell"   # a CPU name LLVM accepts with 4 lanes on any x86-64 host
_SYMBOLS = {
    "set_target": "_Z19jit_llvm_set_targetPKcS0_j",
    "target_cpu": "_Z19jit_llvm_target_cpuv",
    "target_features": "_Z24jit_llvm_target_featuresv",
    "vector_width": "_Z21jit_llvm_vector_widthv",
}


class WidthUnavailable(RuntimeError):
    """This Dr.Jit build or CPU cannot run the LLVM backend at the asked width."""


def _library():
    import drjit

    path = os.path.join(os.path.dirname(drjit.__file__), "libdrjit-core.so")
    try:
        lib = ctypes.CDLL(path)
        functions = {name: getattr(lib, symbol) for name, symbol in _SYMBOLS.items()}
    except (OSError, AttributeError) as exc:
        raise WidthUnavailable(f"Dr.Jit's jit_llvm_set_target is not exported by {path}: {exc}")
    functions["set_target"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    functions["target_cpu"].restype = ctypes.c_char_p
    functions["target_features"].restype = ctypes.c_char_p
    functions["vector_width"].restype = ctypes.c_uint32
    return functions


def _activate_variant():
    import gipipe  # noqa: F401  (points Dr.Jit at a libLLVM >= 16)
    from gipipe.backends.mitsuba.translate import set_variant

    set_variant()


def native_width() -> int:
    """The LLVM vector width Dr.Jit chose for this CPU."""
    _activate_variant()
    return int(_library()["vector_width"]())


def available_widths() -> list[int]:
    """Widths this machine can run: 4 and every power of two up to its native width."""
    try:
        native = native_width()
    except (WidthUnavailable, ImportError):
        return []
    return [w for w in (16, 8, 4) if w <= native]


def set_width(width: int) -> tuple[str, int]:
    """Make Dr.Jit compile every later kernel for ``width`` lanes; returns (cpu, width) in use.

    Widths above 4 keep the host's CPU and features (fewer lanes of the same ISA); width 4 names
    a Haswell-class CPU, which LLVM accepts with 4 lanes."""
    _activate_variant()
    lib = _library()
    native = int(lib["vector_width"]())
    if width > native:
        raise WidthUnavailable(f"this CPU runs {native} lanes; {width} are not available")
    if width == native:
        return lib["target_cpu"]().decode(), native
    if width == 4:
        lib["set_target"](NATIVE_CPU_FOR_4, b"", 4)
    else:
        lib["set_target"](lib["target_cpu"](), lib["target_features"](), width)
    got = int(lib["vector_width"]())
    if got != width:
        raise WidthUnavailable(f"jit_llvm_set_target asked for {width} lanes, Dr.Jit runs {got}")
    return lib["target_cpu"]().decode(), got


def main(argv: list[str]) -> int:
    width, args = int(argv[0]), argv[1:]
    set_width(width)
    from gipipe.cli import main as cli_main

    sys.argv = ["gipipe", *args]
    return cli_main()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
