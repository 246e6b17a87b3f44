"""Fitting training into a registration's wall-clock budget.

The operator waits for the whole registration, not for the training alone. So the training
gets what is left of ``learn.time_budget_s`` once ingest, labelling and the data commit are done,
minus what evaluation and registration will take. The judging is estimated from two measured
speeds: seconds per gate image whose body maps are cached (only the heads run), and seconds of a
whole forward pass, which the new object's held-out views need (no map of them is cached yet).

A machine busy with something else judges slower than when those speeds were measured. So each
measurement is saved with a :func:`machine_probe_s` taken beside it (a fixed few milliseconds of
convolutions), and a registration probes again before it splits its budget: the speeds are scaled
by the ratio (:func:`load_factor`), and the training takes what is left.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ml.dataset.fsutil import atomic_write_text

JUDGE_SPEED_FILE = "learn-timing.json"  # in the workspace's state folder
GUESSED_JUDGE_S_PER_IMAGE = 0.2  # before any measurement: a full forward pass on this CPU
GUESSED_FORWARD_S_PER_IMAGE = GUESSED_JUDGE_S_PER_IMAGE  # the body included, before measuring one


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
    forward_s_per_image: float = 0.0,
) -> float:
    """Seconds the training may use.

    Args:
        budget_s: the whole registration's budget.
        elapsed_s: spent so far (ingest, labelling, data commit, model load).
        eval_images: images the candidate will be evaluated on.
        seconds_per_image: measured judging time per image (whole judge stage).
        reserve_s: registration and summary (MLflow writes, artifacts).
        min_train_s: below this the registration cannot train: an error.
        uncached_images: of ``eval_images``, those whose body maps are not cached: the judge
            runs the candidate's whole forward on them, then the champion's heads (the
            champion's detections on them are not cached either).
        forward_s_per_image: the measured seconds of that whole forward, per image.
    Raises:
        BudgetError: less than ``min_train_s`` would be left.
    """
    after = judging_seconds(eval_images, seconds_per_image, uncached_images, forward_s_per_image) + reserve_s
    left = budget_s - elapsed_s - after
    if left < min_train_s:
        raise BudgetError(
            f"time budget {budget_s:.0f} s leaves {max(left, 0):.1f} s to train (needs >= "
            f"{min_train_s:.0f} s; {elapsed_s:.1f} s spent before training, about "
            f"{after:.1f} s needed after it): raise --time-budget")
    return left


def judging_seconds(eval_images: int, seconds_per_image: float, uncached_images: int = 0,
                    forward_s_per_image: float = 0.0) -> float:
    """The judge stage's expected seconds (the arguments as in :func:`training_seconds`)."""
    return eval_images * seconds_per_image + uncached_images * (forward_s_per_image + seconds_per_image)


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


LOAD_DEAD_BAND = 1.3  # a probe within this ratio of the saved one is the same machine: noise


def load_factor(state_dir: Path, probe_s: float) -> float:
    """How much slower the machine is now (``probe_s``) than when the saved speeds were
    measured (their probe): their ratio when it is beyond :data:`LOAD_DEAD_BAND`, at most 4;
    1 otherwise, and when nothing was saved with a probe. Never below 1: a machine that only
    seems faster would leave the judge short."""
    then = _number(_saved(state_dir), "probe_s", 0.0)
    if then <= 0 or probe_s <= 0:
        return 1.0
    ratio = probe_s / then
    return min(4.0, ratio) if ratio >= LOAD_DEAD_BAND else 1.0


def judge_seconds_per_image(state_dir: Path) -> float:
    """Judging seconds per gate image with cached body maps, as the last judgement measured it
    (base training's priming or the last registration); a CPU guess before any."""
    return _number(_saved(state_dir), "judge_s_per_image", GUESSED_JUDGE_S_PER_IMAGE)


def forward_seconds_per_image(state_dir: Path) -> float:
    """Seconds of a whole forward pass (body included) per image, as base training's priming
    measured it on the gate images; a CPU guess before."""
    return _number(_saved(state_dir), "forward_s_per_image", GUESSED_FORWARD_S_PER_IMAGE)


def save_judge_seconds_per_image(state_dir: Path, seconds: float, forward_s: float | None = None,
                                 probe_s: float | None = None) -> None:
    """Save the judging speed (and the forward pass's, when measured; else the saved one stays),
    with ``probe_s``, the :func:`machine_probe_s` beside the measurement (a forward speed kept
    from before is rescaled to it)."""
    before = _saved(state_dir)
    saved = {"judge_s_per_image": round(seconds, 4)}
    forward = forward_s
    if forward is None and "forward_s_per_image" in before:
        forward = float(before["forward_s_per_image"])
        if probe_s and before.get("probe_s"):
            forward *= probe_s / float(before["probe_s"])
    if forward is not None:
        saved["forward_s_per_image"] = round(float(forward), 4)
    if probe_s:
        saved["probe_s"] = round(float(probe_s), 6)
    atomic_write_text(Path(state_dir) / JUDGE_SPEED_FILE, json.dumps(saved))


def save_registration_judge_speed(state_dir: Path, judge_s: float, images: int, computed: int,
                                  probe_s: float | None = None) -> None:
    """A registration's judge stage (``judge_s`` over ``images`` gate images, of which it
    computed the body maps of ``computed``, on a machine that probed ``probe_s``) as the
    per-image speed :func:`training_seconds` counts with: those images cost a whole forward
    (saved apart) and a second heads pass."""
    body_s = computed * forward_seconds_per_image(state_dir) * (load_factor(state_dir, probe_s)
                                                                if probe_s else 1.0)
    save_judge_seconds_per_image(state_dir, max(judge_s - body_s, 0.0) / max(images + computed, 1),
                                 probe_s=probe_s)
