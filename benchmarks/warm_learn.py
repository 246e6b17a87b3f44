"""A registration cold (``objreg learn`` alone) against warm (through ``objreg worker``), from the
same base champion and the same captures.

    python -m benchmarks.warm_learn [--workspace DIR] [--base-budget 150] [--kind pear]
                                    [--fresh-per-class 40] [--set learn.lr=0.005 ...]
                                    [--cold-budget 45] [--warm-budget 30] [--repeats 1]
                                    [--data sim|eth80] [--real cup/cup1]

1. A base workspace unless ``--workspace`` has a champion: the simulated cell (``objreg init``
   + ``objreg train-base --time-budget B``), or with ``--data eth80`` the ETH-80 photographs
   (apple, car, cow, pear; instances 1-4 train, 5 test). A fresh copy of it per registration,
   so that each starts from the same champion and data.
2. cold: ``objreg learn`` in a fresh process, Prefect ephemeral, of ``--kind`` (30 simulated
   views a side) or of ``--real`` (its 41 ETH-80 views).
3. warm: ``objreg worker`` is started on the other copy; once it is ready, the same
   ``objreg learn`` is timed from the command's start to its exit.
4. Each registered model is also judged on pictures no model trained on: fresh simulated
   scenes (``--fresh-per-class`` boxes a class), or the new category's other ETH-80 instances
   and the old classes' instance 5.
5. ``--repeats N`` runs cold then warm N times, each from its own fresh copy (``--modes warm``:
   the warm ones alone).

Prints a table (and with repeats each mode's medians); writes ``benchmarks/results/warm_learn.json``
(``warm_learn_eth80.json`` with ``--data eth80``).
"""

from __future__ import annotations

import argparse
import shutil
import signal
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, newest_summary, timed_run, write_result
from benchmarks.learn_object import (
    ETH80,
    ap50_by_class,
    capture,
    ensure_base,
    ensure_real_base,
    fresh_scenes,
    judge_unseen,
)
from benchmarks.services import OBJREG, start_worker


def _copy(base: Path, mode: str, repeat: int = 0) -> Path:
    """A copy of the base workspace for one mode and repeat (made afresh every run). Each repeat
    has its own folder: MLflow keeps its sqlite connection to a path it has opened, so a store
    deleted and copied anew under the same path would still be read as the old one."""
    out = base.with_name(f"{base.name}-{mode}" + (f"{repeat + 1}" if repeat else ""))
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
    from ml.learn.prime import refresh_replay_memory
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect
    from ml.workspace import Workspace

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
    refresh_replay_memory(w.replay_memory_file, DataRepo(w, params.workspace).manifest(),
                          list(params.seed.classes), params.learn, path, str(version.version),
                          w.data_dir, params.train.seed)  # as the flow


def _learn(ws: Path, kind: str, folders: list[Path]) -> float:
    """``objreg learn`` of ``kind`` from ``folders`` (front, and back if given): its wall seconds."""
    back = ["--captures-back", str(folders[1])] if len(folders) > 1 else []
    return timed_run([OBJREG, "learn", "--label", kind, "--captures", str(folders[0]), *back,
                      "-w", str(ws)])


def _fresh(ws: Path, version: str, kind: str, scenes) -> dict[str, Any]:
    """AP50 on ``scenes`` (truth, root: fresh scenes of the old classes and ``kind``) of the
    registered ``version`` and of the base champion (v1)."""
    from ml.registry import load_model
    from ml.tracking import connect
    from ml.workspace import Workspace

    w = Workspace(ws)
    params = w.load_params()
    client = connect(w.mlflow_tracking_uri(params))
    name = params.detector_model
    truth, root = scenes
    return _unseen_figures(ap50_by_class(load_model("1", w, client, name), truth, root),
                           ap50_by_class(load_model(version, w, client, name), truth, root), kind)


def _unseen_figures(before: dict[str, float], after: dict[str, float], kind: str) -> dict[str, Any]:
    """AP50 on pictures no model trained on, before and after: the new class, the old classes'
    mean, the worst drop."""
    old = [c for c in before if c != kind]
    drops = {c: before[c] - after.get(c, 0.0) for c in old}
    worst = max(drops, key=drops.get)
    return {"unseen_new_ap50": after.get(kind, 0.0),
            "unseen_old_map50": sum(after.get(c, 0.0) for c in old) / len(old),
            "unseen_old_map50_before": sum(before[c] for c in old) / len(old),
            "unseen_worst_old_drop": drops[worst], "unseen_worst_old_class": worst}


def _table(rows: list[dict[str, Any]]) -> str:
    lines = ["| mode | budget s | wall s | registered at s | startup s | train s | judge s | "
             "new AP50 (held-out) | "
             "worst old drop (gate) | alias | unseen: new AP50 | old mAP50 (before) | "
             "worst old drop |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["stages_s"]
        lines.append(
            f"| {r['mode']} | {r['budget_s']:.0f} | {r['wall_s']:.1f} | {r['registered_at_s']:.1f} | "
            f"{s['startup']:.1f} | "
            f"{s['train']:.1f} | {s['judge']:.1f} | {r['new_ap50']:.3f} | {r['worst_old_drop']:+.3f} | "
            f"{r['registered']['alias']} | {r['unseen_new_ap50']:.3f} | {r['unseen_old_map50']:.3f} "
            f"({r['unseen_old_map50_before']:.3f}) | {r['unseen_worst_old_drop']:+.3f} "
            f"({r['unseen_worst_old_class']}) |")
    return "\n".join(lines)


def _registrations(args, base_ws: Path) -> list[dict[str, Any]]:
    """Cold then warm, ``args.repeats`` times, each from a fresh copy of ``base_ws``."""
    from ml.workspace import Workspace

    if args.data == "eth80":
        category, instance = args.real.split("/")
        kind, folders = category, [ETH80 / category / instance]

        def judge(ws: Path, summary: dict[str, Any]) -> dict[str, Any]:
            seen = judge_unseen(ws, summary, category, instance)
            return _unseen_figures(seen["before"], seen["after"], kind)
    else:
        kind, folder = args.kind, capture(base_ws, args.kind, seed=11)
        folders = [folder / "front", folder / "back"]
        scenes = fresh_scenes(base_ws, [*Workspace(base_ws).load_params().seed.classes, kind],
                              args.fresh_per_class)

        def judge(ws: Path, summary: dict[str, Any]) -> dict[str, Any]:
            return _fresh(ws, str(summary["registered"]["version"]), kind, scenes)
    rows = []
    for repeat in range(args.repeats):
        for mode in args.modes.split(","):
            ws = _copy(base_ws, mode, repeat)
            budget = args.cold_budget if mode == "cold" else args.warm_budget
            key = "learn.time_budget_s" if mode == "cold" else "learn.warm_time_budget_s"
            _apply(ws, args.set + ([f"{key}={budget}"] if budget else []))
            worker = start_worker(ws, ws.with_name(f"{ws.name}.log")) if mode == "warm" else None
            try:
                wall = _learn(ws, kind, folders)
            finally:
                if worker is not None:
                    worker.send_signal(signal.SIGTERM)
                    worker.wait(timeout=120)
            summary = newest_summary(ws, kind)
            rows.append({"mode": mode, "repeat": repeat, "budget_s": summary["time_budget_s"],
                         "wall_s": round(wall, 1), **summary, **judge(ws, summary)})
    return rows


def _medians(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per mode: the median of the times and figures over its repeats."""
    import statistics

    keys = ("registered_at_s", "new_ap50", "unseen_new_ap50", "unseen_worst_old_drop")
    out = []
    for mode in dict.fromkeys(r["mode"] for r in rows):
        mine = [r for r in rows if r["mode"] == mode]
        out.append({"mode": mode, "runs": len(mine),
                    "promoted": sum(r["registered"]["alias"] == "champion" for r in mine),
                    **{k: statistics.median(r[k] for r in mine) for k in keys}})
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-warm"))
    parser.add_argument("--data", choices=("sim", "eth80"), default="sim")
    parser.add_argument("--base-budget", type=float, default=150.0)
    parser.add_argument("--kind", default="pear", help="The simulated object to learn.")
    parser.add_argument("--real", default="cup/cup1", help="The ETH-80 category/instance to learn.")
    parser.add_argument("--fresh-per-class", type=int, default=40)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="A params override for both registrations (repeatable).")
    parser.add_argument("--cold-budget", type=float, default=None,
                        help="learn.time_budget_s of the cold registration (default: params').")
    parser.add_argument("--warm-budget", type=float, default=None,
                        help="learn.warm_time_budget_s of the warm registration (default: params').")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--modes", default="cold,warm", help="cold, warm or both (cold,warm).")
    args = parser.parse_args(argv)
    if not args.modes or not set(args.modes.split(",")) <= {"cold", "warm"}:
        parser.error(f"--modes: {args.modes!r} is not cold, warm or cold,warm")
    if args.data == "eth80" and not (ETH80 / "boxes.csv").is_file():
        raise SystemExit(f"--data eth80: {ETH80} is absent")
    base_ws = args.workspace.resolve()
    base = (ensure_real_base(base_ws, args.base_budget) if args.data == "eth80"
            else ensure_base(base_ws, args.base_budget))
    rows = _registrations(args, base_ws)
    medians = _medians(rows)
    path = write_result(RESULTS / f"warm_learn{'_eth80' if args.data == 'eth80' else ''}.json", {
        "workspace": str(base_ws), "data": args.data, "base": base,
        "kind": args.real if args.data == "eth80" else args.kind, "set": args.set,
        "budgets": {"cold": args.cold_budget, "warm": args.warm_budget}, "runs": rows,
        "medians": medians})
    print("\n" + _table(rows))
    if args.repeats > 1:
        print("\nmedians: " + "; ".join(
            f"{m['mode']}: {m['promoted']}/{m['runs']} promoted, registered at "
            f"{m['registered_at_s']:.1f} s, unseen new AP50 {m['unseen_new_ap50']:.3f}, worst old "
            f"drop {m['unseen_worst_old_drop']:+.3f}" for m in medians))
    print(f"wrote {path}")
    return {"runs": rows, "medians": medians}


if __name__ == "__main__":
    main()
