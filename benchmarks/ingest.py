"""Ingest checks: false rejects on good captures, catches of synthetic bad ones, speed (issue 5).

    .venv/bin/python -m benchmarks.ingest [--views 30] [--eth-every 1] [--quick]

Good images, none of which may be refused:

* **sim**: simulated capture sessions (default cell, 576 x 432, ``--views`` per side) of eight
  kinds and seeds (fruit and workshop objects, small and large);
* **eth80**: every view of every instance in ``../shared/data/eth80`` (256 x 256 PNG; each
  instance folder is ingested as a session, its ``masks/`` ignored).

Each good session goes through :func:`ml.ingest.ingest_captures` (real files, staging and
quarantine in a temp folder): a quarantined view is a **false reject**; ms/image is its wall
time. Then every good view is degraded in memory and judged by the same checks, encoded again
as the camera would (JPEG q92, PNG for ETH-80):

* ``blurred``: Gaussian blur, sigma = 1 % of the long side (5.8 px at 576);
* ``overexposed``: gain x3 (+1.6 stops, clipped); ``underexposed``: gain x1/8 (-3 stops);
* ``one-colour``: the view's mean colour plus noise sigma 2;
* ``duplicate``: an exact copy, a JPEG q70 re-save, a 0.8x resize, +8 grey levels (each must be
  found as a duplicate of its original among the session's views);
* ``blurred+noise`` (reported, not a goal): the blur, then sensor noise sigma 3.

Prints a table and writes ``benchmarks/results/ingest.json``.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import ETH80, RESULTS, write_result
from ml.config import IngestParams, SimParams
from ml.ingest import ingest_captures
from ml.ingest.calibration import BAD_KINDS, bad_counts, session_views
from ml.ingest.dedup import fingerprint

SIM_SESSIONS = [("kiwi", 0), ("apple", 1), ("banana", 2), ("mug", 3), ("nut", 4), ("lime", 5),
                ("screwdriver", 6), ("cube", 7)]
def _ingest(folder: Path, params: IngestParams, tmp: Path, sid: str) -> dict[str, Any]:
    result = ingest_captures(folder, None, tmp / "st", tmp / "q",
                             params.model_copy(update={"min_images": 1}), sid)
    n = result.n_accepted + int((result.quarantined["file"] != "empty.png").sum())
    rejected = result.quarantined[result.quarantined["file"] != "empty.png"]
    return {"images": n, "false_rejects": len(rejected), "seconds": result.seconds,
            "reasons": rejected["reason"].tolist()[:5],
            "min_sharpness": float(result.accepted["sharpness"].min()),
            "min_brightness": float(result.accepted["brightness"].min()),
            "max_brightness": float(result.accepted["brightness"].max()),
            "min_contrast": float(result.accepted["contrast"].min())}


def _sim_sessions(views: int, cache: Path, quick: bool) -> list[tuple[str, Path]]:
    from ml.sim import capture_session

    out = []
    for kind, seed in SIM_SESSIONS[:2] if quick else SIM_SESSIONS:
        folder = cache / f"{kind}-{seed}-{views}"
        if not (folder / "poses.csv").is_file():
            capture_session(folder, kind, SimParams(), seed=seed, views_per_side=views)
        out.append((f"sim/{kind}-{seed}", folder))
    return out


def _eth_sessions(quick: bool) -> list[tuple[str, Path]]:
    if not ETH80.is_dir():
        print(f"eth80 skipped: {ETH80} is absent")
        return []
    folders = sorted(p for p in ETH80.glob("*/*") if p.is_dir())
    return [(f"eth80/{p.name}", p) for p in (folders[::5] if quick else folders)]


def _table(rows: list[dict[str, Any]]) -> str:
    head = ["source", "sessions", "images", "false rejects", "ms/image", *BAD_KINDS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        bad = [f"{r['bad'][k][0]}/{r['bad'][k][1]}" for k in BAD_KINDS]
        lines.append(f"| {r['source']} | {r['sessions']} | {r['images']} | {r['false_rejects']} | "
                     f"{r['ms_per_image']:.1f} | " + " | ".join(bad) + " |")
    return "\n".join(lines)


def _summarise(source: str, runs: list[dict[str, Any]], bad: list[dict[str, list[int]]]) -> dict[str, Any]:
    images = sum(r["images"] for r in runs)
    return {"source": source, "sessions": len(runs), "images": images,
            "false_rejects": sum(r["false_rejects"] for r in runs),
            "ms_per_image": 1000 * sum(r["seconds"] for r in runs) / max(images, 1),
            "bad": {k: [sum(b[k][0] for b in bad), sum(b[k][1] for b in bad)] for k in BAD_KINDS},
            "min_sharpness": min(r["min_sharpness"] for r in runs),
            "min_brightness": min(r["min_brightness"] for r in runs),
            "max_brightness": max(r["max_brightness"] for r in runs),
            "min_contrast": min(r["min_contrast"] for r in runs),
            "rejected": [x for r in runs for x in r["reasons"]][:10]}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ingest", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=30, help="sim views per side (default 30: 60)")
    ap.add_argument("--quick", action="store_true", help="2 sim sessions, 5 ETH-80 instances")
    ap.add_argument("--out", default=str(RESULTS / "ingest.json"))
    ap.add_argument("--cache", default=str(RESULTS / "cache" / "ingest"))
    args = ap.parse_args(argv)
    params = IngestParams()
    rng = np.random.default_rng(0)
    ingest_captures  # noqa: B018 - warm the imports (scipy's FFT) outside the timing
    fingerprint(np.zeros((64, 64, 3), np.uint8), "warm")
    groups = {"sim": _sim_sessions(args.views, Path(args.cache), args.quick),
              "eth80": _eth_sessions(args.quick)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for source, sessions in groups.items():
            if not sessions:
                continue
            runs = [_ingest(folder, params, Path(tmp), f"{source}{k}")
                    for k, (_, folder) in enumerate(sessions)]
            bad = [bad_counts(session_views(folder), params, rng) for _, folder in sessions]
            rows.append(_summarise(source, runs, bad))
    report = {"params": params.model_dump(), "rows": rows,
              "machine": platform.processor() or platform.machine(),
              "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    print(_table(rows))
    out = write_result(Path(args.out), report)
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
