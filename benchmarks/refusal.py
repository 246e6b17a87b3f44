"""How fast ``objreg learn`` refuses a bad request, and that it changes nothing.

    python -m benchmarks.refusal [--workspace DIR] [--repeats 3]

1. A workspace without the seed (``objreg init --no-seed``; made once, reused).
2. Each bad request below, ``--repeats`` times, as an operator types it: a fresh ``objreg learn``
   process, timed from its start to its exit (the interpreter, the imports and the checks).
3. Each must exit 1 with one line on stderr naming the problem, and leave ``data.dvc`` and the
   git log as they were.

Prints a table; writes ``benchmarks/results/refusal.json``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, write_result
from benchmarks.services import OBJREG


def _cases(root: Path) -> list[tuple[str, list[str], str]]:
    """(what, ``objreg learn`` arguments, a word the one-line error must hold)."""
    empty = root / "empty-folder"
    empty.mkdir(parents=True, exist_ok=True)
    broken = root / "undecodable"
    broken.mkdir(parents=True, exist_ok=True)
    for i in range(25):
        (broken / f"view{i:02d}.jpg").write_bytes(b"not a picture " * 50)
    return [
        ("bad label", ["--label", "a/b", "--captures", str(broken)], "label"),
        ("missing folder", ["--label", "kiwi", "--captures", str(root / "nowhere")], "no such folder"),
        ("empty folder", ["--label", "kiwi", "--captures", str(empty)], "no images"),
        ("undecodable folder", ["--label", "kiwi", "--captures", str(broken)], "decod"),
    ]


def _state(ws: Path) -> tuple[str, str]:
    log = subprocess.run(["git", "log", "--format=%H"], cwd=ws, capture_output=True, text=True,
                         check=True).stdout
    return (ws / "data.dvc").read_text(), log


def refuse(ws: Path, args: list[str], word: str) -> dict[str, Any]:
    """One refused request: its wall seconds and whether it was refused as it should be."""
    before = _state(ws)
    started = time.perf_counter()
    done = subprocess.run([OBJREG, "learn", *args, "-w", str(ws)], capture_output=True, text=True,
                          timeout=300)
    seconds = time.perf_counter() - started
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    return {"seconds": round(seconds, 2), "exit": done.returncode, "stderr_lines": len(lines),
            "names_it": bool(lines) and word in lines[-1].lower(), "unchanged": _state(ws) == before,
            "error": lines[-1] if lines else ""}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-refusal"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    ws = args.workspace.resolve()
    if not (ws / "params.yaml").is_file():
        subprocess.run([OBJREG, "init", "--no-seed", str(ws)], check=True, capture_output=True)
    rows = []
    for what, learn_args, word in _cases(ws.with_name(ws.name + "-inputs")):
        runs = [refuse(ws, learn_args, word) for _ in range(args.repeats)]
        seconds = [r["seconds"] for r in runs]
        rows.append({"request": what, "median_s": statistics.median(seconds), "min_s": min(seconds),
                     "max_s": max(seconds), "exit_1": all(r["exit"] == 1 for r in runs),
                     "one_line": all(r["stderr_lines"] == 1 for r in runs),
                     "names_it": all(r["names_it"] for r in runs),
                     "nothing_changed": all(r["unchanged"] for r in runs), "error": runs[0]["error"]})
    head = "| request | median s (min-max) | exit 1 | one line | names it | nothing changed | the line |"
    lines = [head, "|---" * 7 + "|"]
    lines += [f"| {r['request']} | {r['median_s']:.2f} ({r['min_s']:.2f}-{r['max_s']:.2f}) | "
              f"{r['exit_1']} | {r['one_line']} | {r['names_it']} | {r['nothing_changed']} | "
              f"{r['error'][:70]} |" for r in rows]
    print("\n".join(lines))
    out = write_result(RESULTS / "refusal.json",
                       {"workspace": str(ws), "repeats": args.repeats, "rows": rows})
    print(f"wrote {out}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
