"""``python -m benchmarks``: run every benchmark module listed in MODULES, in order.

Each module has ``main(argv: list[str] | None = None)``; it is called with no arguments (its
defaults). Add a module here when you add a benchmark.
"""

from __future__ import annotations

import importlib

MODULES = ["detector_speed", "base_training", "labeling", "learned_labeler", "ingest", "export_speed",
           "int8_loss", "openset_rejection", "machine_share",
           "learn_object", "warm_learn", "refusal", "cells", "first_try", "in_a_row", "judge_speed",
           "clutter", "near_unknowns",
           "mixed_captures"]
# Not listed: ui_check, which needs Debian's Chromium and a workspace with a registration
# (`make demo`), and measures nothing: `python -m benchmarks.ui_check`.


def main() -> None:
    for name in MODULES:
        print(f"== benchmarks.{name}", flush=True)
        importlib.import_module(f"benchmarks.{name}").main([])


if __name__ == "__main__":
    main()
