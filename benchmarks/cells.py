"""A registration through the plant's services against the embedded default, side by side.

    python -m benchmarks.cells [--workspace DIR] [--base-budget 90] [--train-s 15] [--repeats 2]
                               [--first-kind 0] [--trainer]

1. ``objreg init`` of one workspace (default params, the simulated seed), copied twice:
   - embedded: MLflow in the workspace's sqlite file, a temporary Prefect server per command;
   - served: ``objreg services up`` (PostgreSQL, an MLflow server on it with proxied artifacts, a
     Prefect server on it), the copy named cell ``bench`` of a model that cells share, so that
     each registration also takes the model's slot and checks the champion's data;
   - trainer (``--trainer``): a served cell ``bench-t`` (a model of its own) whose registrations
     train on trainer ``bench-trainer``: one more copy, deployed with ``objreg deploy --trainer``
     and run by a process worker that this benchmark starts. The views go through the DVC remote.
2. ``objreg train-base --time-budget B`` in each cell.
3. ``--repeats`` rounds: one new kind a round, learned by ``objreg learn`` in every cell (the
   order rotates), each training exactly ``--train-s`` seconds (``learn.max_train_s``, with a
   budget large enough never to shorten it), so that any difference is the services' cost.

Prints a table of wall and stage times; writes ``benchmarks/results/cells.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import yaml

from benchmarks.common import RESULTS, newest_summary, timed_run, write_result
from benchmarks.learn_object import capture, ensure_base
from benchmarks.services import OBJREG

KINDS = ("pear", "plum", "kiwi", "peach")
STAGES = ("startup", "check", "queued", "ingest", "label", "merge", "handoff", "pull", "replay", "train",
          "judge", "register")
TRAINER = "bench-trainer"


def _set(ws: Path, values: dict[str, dict[str, Any]]) -> None:
    raw = yaml.safe_load((ws / "params.yaml").read_text())
    for section, keys in values.items():
        raw.setdefault(section, {}).update(keys)
    (ws / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))


def _copy(seed: Path, ws: Path, values: dict[str, dict[str, Any]]) -> Path:
    """``seed`` copied to ``ws`` with ``values`` in its params and ``objreg init`` run (once)."""
    if not ws.is_dir():
        shutil.copytree(seed, ws, symlinks=True)
        _set(ws, values)
        timed_run([OBJREG, "init", str(ws)])  # the DVC remote from the params
    return ws


def _workspaces(root: Path, base_budget: float, train_s: float, trainer: bool) -> dict[str, Path]:
    """The cells' copies, each with its base champion, and the trainer's (made once; reused by a
    rerun)."""
    from flows.ops.services import up, urls

    seed = root / "seed"
    if not (seed / "params.yaml").is_file():
        timed_run([OBJREG, "init", str(seed)])
    address = urls(up(root / "services"))
    learn = {"learn": {"time_budget_s": 10 * train_s + 120, "max_train_s": train_s}}
    served = {"mlflow_tracking_uri": address["MLFLOW_TRACKING_URI"],
              "prefect_api_url": address["PREFECT_API_URL"], "dvc_remote": str(root / "plant-dvc-remote")}
    settings = {"embedded": learn, "served": {**learn, "workspace": {"cell": "bench", **served}}}
    if trainer:
        settings["trainer"] = {**learn, "workspace": {"cell": "bench-t", "trainer": TRAINER, **served},
                               "registry": {"detector_model_name": "objreg-bench-trained"}}
        _copy(seed, root / "trainer-workspace", {"workspace": served})
    spaces = {}
    for mode, values in settings.items():
        spaces[mode] = _copy(seed, root / mode, values)
        ensure_base(spaces[mode], base_budget)
    return spaces


@contextmanager
def _trainer_worker(root: Path) -> Iterator[None]:
    """Trainer ``bench-trainer`` deployed from ``root/trainer-workspace`` and a process worker for
    it (its console in ``root/trainer-worker.log``), stopped at the end."""
    from flows.ops.services import ServicesFolder, urls

    timed_run([OBJREG, "deploy", "--trainer", TRAINER, "--pool", "bench-trainers", "-w",
               str(root / "trainer-workspace")])
    record = json.loads(ServicesFolder(root / "services").record.read_text())
    env = {**os.environ, "PREFECT_API_URL": urls(record)["PREFECT_API_URL"]}
    with (root / "trainer-worker.log").open("w") as log:
        prefect = str(Path(sys.executable).with_name("prefect"))
        command = [prefect, "worker", "start", "--pool", "bench-trainers", "--work-queue", TRAINER]
        worker = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env,
                                  start_new_session=True)
    try:
        yield
    finally:
        os.killpg(worker.pid, signal.SIGINT)  # a worker stops on Ctrl-C; SIGTERM it ignores for long
        try:
            worker.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(worker.pid, signal.SIGKILL)
            worker.wait()


def _table(rows: list[dict[str, Any]]) -> str:
    head = "| round | mode | kind | wall s | registered at s | " + " | ".join(f"{s} s" for s in STAGES) + " |"
    lines = [head, "|" + "---|" * (5 + len(STAGES))]
    for r in rows:
        stages = " | ".join(f"{r['stages_s'].get(s, 0.0):.1f}" for s in STAGES)
        lines.append(f"| {r['round']} | {r['mode']} | {r['label']} | {r['wall_s']:.1f} | "
                     f"{r['registered_at_s']:.1f} | {stages} |")
    return "\n".join(lines)


def overhead(rows: list[dict[str, Any]], mode: str = "served", against: str = "embedded") -> dict[str, float]:
    """Median of ``mode`` minus ``against``, per round: wall seconds and each stage's."""
    rounds = sorted({r["round"] for r in rows})
    pair = {(r["round"], r["mode"]): r for r in rows}
    diffs = {"wall_s": [pair[k, mode]["wall_s"] - pair[k, against]["wall_s"] for k in rounds]}
    for stage in STAGES:
        diffs[stage] = [pair[k, mode]["stages_s"].get(stage, 0.0)
                        - pair[k, against]["stages_s"].get(stage, 0.0) for k in rounds]
    return {key: round(statistics.median(values), 2) for key, values in diffs.items()}


def _rounds(spaces: dict[str, Path], kinds: list[str]) -> list[dict[str, Any]]:
    """One new kind a round, learned in every cell, the order rotating; a row per registration."""
    rows = []
    for round_, kind in enumerate(kinds):
        folder = capture(spaces["embedded"], kind, seed=20 + round_)
        modes = list(spaces)
        for mode in modes[round_ % len(modes):] + modes[:round_ % len(modes)]:
            wall = timed_run([OBJREG, "learn", "--label", kind, "--captures", str(folder / "front"),
                              "--captures-back", str(folder / "back"), "-w", str(spaces[mode])])
            rows.append({"round": round_, "mode": mode, "wall_s": round(wall, 1),
                         **newest_summary(spaces[mode], kind)})
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-cells"))
    parser.add_argument("--base-budget", type=float, default=90.0)
    parser.add_argument("--train-s", type=float, default=15.0)
    parser.add_argument("--repeats", type=int, default=2, choices=range(1, len(KINDS) + 1))
    parser.add_argument("--first-kind", type=int, default=0, choices=range(len(KINDS)),
                        help=f"Start at this kind of {', '.join(KINDS)} (a rerun on the same workspaces).")
    parser.add_argument("--keep-services", action="store_true", help="Leave the services running.")
    parser.add_argument("--trainer", action="store_true", help="Also a cell that trains on a trainer.")
    args = parser.parse_args(argv)
    root = args.workspace.resolve()
    root.mkdir(parents=True, exist_ok=True)
    from flows.ops.services import down

    try:
        spaces = _workspaces(root, args.base_budget, args.train_s, args.trainer)
        with _trainer_worker(root) if args.trainer else nullcontext():
            rows = _rounds(spaces, KINDS[args.first_kind:args.first_kind + args.repeats])
    finally:
        if not args.keep_services:
            down(root / "services")
    result = {"workspace": str(root), "train_s": args.train_s, "rows": rows, "overhead": overhead(rows)}
    if args.trainer:
        result["trainer_overhead"] = overhead(rows, "trainer", "served")
    path = write_result(RESULTS / "cells.json", result)
    print("\n" + _table(rows))
    print("\nserved - embedded, median over rounds: " +
          ", ".join(f"{k} {v:+.1f}" for k, v in result["overhead"].items() if v))
    if args.trainer:
        print("on the trainer - served here, median over rounds: " +
              ", ".join(f"{k} {v:+.1f}" for k, v in result["trainer_overhead"].items() if v))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
