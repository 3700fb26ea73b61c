"""gipipe: how good is a real-time global-illumination approximation, and what does it cost?

Scenes are USD stages (`gipipe.scene.load_stage`), backends render named AOVs with the same
meaning everywhere (`gipipe.backends`), and the scoring compares them with a path-traced reference.
"""
from gipipe.llvm import configure_drjit_llvm as _configure_drjit_llvm

__version__ = "0.1.0"

# Before anything can import drjit: point it at an LLVM >= 16 (never let it abort in LLVM 15).
_configure_drjit_llvm()


def _register_usd_schema() -> None:
    """Make gipipe's codeless API schema known to usd-core (`gipipe.backends.schema`) before this
    process opens a stage: usd-core reads its schemas once, at the first stage it opens."""
    from gipipe.backends.schema import register

    register()


_register_usd_schema()


def read_metrics(path):
    """The metrics of a ``gipipe score``/``sweep`` output folder (or a metrics CSV) as a typed
    pandas DataFrame (needs the ``pandas`` extra); see `gipipe.io.dataframe`."""
    from gipipe.io.dataframe import read_metrics_frame

    return read_metrics_frame(path)
