"""A registration cold (``objreg learn`` alone) against warm (through ``objreg worker``), from the
same base champion and the same captures.

    python -m benchmarks.warm_learn [--workspace DIR] [--base-budget 150] [--kind pear]
                                    [--fresh-per-class 40] [--set learn.lr=0.005 ...]
                                    [--cold-budget 45] [--warm-budget 30]

1. A base workspace (``objreg init`` + ``objreg train-base --time-budget B``) unless
   ``--workspace`` has a champion; two copies of it, one per mode, so that each registration
   starts from the same champion and data.
2. cold: ``objreg learn`` of ``--kind`` (30 views a side) in a fresh process, Prefect ephemeral.
3. warm: ``objreg worker`` is started on the other copy; once it is ready, the same
   ``objreg learn`` is timed from the command's start to its exit.
4. Each registered model is also judged on fresh simulated scenes (``--fresh-per-class`` boxes
   a class) that no model trained on.

Prints a table; writes ``benchmarks/results/warm_learn.json``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, newest_summary, timed_run, write_result
from benchmarks.learn_object import ap50_by_class, capture, ensure_base, fresh_scenes
from benchmarks.services import OBJREG


def _copy(base: Path, mode: str) -> Path:
    """A copy of the base workspace for one mode (made afresh every run)."""
    out = base.with_name(f"{base.name}-{mode}")
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out, symlinks=True, ignore=shutil.ignore_patterns("worker.json"))
    return out


def _apply(ws: Path, overrides: list[str]) -> None:
    """``--set learn.lr=0.005`` ...: written into the copy's params.yaml; then the replay memory
    is chosen for those params now, as base training does for its champion, so that the timed
    registration does not pay for it."""
    if not overrides:
        return
    import yaml

    from ml.dataset.versioning import DataRepo
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect
    from ml.workspace import Workspace
    from tasks.learn import update_replay_memory

    raw = yaml.safe_load((ws / "params.yaml").read_text())
    for item in overrides:
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        raw.setdefault(section, {})[name] = yaml.safe_load(value)
    (ws / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    w = Workspace(ws)
    params = w.load_params()
    path, version = resolve_checkpoint("champion", w, connect(w.mlflow_tracking_uri(params)),
                                       params.detector_model)
    update_replay_memory.fn(w, DataRepo(w, params.workspace).manifest(), list(params.seed.classes),
                            params.learn, path, str(version.version))


def _learn(ws: Path, kind: str, folder: Path) -> float:
    return timed_run([OBJREG, "learn", "--label", kind, "--captures", str(folder / "front"),
                 "--captures-back", str(folder / "back"), "-w", str(ws)])


def _start_worker(ws: Path, log: Path, timeout: float = 300) -> subprocess.Popen:
    from flows.worker import read_record
    from ml.workspace import Workspace

    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "OBJREG_WORKSPACE")}
    worker = subprocess.Popen([OBJREG, "worker", "-w", str(ws)], stdout=log.open("w"),
                              stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + timeout
    while read_record(Workspace(ws)) is None:
        if worker.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"objreg worker did not start: {log.read_text()[-2000:]}")
        time.sleep(0.5)
    return worker


def _fresh(ws: Path, version: str, kind: str, scenes) -> dict[str, Any]:
    """AP50 on ``scenes`` (truth, root: fresh scenes of the old classes and ``kind``): the new
    class, the old classes' mean, the worst drop against the base champion (v1)."""
    from ml.registry import load_model
    from ml.tracking import connect
    from ml.workspace import Workspace

    w = Workspace(ws)
    params = w.load_params()
    client = connect(w.mlflow_tracking_uri(params))
    name = params.detector_model
    truth, root = scenes
    after = ap50_by_class(load_model(version, w, client, name), truth, root)
    before = ap50_by_class(load_model("1", w, client, name), truth, root)
    old = [c for c in before if c != kind]
    drops = {c: before[c] - after[c] for c in old}
    worst = max(drops, key=drops.get)
    return {"fresh_new_ap50": after[kind], "fresh_old_map50": sum(after[c] for c in old) / len(old),
            "fresh_old_map50_before": sum(before[c] for c in old) / len(old),
            "fresh_worst_old_drop": drops[worst], "fresh_worst_old_class": worst}


def _table(rows: list[dict[str, Any]]) -> str:
    lines = ["| mode | budget s | wall s | registered at s | startup s | train s | judge s | "
             "new AP50 (held-out) | "
             "worst old drop (gate) | alias | fresh scenes: new AP50 | old mAP50 (before) | "
             "worst old drop |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["stages_s"]
        lines.append(
            f"| {r['mode']} | {r['budget_s']:.0f} | {r['wall_s']:.1f} | {r['registered_at_s']:.1f} | "
            f"{s['startup']:.1f} | "
            f"{s['train']:.1f} | {s['judge']:.1f} | {r['new_ap50']:.3f} | {r['worst_old_drop']:+.3f} | "
            f"{r['registered']['alias']} | {r['fresh_new_ap50']:.3f} | {r['fresh_old_map50']:.3f} "
            f"({r['fresh_old_map50_before']:.3f}) | {r['fresh_worst_old_drop']:+.3f} "
            f"({r['fresh_worst_old_class']}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-warm"))
    parser.add_argument("--base-budget", type=float, default=150.0)
    parser.add_argument("--kind", default="pear")
    parser.add_argument("--fresh-per-class", type=int, default=40)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="A params override for both registrations (repeatable).")
    parser.add_argument("--cold-budget", type=float, default=None,
                        help="learn.time_budget_s of the cold registration (default: params').")
    parser.add_argument("--warm-budget", type=float, default=None,
                        help="learn.time_budget_s of the warm registration (default: params').")
    args = parser.parse_args(argv)
    base_ws = args.workspace.resolve()
    base = ensure_base(base_ws, args.base_budget)
    folder = capture(base_ws, args.kind, seed=11)
    from ml.workspace import Workspace

    scenes = fresh_scenes(base_ws, [*Workspace(base_ws).load_params().seed.classes, args.kind],
                          args.fresh_per_class)
    rows = []
    for mode in ("cold", "warm"):
        ws = _copy(base_ws, mode)
        budget = args.cold_budget if mode == "cold" else args.warm_budget
        _apply(ws, args.set + ([f"learn.time_budget_s={budget}"] if budget else []))
        worker = _start_worker(ws, ws.with_name(f"{ws.name}.log")) if mode == "warm" else None
        try:
            wall = _learn(ws, args.kind, folder)
        finally:
            if worker is not None:
                worker.send_signal(signal.SIGTERM)
                worker.wait(timeout=120)
        summary = newest_summary(ws, args.kind)
        rows.append({"mode": mode, "budget_s": Workspace(ws).load_params().learn.time_budget_s,
                     "wall_s": round(wall, 1), **summary,
                     **_fresh(ws, str(summary["registered"]["version"]), args.kind, scenes)})
    path = write_result(RESULTS / "warm_learn.json", {"workspace": str(base_ws), "base": base,
                                                "kind": args.kind, "set": args.set,
                                                "budgets": {"cold": args.cold_budget,
                                                            "warm": args.warm_budget},
                                                "runs": rows})
    print("\n" + _table(rows))
    print(f"wrote {path}")
    return {"runs": rows}


if __name__ == "__main__":
    main()
