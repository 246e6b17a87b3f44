"""A registration through the plant's services against the embedded default, side by side.

    python -m benchmarks.cells [--workspace DIR] [--base-budget 90] [--train-s 15] [--repeats 2]

1. ``objreg init`` of one workspace (default params, the simulated seed), copied twice:
   - embedded: MLflow in the workspace's sqlite file, a temporary Prefect server per command;
   - served: ``objreg services up`` (PostgreSQL, an MLflow server on it with proxied artifacts, a
     Prefect server on it), the copy named cell ``bench`` of a model that cells share, so that
     each registration also takes the model's slot and checks the champion's data.
2. ``objreg train-base --time-budget B`` in each.
3. ``--repeats`` rounds: one new kind a round, learned by ``objreg learn`` in both copies (the
   order alternates), each training exactly ``--train-s`` seconds (``learn.max_train_s``, with a
   budget large enough never to shorten it), so that any difference is the services' cost.

Prints a table of wall and stage times; writes ``benchmarks/results/cells.json``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
from pathlib import Path
from typing import Any

import yaml

from benchmarks.common import RESULTS, newest_summary, timed_run, write_result
from benchmarks.learn_object import capture, ensure_base
from benchmarks.services import OBJREG

KINDS = ("pear", "plum", "kiwi", "peach")
STAGES = ("startup", "check", "queued", "ingest", "label", "merge", "replay", "train", "judge", "register")


def _set(ws: Path, values: dict[str, dict[str, Any]]) -> None:
    raw = yaml.safe_load((ws / "params.yaml").read_text())
    for section, keys in values.items():
        raw.setdefault(section, {}).update(keys)
    (ws / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))


def _workspaces(root: Path, base_budget: float, train_s: float) -> dict[str, Path]:
    """The two copies, each with its base champion (made once; reused by a rerun)."""
    from flows.services import up, urls

    seed = root / "seed"
    if not (seed / "params.yaml").is_file():
        timed_run([OBJREG, "init", str(seed)])
    address = urls(up(root / "services"))
    learn = {"learn": {"time_budget_s": 10 * train_s + 120, "max_train_s": train_s}}
    settings = {
        "embedded": learn,
        "served": {**learn, "workspace": {
            "cell": "bench", "mlflow_tracking_uri": address["MLFLOW_TRACKING_URI"],
            "prefect_api_url": address["PREFECT_API_URL"], "dvc_remote": str(root / "plant-dvc-remote")}},
    }
    spaces = {}
    for mode, values in settings.items():
        ws = root / mode
        if not ws.is_dir():
            shutil.copytree(seed, ws, symlinks=True)
            _set(ws, values)
            timed_run([OBJREG, "init", str(ws)])  # the DVC remote from the params
        ensure_base(ws, base_budget)
        spaces[mode] = ws
    return spaces


def _table(rows: list[dict[str, Any]]) -> str:
    head = "| round | mode | kind | wall s | registered at s | " + " | ".join(f"{s} s" for s in STAGES) + " |"
    lines = [head, "|" + "---|" * (5 + len(STAGES))]
    for r in rows:
        stages = " | ".join(f"{r['stages_s'].get(s, 0.0):.1f}" for s in STAGES)
        lines.append(f"| {r['round']} | {r['mode']} | {r['label']} | {r['wall_s']:.1f} | "
                     f"{r['registered_at_s']:.1f} | {stages} |")
    return "\n".join(lines)


def overhead(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Median of served minus embedded, per round: wall seconds and each stage's."""
    rounds = sorted({r["round"] for r in rows})
    pair = {(r["round"], r["mode"]): r for r in rows}
    diffs = {"wall_s": [pair[k, "served"]["wall_s"] - pair[k, "embedded"]["wall_s"] for k in rounds]}
    for stage in STAGES:
        diffs[stage] = [pair[k, "served"]["stages_s"].get(stage, 0.0)
                        - pair[k, "embedded"]["stages_s"].get(stage, 0.0) for k in rounds]
    return {key: round(statistics.median(values), 2) for key, values in diffs.items()}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-cells"))
    parser.add_argument("--base-budget", type=float, default=90.0)
    parser.add_argument("--train-s", type=float, default=15.0)
    parser.add_argument("--repeats", type=int, default=2, choices=range(1, len(KINDS) + 1))
    parser.add_argument("--keep-services", action="store_true", help="Leave the services running.")
    args = parser.parse_args(argv)
    root = args.workspace.resolve()
    root.mkdir(parents=True, exist_ok=True)
    from flows.services import down

    try:
        spaces = _workspaces(root, args.base_budget, args.train_s)
        rows = []
        for round_, kind in enumerate(KINDS[:args.repeats]):
            folder = capture(spaces["embedded"], kind, seed=20 + round_)
            order = ("embedded", "served") if round_ % 2 == 0 else ("served", "embedded")
            for mode in order:
                wall = timed_run([OBJREG, "learn", "--label", kind, "--captures", str(folder / "front"),
                                  "--captures-back", str(folder / "back"), "-w", str(spaces[mode])])
                rows.append({"round": round_, "mode": mode, "wall_s": round(wall, 1),
                             **newest_summary(spaces[mode], kind)})
    finally:
        if not args.keep_services:
            down(root / "services")
    result = {"workspace": str(root), "train_s": args.train_s, "rows": rows, "overhead": overhead(rows)}
    path = write_result(RESULTS / "cells.json", result)
    print("\n" + _table(rows))
    print("\nserved - embedded, median over rounds: " +
          ", ".join(f"{k} {v:+.1f}" for k, v in result["overhead"].items() if v))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
