"""Write params.yaml from ml/config.py: run from the repository root after changing a knob there.

`python tools/write_params.py` writes it; `--check` writes nothing and exits 1 when the committed
file differs (tests/ml/test_params_file.py checks the same)."""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

from ml.params_file import render_defaults

PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    args = parser.parse_args(argv)
    text = render_defaults()
    if not args.check:
        PARAMS.write_text(text)
        print(f"wrote {PARAMS.name}")
        return 0
    diff = list(difflib.unified_diff(PARAMS.read_text().splitlines(), text.splitlines(),
                                     "params.yaml", "from ml/config.py", lineterm=""))
    print("\n".join(diff) if diff else "params.yaml is up to date")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
