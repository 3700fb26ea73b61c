"""Write docs/settings.md: every registered backend's settings table, from its declarations.

    .venv/bin/python scripts/settings_table.py [--check]

``--check`` writes nothing and exits 1 when docs/settings.md differs from what the declarations
give (tests/test_settings.py checks the same).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gipipe.backends.base import settings_markdown  # noqa: E402

DOC = ROOT / "docs" / "settings.md"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args()
    text = settings_markdown()
    if args.check:
        same = DOC.exists() and DOC.read_text() == text
        print(f"{DOC}: {'up to date' if same else 'differs from the declarations'}")
        return 0 if same else 1
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
