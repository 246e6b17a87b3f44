"""Fitting training into a registration's wall-clock budget.

The operator waits for the whole registration, not for the training alone. So the training
gets what is left of ``learn.time_budget_s`` once ingest, labelling and the data commit are done,
minus what evaluation and registration will take (estimated from the measured inference time).
"""

from __future__ import annotations

import json
from pathlib import Path

from ml.dataset.fsutil import atomic_write_text

JUDGE_SPEED_FILE = "learn-timing.json"  # in the workspace's state folder
GUESSED_JUDGE_S_PER_IMAGE = 0.2  # before any measurement: a full forward pass on this CPU


class BudgetError(ValueError):
    """The budget is spent before training could start."""


def training_seconds(
    budget_s: float,
    elapsed_s: float,
    eval_images: int,
    seconds_per_image: float,
    reserve_s: float,
    min_train_s: float = 5.0,
) -> float:
    """Seconds the training may use.

    Args:
        budget_s: the whole registration's budget.
        elapsed_s: spent so far (ingest, labelling, data commit, model load).
        eval_images: images the candidate will be evaluated on.
        seconds_per_image: measured inference time per image.
        reserve_s: registration and summary (MLflow writes, artifacts).
        min_train_s: below this the registration cannot train: an error.
    Raises:
        BudgetError: less than ``min_train_s`` would be left.
    """
    left = budget_s - elapsed_s - eval_images * seconds_per_image - reserve_s
    if left < min_train_s:
        raise BudgetError(
            f"time budget {budget_s:.0f} s leaves {max(left, 0):.1f} s to train (needs >= "
            f"{min_train_s:.0f} s; {elapsed_s:.1f} s spent before training, about "
            f"{eval_images * seconds_per_image + reserve_s:.1f} s needed after it): raise "
            f"--time-budget")
    return left


def judge_seconds_per_image(state_dir: Path) -> float:
    """Judging seconds per gate image, as the last judgement measured it (base training's
    priming or the last registration); a CPU guess before any."""
    try:
        saved = json.loads((Path(state_dir) / JUDGE_SPEED_FILE).read_text(encoding="utf-8"))
        return float(saved["judge_s_per_image"])
    except (OSError, ValueError, KeyError, TypeError):
        return GUESSED_JUDGE_S_PER_IMAGE


def save_judge_seconds_per_image(state_dir: Path, seconds: float) -> None:
    atomic_write_text(Path(state_dir) / JUDGE_SPEED_FILE,
                      json.dumps({"judge_s_per_image": round(seconds, 4)}))
