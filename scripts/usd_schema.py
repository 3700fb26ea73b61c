"""Write gipipe/backends/usd_schema/ (plugInfo.json, generatedSchema.usda): gipipe's codeless USD
API schema, from every registered backend's setting declarations (`gipipe.backends.schema_gen`).

    .venv/bin/python scripts/usd_schema.py [--check]

``--check`` writes nothing and exits 1 when the shipped files differ from what the declarations
give (tests/test_schema.py checks the same). Run it after adding or changing a setting, as
scripts/settings_table.py for docs/settings.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gipipe.backends.schema import SCHEMA_DIR  # noqa: E402
from gipipe.backends.schema_gen import (generated_schema_text, plug_info_text,  # noqa: E402
                                        write_schema)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args()
    if args.check:
        expected = {"plugInfo.json": plug_info_text(),
                    "generatedSchema.usda": generated_schema_text()}
        stale = [name for name, text in expected.items()
                 if not (SCHEMA_DIR / name).is_file() or (SCHEMA_DIR / name).read_text() != text]
        print(f"{SCHEMA_DIR}: " + (f"{', '.join(stale)} differ from the declarations" if stale
                                   else "up to date"))
        return 1 if stale else 0
    for path in write_schema():
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
