"""Helpers for the learn-object flow tests: registration-sized params, captures, data state."""

from __future__ import annotations

import subprocess
from pathlib import Path

import yaml

from ml.dataset.versioning import DataRepo
from ml.sim import capture_session
from ml.workspace import Workspace

# a registration small enough for a test: a few seconds of training, a handful of gate images
# new_share 0.5: a tiny model trained 4 s detects the new object at all only when half of its
# steps show it (at the default 0.25 a cell's pear views got no detection at score 0, once)
LEARN = {"learn": {"time_budget_s": 600.0, "warm_time_budget_s": 600.0, "max_train_s": 4.0,
                   "reserve_s": 1.0, "new_share": 0.5,
                   "old_eval_max_images": 8},
         "ingest": {"min_images": 8}}
# every gate open, the unknown-objects one too: a tiny model that trained a step or two can fire
# on the unknown objects at score >= 0.8, and a held-back version would fail a queue test
# (a fresh-clone CI run, 2026-12-21: pear registered as challenger, kiwi then on the old champion)
OPEN_GATES = {"registry": {"new_class_min_ap50": 0.0, "max_old_class_drop": 1.0, "max_confused_share": 1.0,
                           "max_unknown_fp_increase": 1_000_000}}


def set_params(workspace: Path, values: dict) -> None:
    """Update ``params.yaml`` section by section (keys not named stay)."""
    path = workspace / "params.yaml"
    raw = yaml.safe_load(path.read_text())
    for section, keys in values.items():
        raw.setdefault(section, {}).update(keys)
    path.write_text(yaml.safe_dump(raw))


def make_captures(workspace: Path, out: Path, kind: str = "kiwi", views: int = 6, seed: int = 7,
                  session_zoom: float | None = None, **mixed) -> Path:
    """A simulated capture session of ``kind`` (``views`` a side) in ``out``, the camera
    ``session_zoom`` times closer than the scenes' (None: the workspace's ``sim.session_zoom``);
    ``mixed``: the session's ``beside`` / ``copies``."""
    sim = Workspace(workspace).load_params().sim
    if session_zoom is not None:
        sim = sim.model_copy(update={"session_zoom": session_zoom})
    capture_session(out, kind, sim, seed, views_per_side=views, **mixed)
    return out


def data_state(workspace: Path) -> tuple[str | None, str]:
    """(data version, git status of data.dvc) — what a failed request must leave as it was."""
    ws = Workspace(workspace)
    version = DataRepo(ws, ws.load_params().workspace).current_version()
    status = subprocess.run(["git", "status", "--porcelain", "--", "data.dvc"], cwd=workspace,
                            capture_output=True, text=True, check=True).stdout
    return version, status
