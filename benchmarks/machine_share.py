"""How much slower torch work runs beside CPU-bound neighbours, against what each load measure sees.

``python -m benchmarks.machine_share [--trials 2] [--seconds 6]``

Per trial (quiet, one neighbour, two; interleaved): the seconds a pass of a small 2-thread
convolution stack takes (its slowdown against the quiet median), the budget's short probe
(``ml.learn.budget.machine_probe_s``) against its quiet median, and what a
``ml.learn.budget.MachineShare`` begun with the work saw (others' cores, its slowdown). A
neighbour is a process spinning in pure Python whose parent has exited, so that it is nobody's
child here, as a neighbour on a cell's computer would be. Writes
``benchmarks/results/machine_share.json``. Nothing else may run meanwhile.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from typing import Any

from benchmarks.common import RESULTS, markdown_table, write_result

SPAWN = ("import subprocess, sys; print(subprocess.Popen([sys.executable, '-c', 'while True: pass'], "
         "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).pid)")


def _neighbours(count: int) -> list[int]:
    return [int(subprocess.run([sys.executable, "-c", SPAWN], capture_output=True, text=True,
                               check=True).stdout) for _ in range(count)]


def _work_s_per_pass(seconds: float) -> float:
    """Mean seconds of one pass of six 32-channel 3x3 convolutions over 128x128, for ``seconds``."""
    import torch

    torch.manual_seed(0)
    net = torch.nn.Sequential(*[torch.nn.Conv2d(32, 32, 3, padding=1) for _ in range(6)]).eval()
    x = torch.randn(1, 32, 128, 128)
    passes, started = 0, time.perf_counter()
    with torch.no_grad():
        while time.perf_counter() - started < seconds:
            net(x)
            passes += 1
    return (time.perf_counter() - started) / passes


def trial(neighbours: int, seconds: float) -> dict[str, Any]:
    from ml.learn.budget import MachineShare, machine_probe_s

    pids = _neighbours(neighbours)
    try:
        time.sleep(0.5)
        probe = machine_probe_s()
        share = MachineShare()
        per_pass = _work_s_per_pass(seconds)
        others, slowdown = share.others_cores(), share.slowdown()
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
    return {"neighbours": neighbours, "s_per_pass": per_pass, "probe_s": probe,
            "others_cores": others, "share_slowdown": slowdown}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2, help="Rounds of quiet, one, two neighbours.")
    parser.add_argument("--seconds", type=float, default=6.0, help="Seconds of work a trial.")
    args = parser.parse_args(argv)
    rows = [trial(n, args.seconds) for _ in range(args.trials) for n in (0, 1, 2)]
    quiet = [r for r in rows if r["neighbours"] == 0]
    work0 = statistics.median(r["s_per_pass"] for r in quiet)
    probe0 = statistics.median(r["probe_s"] for r in quiet)
    for r in rows:
        r["work_slowdown"] = r["s_per_pass"] / work0
        r["probe_ratio"] = r["probe_s"] / probe0
    print(markdown_table(
        ["neighbours", "work slowdown", "short probe ratio", "others' cores seen", "share's slowdown"],
        [[r["neighbours"], f"{r['work_slowdown']:.2f}", f"{r['probe_ratio']:.2f}",
          f"{r['others_cores']:.2f}", f"{r['share_slowdown']:.2f}"] for r in rows]))
    path = write_result(RESULTS / "machine_share.json", {"cores": os.cpu_count(), "rows": rows,
                                                           "seconds": args.seconds})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
