"""The ``gipipe`` command line (`gipipe.cli.app`: the typer app, each command a few lines over
the library) and the modules only commands use: `doctor`, `info`, `preview`.

The app lives in its own module so that ``gipipe.cli.preview`` and the others name the modules,
not the command functions of the same names.
"""
from gipipe.cli.app import app, main, parse_resolution

__all__ = ["app", "main", "parse_resolution"]
