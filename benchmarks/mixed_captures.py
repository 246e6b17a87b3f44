"""Mixed captures: the new object beside known objects, or as two copies, labelled as a
registration labels them (the background labeler, then the champion names the known objects:
``ml/labeling/mixed.py``), judged against the simulator's true boxes.

    python -m benchmarks.mixed_captures [--workspace W] [--kinds pear,orange] [--views 8]

``W`` is a simulated-cell workspace with a champion (default: the first-try benchmark's sim
base, ``/tmp/objreg-first-try/sim``: run ``python -m benchmarks.first_try`` first). For every
new kind, sessions of ``--views`` views a side: with two of the champion's classes beside it,
and two copies of it beside one. Per session:

* views whose labels are trusted (accepted: no flag left), and how many the champion resolved;
* the mean IoU of the new object's true boxes with the best new box on the accepted views (a
  true box no new box overlaps counts 0), and the share found at IoU >= 0.5;
* known objects labelled as the new one: a new box overlapping a known object's true box by
  IoU >= 0.5 and no true box of the new object as much;
* known objects named right (a ``known_objects`` entry of their class at IoU >= 0.5).

Goal (issue 39): >= 0.90 mean IoU on the new object's boxes, no known object labelled as new.
Prints a table and writes ``benchmarks/results/mixed_captures.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, load_version, markdown_table, write_result

NEW_KINDS = ("pear", "orange", "plum", "kiwi", "ficus")


def sessions(kinds: list[str], known: list[str], views: int, out: Path, sim) -> list[dict[str, Any]]:
    """Two mixed sessions a kind (two known kinds beside it; two copies beside one), rendered
    into ``out`` (kept when already there)."""
    from ml.sim.session import capture_session

    made = []
    for i, kind in enumerate(kinds):
        pair = [known[i % len(known)], known[(i + 2) % len(known)]]
        for name, mixed in ((f"{kind}-beside-{'-'.join(pair)}", {"beside": pair}),
                            (f"{kind}-x2-beside-{pair[0]}", {"beside": pair[:1], "copies": 2})):
            session = capture_session(out / name, kind, sim, 100 + i, views_per_side=views, **mixed)
            made.append({"name": name, "kind": kind, "session": session})
    return made


def judge(results, truth, kind: str) -> dict[str, Any]:
    """The figures of one session (see the module doc)."""
    from ml.labeling import iou

    accepted = [r for r in results if r.ok]
    ious, known_as_new, known_total, known_named = [], 0, 0, 0
    for r in accepted:
        rows = truth[truth["file"] == f"{r.image.parent.name}/{r.image.name}"]
        boxes = {c: [tuple(int(v) for v in b) for b in g[["x1", "y1", "x2", "y2"]].to_numpy()]
                 for c, g in rows.groupby("class_name")}
        new_true = boxes.pop(kind, [])
        ious += [max((iou(t, b) for b in r.boxes), default=0.0) for t in new_true]
        for box in r.boxes:
            on_new = max((iou(box, t) for t in new_true), default=0.0)
            on_known = max((iou(box, t) for ts in boxes.values() for t in ts), default=0.0)
            known_as_new += on_known >= 0.5 and on_known > on_new
        for name, ts in boxes.items():
            known_total += len(ts)
            known_named += sum(any(n == name and iou(b, t) >= 0.5 for b, n in r.known_objects) for t in ts)
    return {"views": len(results), "accepted": len(accepted),
            "mean_iou": round(sum(ious) / len(ious), 3) if ious else None,
            "found_at_0.5": round(sum(v >= 0.5 for v in ious) / len(ious), 3) if ious else None,
            "known_as_new": known_as_new, "known_objects": known_total, "known_named": known_named}


def _rules(text: str) -> list[tuple[float, float]]:
    """``--rules``: ``KNOWN/NEW`` pairs, comma-separated (empty: none given)."""
    try:
        rules = [tuple(float(v) for v in pair.split("/")) for pair in text.split(",") if pair]
    except ValueError:
        rules = [()]
    if any(len(r) != 2 for r in rules):
        raise SystemExit(f"--rules {text!r}: pairs KNOWN/NEW such as 0.8/0.3, comma-separated")
    return rules  # type: ignore[return-value]


def _headline(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ious = sorted(r["mean_iou"] for r in rows if r["mean_iou"] is not None)
    return {"sessions": len(rows), "views": sum(r["views"] for r in rows),
            "accepted": sum(r["accepted"] for r in rows),
            "median_session_mean_iou": ious[len(ious) // 2] if ious else None,
            "known_as_new": sum(r["known_as_new"] for r in rows),
            "known_named": sum(r["known_named"] for r in rows),
            "known_objects": sum(r["known_objects"] for r in rows)}


def table(rows: list[dict[str, Any]]) -> str:
    return markdown_table(
        ["session", "known at / new under score", "views accepted / all", "resolved by the champion",
         "new object: mean IoU", "found at IoU 0.5", "known labelled as new", "known named right"],
        ([r["name"], r["rule"], f"{r['accepted']} / {r['views']}", r["resolved"],
          "-" if r["mean_iou"] is None else f"{r['mean_iou']:.3f}",
          "-" if r["found_at_0.5"] is None else f"{r['found_at_0.5']:.3f}", r["known_as_new"],
          f"{r['known_named']} / {r['known_objects']}"] for r in rows))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.mixed_captures", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-first-try/sim"),
                    help="A sim workspace with a champion.")
    ap.add_argument("--kinds", default=",".join(NEW_KINDS))
    ap.add_argument("--views", type=int, default=8, help="Views a side.")
    ap.add_argument("--rules", default="", help="label.mixed_known_score/mixed_new_max_score pairs to "
                    "compare, e.g. 0.8/0.8,0.8/0.5 (default: params').")
    ap.add_argument("--out", type=Path, default=RESULTS / "cache" / "mixed-captures")
    args = ap.parse_args(argv)
    rules = _rules(args.rules)
    if not (args.workspace / "params.yaml").is_file():
        raise SystemExit(f"{args.workspace}: no workspace (python -m benchmarks.first_try makes one)")

    from ml.labeling import make_labeler
    from ml.labeling.mixed import resolve_with_champion

    champion, _, params = load_version(args.workspace)
    known = list(champion.classes)
    rules = rules or [(params.label.mixed_known_score, params.label.mixed_new_max_score)]
    rows = []
    for s in sessions([k for k in args.kinds.split(",") if k], known, args.views, args.out, params.sim):
        session = s["session"]
        labelled = make_labeler(params.label).label(session.images(), session.empty_image)
        for known_at, new_under in rules:
            started = time.perf_counter()
            label = params.label.model_copy(update={"mixed_known_score": known_at,
                                                    "mixed_new_max_score": new_under})
            resolved, n = resolve_with_champion(labelled, champion, label)
            rows.append({"name": s["name"], "kind": s["kind"], "rule": f"{known_at:g}/{new_under:g}",
                         "resolved": n,
                         "seconds": round(time.perf_counter() - started, 1),
                         **judge(resolved, session.ground_truth(), s["kind"])})
            print(table(rows[-1:]), flush=True)
    headline = {f"{a:g}/{b:g}": _headline([r for r in rows if r["rule"] == f"{a:g}/{b:g}"]) for a, b in rules}
    result = {"workspace": str(args.workspace), "champion_classes": known, "views": args.views,
              "rows": rows, "headline": headline}
    print(table(rows))
    print(headline)
    write_result(RESULTS / "mixed_captures.json", result)
    return result


if __name__ == "__main__":
    main()
