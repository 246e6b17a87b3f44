"""Two registrations started at the same moment, as two real ``objreg learn`` processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from flows.base_training import base_training
from ml.dataset.versioning import DataRepo
from ml.detector.checkpoint import load_checkpoint
from ml.registry import resolve_checkpoint
from ml.tracking import connect, list_versions
from ml.workspace import Workspace
from tests.flows.test_learn_object import LEARN, _captures, _set

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))


def test_two_learn_processes_at_once_both_register_and_the_last_knows_both(workspace, tmp_path):
    _set(workspace, {**LEARN, "registry": {"new_class_min_ap50": 0.0, "max_old_class_drop": 1.0}})
    base_training(str(workspace), time_budget_s=3.0)
    env = {**os.environ, "OBJREG_WORKSPACE": str(workspace)}
    env.pop("PREFECT_API_URL", None)  # each process: its own ephemeral Prefect, as in the cell
    procs = []
    for kind, seed in (("kiwi", 1), ("pear", 2)):
        cap = _captures(workspace, tmp_path / kind, kind=kind, seed=seed)
        procs.append(subprocess.Popen(
            [OBJREG, "learn", "--label", kind, "--captures", str(cap / "front"), "--captures-back",
             str(cap / "back")], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outputs)

    ws = Workspace(workspace)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    assert {"kiwi", "pear"} <= set(repo.classes().names)
    sessions = set(repo.manifest()["session"])
    assert sum(s.startswith(("kiwi-", "pear-")) for s in sessions) == 2
    assert repo.status().clean
    client = connect(ws.mlflow_tracking_uri(params))
    versions = list_versions(client, params.registry.detector_model_name)
    assert len(versions) == 3  # the base and one per registration, none lost
    last, _ = resolve_checkpoint("champion", ws, client, params.registry.detector_model_name)
    assert {"kiwi", "pear"} <= set(load_checkpoint(last).classes)
