"""Two registrations in a row: what the second one pays for the first one's class.

    python -m benchmarks.in_a_row [--root DIR] [--first kiwi] [--then pear] [--seed 2]
                                  [--repeats 2] [--sim-base-budget 150] [--tag NAME]

On a fresh copy of the first-try benchmark's simulated base (``benchmarks.first_try``, the
same ``--root``), ``objreg learn`` of ``--first`` and then of ``--then``, cold, at the default
budget. The gate's bars are set out of the way (``registry``: no AP50 floor, no allowed drop or
confusion that binds, no pass share), so the first registration is always promoted and the
second trains on top of it: what is measured is time, not verdicts. ``--repeats`` fresh copies.

Per registration: the ``replay`` stage (the replay memory chosen for classes it lacks), the
body maps the training had to compute (the cache's misses), the training's seconds and steps,
the ``after`` stage (off the budget's clock: where a promotion primes the next registration,
``primed_next``), and when it registered. Writes ``benchmarks/results/in_a_row[_TAG].json``.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, markdown_table, newest_summary, write_result
from benchmarks.first_try import SIM_KINDS, copy_base, registration_params, sim_case
from benchmarks.services import OBJREG

# every bar of the gate out of the way: the first registration is promoted whatever it learned
PROMOTE_ALWAYS = ["registry.new_class_min_ap50=0.0", "registry.max_old_class_drop=1.0",
                  "registry.max_confused_share=1.0", "registry.min_pass_share=0.0"]


def learn(ws: Path, label: str, captures: list[Path]) -> dict[str, Any]:
    """One cold ``objreg learn`` of ``label`` in ``ws``: the figures of its summary."""
    subprocess.run([OBJREG, "learn", "--label", label, "--captures", str(captures[0]),
                    "--captures-back", str(captures[1]), "-w", str(ws)],
                   check=True, capture_output=True, text=True, timeout=3600)
    info = newest_summary(ws, label)
    training, stages = info["training"], info["stages_s"]
    return {"label": label, "alias": info["registered"]["alias"], "replay_s": stages.get("replay"),
            "maps_computed": (training.get("feature_cache") or {}).get("computed"),
            "train_s": stages.get("train"), "steps": training.get("steps"), "after_s": stages.get("after"),
            "registered_at_s": info["registered_at_s"], "primed_next": info.get("primed_next")}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/objreg-first-try"))
    parser.add_argument("--first", default="kiwi", choices=SIM_KINDS)
    parser.add_argument("--then", default="pear", choices=SIM_KINDS)
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--sim-base-budget", type=float, default=150.0)
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    first = sim_case(args.root, args.first, args.sim_base_budget)
    then = sim_case(args.root, args.then, args.sim_base_budget)
    rows = []
    for repeat in range(args.repeats):
        ws = copy_base(first, "row", args.seed, f"{args.tag}r{repeat}")
        registration_params(ws, [f"train.seed={args.seed}", *PROMOTE_ALWAYS])
        for order, case in enumerate((first, then), start=1):
            rows.append({"repeat": repeat, "order": order, **learn(ws, case.label, case.captures)})
            print(f"  {rows[-1]}", flush=True)
    print(markdown_table(
        ["repeat", "registration", "alias", "replay s", "maps computed", "training s / steps", "after s",
         "registered at s"],
        [(r["repeat"], f"{r['order']}: {r['label']}", r["alias"], r["replay_s"], r["maps_computed"],
          f"{r['train_s']} / {r['steps']}", r["after_s"], r["registered_at_s"]) for r in rows]))
    result = {"first": args.first, "then": args.then, "seed": args.seed, "rows": rows}
    out = write_result(RESULTS / f"in_a_row{'_' + args.tag if args.tag else ''}.json", result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
