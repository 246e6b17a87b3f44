"""Fitting training into a registration's wall-clock budget.

The operator waits for the whole registration, not for the training alone. So the training
gets what is left of ``learn.time_budget_s`` once ingest, labelling and the data commit are done,
minus what evaluation and registration will take. The judging is estimated from two measured
speeds: seconds per gate image whose body maps are cached (only the heads run), and seconds of
the body's maps of one image, which the new object's held-out views need on top (no map of them
is cached yet; the champion does not run on them).

A machine busy with something else judges slower than when those speeds were measured. Two
measurements see it:

* each speed is saved with a :func:`machine_probe_s` taken beside it (a fixed few milliseconds of
  convolutions), and a registration probes again before it splits its budget: the speeds are
  scaled by the ratio (:func:`load_factor`), down as well as up (a probe is the fastest of its
  runs, so noise can only make it slower: a faster reading is a faster machine, or speeds
  saved in a slow moment). It sees a slower machine, but the fastest of a few
  milliseconds slips between a neighbour's time slices, and a burst of this command's own work
  in those milliseconds reads as a slower machine: the training probes again and keeps the
  lowest reading (:class:`BusyMachineReserve`), handing back what the split over-counted;
* :class:`MachineShare` counts the CPU seconds other processes took from the cores while the
  registration ran (system-wide counters, less this process and its children's): a spinning
  neighbour slows a registration's judge about 2x, whatever the probe saw. It is read while
  the registration trains (its torch threads busy, as the judge's will be; while the process
  only imports or waits a neighbour takes more than it could then), by
  :class:`BusyMachineReserve`, which ends the training early by what the judge will need on top
  of what the split counted, so that the registration still ends within its budget, the training
  taking what the machine gives.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import psutil

from ml.dataset.fsutil import atomic_write_text
from ml.engine.trainer import HookBase

JUDGE_SPEED_FILE = "learn-timing.json"  # in the workspace's state folder
GUESSED_JUDGE_S_PER_IMAGE = 0.2  # before any measurement: a full forward pass on this CPU
GUESSED_BODY_S_PER_IMAGE = GUESSED_JUDGE_S_PER_IMAGE  # the body's maps of an image, before measuring


class BudgetError(ValueError):
    """The budget is spent before training could start."""


def training_seconds(
    budget_s: float,
    elapsed_s: float,
    eval_images: int,
    seconds_per_image: float,
    reserve_s: float,
    min_train_s: float = 5.0,
    uncached_images: int = 0,
    body_s_per_image: float = 0.0,
) -> float:
    """Seconds the training may use.

    Args:
        budget_s: the whole registration's budget.
        elapsed_s: spent so far (ingest, labelling, data commit, model load).
        eval_images: images the candidate will be evaluated on.
        seconds_per_image: measured judging time per image (whole judge stage).
        reserve_s: registration and summary (MLflow writes, artifacts).
        min_train_s: below this the registration cannot train: an error.
        uncached_images: of ``eval_images``, those whose body maps are not cached (the new
            object's held-out views): the judge computes the candidate's body maps of them
            first; the champion does not run on them.
        body_s_per_image: the measured seconds of the body's maps of one image.
    Raises:
        BudgetError: less than ``min_train_s`` would be left.
    """
    after = judging_seconds(eval_images, seconds_per_image, uncached_images, body_s_per_image) + reserve_s
    left = budget_s - elapsed_s - after
    if left < min_train_s:
        raise BudgetError(
            f"time budget {budget_s:.0f} s leaves {max(left, 0):.1f} s to train (needs >= "
            f"{min_train_s:.0f} s; {elapsed_s:.1f} s spent before training, about "
            f"{after:.1f} s needed after it): raise --time-budget")
    return left


def judging_seconds(eval_images: int, seconds_per_image: float, uncached_images: int = 0,
                    body_s_per_image: float = 0.0) -> float:
    """The judge stage's expected seconds (the arguments as in :func:`training_seconds`)."""
    return eval_images * seconds_per_image + uncached_images * body_s_per_image


def _saved(state_dir: Path) -> dict:
    try:
        saved = json.loads((Path(state_dir) / JUDGE_SPEED_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return saved if isinstance(saved, dict) else {}


def _number(saved: dict, key: str, guess: float) -> float:
    try:
        return float(saved[key])
    except (KeyError, TypeError, ValueError):
        return guess


def machine_probe_s(repeats: int = 15) -> float:
    """The fastest of ``repeats`` runs of one fixed convolution (a 64-channel 3x3 over 64x64,
    about 150 MFLOP) on this process's torch threads: how fast the machine computes right now.
    The fastest, not the median: a moment's hiccup (a collection, another thread of this
    process waking) must not read as a busy machine, while a neighbour holding a core slows
    every run."""
    import torch

    generator = torch.Generator().manual_seed(0)
    x = torch.randn(1, 64, 64, 64, generator=generator)
    w = torch.randn(64, 64, 3, 3, generator=generator)
    times = []
    with torch.no_grad():
        torch.nn.functional.conv2d(x, w, padding=1)  # first call: allocation, kernel choice
        for _ in range(repeats):
            started = time.perf_counter()
            torch.nn.functional.conv2d(x, w, padding=1)
            times.append(time.perf_counter() - started)
    return min(times)


LOAD_DEAD_BAND = 1.3  # a slower probe within this ratio of the saved one is the same machine: noise
# A faster probe within this ratio is the same machine too. Narrower: a probe is the fastest of
# its runs, so noise only slows it (the saved one too, which is the lower of two)
FASTER_DEAD_BAND = 1.1
FASTEST_LOAD = 0.5  # counted at most twice as fast as when the speeds were measured


def saved_probe_s(state_dir: Path) -> float:
    """The :func:`machine_probe_s` the saved judging speeds were measured beside; 0 when none."""
    return max(0.0, _number(_saved(state_dir), "probe_s", 0.0))


def load_between(probe_s: float, saved_s: float) -> float:
    """How much slower a machine that probes ``probe_s`` is than one that probed ``saved_s``:
    their ratio when it is beyond :data:`LOAD_DEAD_BAND` (at most 4) or below
    1 / :data:`FASTER_DEAD_BAND` (a faster machine, at least :data:`FASTEST_LOAD`); 1 otherwise,
    and when either is unknown (0). On 2026-12-25 the saved probes of the benchmark's bases
    read 1.29x the day's, whose judges and forwards ran 0.66-0.68x as long as saved."""
    if saved_s <= 0 or probe_s <= 0:
        return 1.0
    ratio = probe_s / saved_s
    if ratio >= LOAD_DEAD_BAND:
        return min(4.0, ratio)
    return max(FASTEST_LOAD, ratio) if ratio * FASTER_DEAD_BAND <= 1.0 else 1.0


def load_factor(state_dir: Path, probe_s: float) -> float:
    """How much slower the machine is now (``probe_s``) than when the saved speeds were
    measured (their probe): :func:`load_between` the two."""
    return load_between(probe_s, saved_probe_s(state_dir))


OTHERS_DEAD_BAND = 0.3  # cores others use that still count as a quiet machine (daemons, a client)
SHARE_MIN_WALL_S = 2.0  # below this the CPU counters' 10 ms ticks say too little
MAX_SLOWDOWN = 4.0
# Torch's threads wait for one another at every operation, so a neighbour that holds a core part
# of the time slows all of them. Measured on this 2-core machine, 2026-12-24, beside one process
# spinning a core, which a training saw take 0.74-0.81 cores: the judge of a 90 s registration
# took 24.6-32.4 s (median 29.5, 8 registrations) against 9.7-19.9 s quiet (median 14.0, 17),
# 2.1x (1 + 1.4 * others); bare 2-thread convolutions 2.35-3.00x
# (`python -m benchmarks.machine_share`). 1.5, a little on the budget's side.
OTHERS_SLOWDOWN = 1.5


def _own_cpu_s(process: psutil.Process) -> float:
    """CPU seconds of this process, its reaped children and its live descendants (a cold
    ``objreg learn``'s Prefect server is one: its work is the registration's, not a neighbour's)."""
    times = process.cpu_times()
    total = times.user + times.system + times.children_user + times.children_system
    for child in process.children(recursive=True):
        try:
            child_times = child.cpu_times()
        except psutil.Error:  # exited between the listing and the read
            continue
        total += child_times.user + child_times.system
    return total


def _busy_cpu_s() -> float:
    """CPU seconds every core has spent busy since boot (``guest`` is already in ``user``)."""
    t = psutil.cpu_times()
    return sum(getattr(t, name, 0.0) for name in ("user", "nice", "system", "irq", "softirq", "steal"))


class MachineShare:
    """How much of the machine other processes took since this object was made.

    ``others_cores()``: the cores' busy CPU seconds less this process tree's, over the wall
    seconds between. ``slowdown()``: how much slower this process's torch work runs beside them,
    ``1 + OTHERS_SLOWDOWN * others`` (1 within :data:`OTHERS_DEAD_BAND` or before
    :data:`SHARE_MIN_WALL_S`; at most :data:`MAX_SLOWDOWN`). Counters over seconds, not a probe
    of milliseconds, so time slicing cannot hide a neighbour."""

    def __init__(self) -> None:
        self._process = psutil.Process()
        self._start = self._sample()

    def _sample(self) -> tuple[float, float, float]:
        return time.monotonic(), _busy_cpu_s(), _own_cpu_s(self._process)

    def others_cores(self) -> float | None:
        """Cores' worth of CPU others used since the start; None before :data:`SHARE_MIN_WALL_S`."""
        wall0, busy0, own0 = self._start
        wall1, busy1, own1 = self._sample()
        if wall1 - wall0 < SHARE_MIN_WALL_S:
            return None
        return max(0.0, (busy1 - busy0) - (own1 - own0)) / (wall1 - wall0)

    def slowdown(self) -> float:
        others = self.others_cores()
        if others is None or others < OTHERS_DEAD_BAND:
            return 1.0
        return min(MAX_SLOWDOWN, 1.0 + OTHERS_SLOWDOWN * others)


REPROBE_EVERY_S = 5.0  # while training: a probe costs ~0.05 s


class BusyMachineReserve(HookBase):
    """A training hook that fits the time kept for the work after training (judging,
    registering) to the machine as the training finds it, not as one probe before it saw it.

    The budget's split counted the judge's ``judge_s`` quiet seconds ``assumed`` times (its
    :func:`load_between` ``probe_s`` and ``saved_probe_s``) and ``reserve_s`` besides. Two readings
    correct it while the training runs:

    * a :class:`MachineShare` begun when the hook is made (with the training's set-up, before
      its first step), re-read at most every ``every_s``: a neighbour that takes the cores makes
      the judge slower than counted, and the hook keeps ``(judge_s + reserve_s) * (slowdown -
      assumed)`` more;
    * :func:`machine_probe_s` again before the first step and every :data:`REPROBE_EVERY_S`,
      the fastest reading kept: the split's probe takes 45 ms, and a burst of this command's own
      Prefect traffic in them read 1.4-2.1x on a quiet machine whose judges then ran 1.2x
      (2026-12-25). When the lower reading says the machine is less slow than counted, the
      judge's surplus ``judge_s * (assumed - load)`` is handed back to the training (a negative
      ``end_reserve_s``).

    The time budget then ends the training that much earlier or later and fits its schedule to
    it. ``probe_s`` 0: no re-probing (the split counted no probe)."""

    def __init__(self, judge_s: float, reserve_s: float = 0.0, assumed: float = 1.0,
                 probe_s: float = 0.0, saved_probe_s: float = 0.0, every_s: float = 1.0) -> None:
        self.judge_s = float(judge_s)
        self.reserve_s = float(reserve_s)
        self.assumed = float(assumed)
        self.probe_s = float(probe_s)
        self.saved_probe_s = float(saved_probe_s)
        self.every_s = every_s
        self.slowdown = 1.0
        self.load = self.assumed
        self._share = MachineShare()
        self._read_at = 0.0
        self._probed_at = -float("inf")

    def before_train(self) -> None:
        self._reprobe(time.monotonic())
        self._update()

    def after_step(self) -> None:
        now = time.monotonic()
        if now - self._read_at < self.every_s:
            return
        self._read_at = now
        self.slowdown = self._share.slowdown()
        self._reprobe(now)
        self._update()

    def _reprobe(self, now: float) -> None:
        if self.probe_s <= 0 or now - self._probed_at < REPROBE_EVERY_S:
            return
        self._probed_at = now
        self.probe_s = min(self.probe_s, machine_probe_s())
        self.load = min(self.assumed, load_between(self.probe_s, self.saved_probe_s))

    def _update(self) -> None:
        # a faster machine (load < 1) slowed by a neighbour the probe missed: both count
        need = self.load * self.slowdown if self.load < 1.0 else max(self.load, self.slowdown)
        if need >= self.assumed:
            self.end_reserve_s = (self.judge_s + self.reserve_s) * (need - self.assumed)
        else:
            self.end_reserve_s = self.judge_s * (need - self.assumed)


def judge_seconds_per_image(state_dir: Path) -> float:
    """Judging seconds per gate image with cached body maps, as the last judgement measured it
    (base training's priming or the last registration); a CPU guess before any."""
    return _number(_saved(state_dir), "judge_s_per_image", GUESSED_JUDGE_S_PER_IMAGE)


def body_seconds_per_image(state_dir: Path) -> float:
    """Seconds of the body's maps of one image (read, resized, through the frozen body, stored),
    as base training's priming measured them; a workspace primed before they were measured
    apart has a whole forward's (an over-count), a CPU guess before any."""
    saved = _saved(state_dir)
    return _number(saved, "body_s_per_image", _number(saved, "forward_s_per_image", GUESSED_BODY_S_PER_IMAGE))


def save_judge_seconds_per_image(state_dir: Path, seconds: float, body_s: float | None = None,
                                 probe_s: float | None = None) -> None:
    """Save the judging speed (and the body maps', when measured; else the saved one stays),
    with ``probe_s``, the :func:`machine_probe_s` beside the measurement (a body speed kept
    from before is rescaled to it; None: the speeds are as on the machine of the saved probe,
    which stays)."""
    before = _saved(state_dir)
    probe_s = probe_s or before.get("probe_s")
    saved = {"judge_s_per_image": round(seconds, 4)}
    body = body_s
    if body is None and ("body_s_per_image" in before or "forward_s_per_image" in before):
        body = body_seconds_per_image(state_dir)
        if probe_s and before.get("probe_s"):
            body *= probe_s / float(before["probe_s"])
    if body is not None:
        saved["body_s_per_image"] = round(float(body), 4)
    if probe_s:
        saved["probe_s"] = round(float(probe_s), 6)
    atomic_write_text(Path(state_dir) / JUDGE_SPEED_FILE, json.dumps(saved))


def save_registration_judge_speed(state_dir: Path, judge_s: float, images: int, computed: int,
                                  probe_s: float | None = None, slowdown: float = 1.0) -> None:
    """A registration's judge stage (``judge_s`` over ``images`` gate images, of which it
    computed the body maps of ``computed``, on a machine that probed ``probe_s``) as the
    per-image speed :func:`training_seconds` counts with: those images cost their body maps
    (saved apart) besides. ``slowdown``: what a :class:`MachineShare` saw over
    the judge stage; beyond 1, the speed is saved as the quiet machine of the saved probe would
    have judged (``judge_s / slowdown``), so that a busy registration does not leave the next,
    quiet one short of training."""
    if slowdown > 1.0:  # as the saved probe's machine, which then stays
        judge_s, probe_s = judge_s / slowdown, None
    body_s = computed * body_seconds_per_image(state_dir) * (load_factor(state_dir, probe_s)
                                                             if probe_s else 1.0)
    save_judge_seconds_per_image(state_dir, max(judge_s - body_s, 0.0) / max(images, 1), probe_s=probe_s)
