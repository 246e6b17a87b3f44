"""The ``objreg`` command as a user runs it: real subprocesses, exit codes, one-line errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from tests.flows.tiny import TINY_PARAMS

OBJREG = [sys.executable, "-m", "flows.app.cli"]
REPO = Path(__file__).resolve().parents[3]


def objreg(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "OBJREG_NO_PROGRESS": "1", "PYTHONPATH": str(REPO), **(env or {})}
    full_env.pop("OBJREG_WORKSPACE", None)
    return subprocess.run([*OBJREG, *args], cwd=cwd, env=full_env, capture_output=True, text=True,
                          timeout=300)


def _error_line(result: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


@pytest.mark.slow
def test_init_then_status_from_the_command_line(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    done = objreg("init", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "seed dataset generated" in done.stdout
    status = objreg("data", "status", cwd=tmp_path)
    assert status.returncode == 0 and status.stdout.startswith("clean at ")
    assert "apple" in status.stdout and "lime" in status.stdout


def test_bad_params_give_one_line_naming_the_key(workspace):
    before = (workspace / "data.dvc").read_text()
    (workspace / "params.yaml").write_text(yaml.safe_dump({"train": {"lr": "fast"}}))
    result = objreg("data", "status", cwd=workspace)
    assert result.returncode == 1
    assert _error_line(result) == "error: params.yaml: train.lr: Input should be a valid number"
    assert (workspace / "data.dvc").read_text() == before


def test_malformed_version_is_refused_before_any_flow_runs(workspace):
    before = (workspace / "data.dvc").read_text()
    result = objreg("data", "checkout", "not-a-version", cwd=workspace)
    assert result.returncode == 1
    assert "is not a data version" in _error_line(result)
    assert "Flow run" not in result.stderr
    assert (workspace / "data.dvc").read_text() == before


def test_no_champion_says_what_to_run(workspace, tmp_path):
    result = objreg("detect", str(workspace / "data" / "images"), "--out", str(tmp_path / "p.json"),
                    cwd=workspace)
    assert result.returncode == 1
    assert "run `objreg train-base`" in _error_line(result)
    assert not (tmp_path / "p.json").exists()


def test_unknown_object_kind_is_named(tmp_path):
    (tmp_path / "params.yaml").write_text("{}\n")
    result = objreg("sim", "capture", "--object", "spaceship", "--out", str(tmp_path / "s"),
                    cwd=tmp_path)
    assert result.returncode == 1
    assert "unknown object kind 'spaceship'" in _error_line(result)
    assert not (tmp_path / "s").exists()


def test_outside_any_workspace(tmp_path):
    result = objreg("data", "status", cwd=tmp_path)
    assert result.returncode == 1
    assert "objreg init" in _error_line(result)


def test_usage_errors_exit_2(tmp_path):
    result = objreg("train-base", "--time-budget", "-5", cwd=tmp_path)
    assert result.returncode == 2
    assert "--time-budget" in result.stderr


def test_sim_capture_writes_a_session(tmp_path):
    (tmp_path / "params.yaml").write_text(
        yaml.safe_dump({"sim": {"image_width": 128, "image_height": 96}}))
    result = objreg("sim", "capture", "--object", "kiwi", "--views", "2", "--out",
                    str(tmp_path / "kiwi"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    session = tmp_path / "kiwi"
    assert len(list((session / "front").iterdir())) == 2
    assert len(list((session / "back").iterdir())) == 2
    assert (session / "empty.png").is_file() and (session / "ground_truth.csv").is_file()


def test_sim_capture_of_a_mixed_session_lists_every_object(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"sim": {"image_width": 192, "image_height": 144}}))
    result = objreg("sim", "capture", "--object", "kiwi", "--views", "2", "--beside", "apple",
                    "--copies", "2", "--out", str(tmp_path / "kiwi"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "(2 of it, beside apple)" in result.stdout
    truth = pd.read_csv(tmp_path / "kiwi" / "ground_truth.csv")
    per_view = truth.groupby("file")["class_name"].apply(sorted)
    assert len(per_view) == 4 and all(names == ["apple", "kiwi", "kiwi"] for names in per_view)
    refused = objreg("sim", "capture", "--object", "kiwi", "--beside", "unicorn", "--out",
                     str(tmp_path / "u"), cwd=tmp_path)
    assert refused.returncode != 0 and "unicorn" in refused.stderr and not (tmp_path / "u").exists()


def test_learn_refuses_bad_requests_with_one_line_and_no_change(workspace, tmp_path):
    before = (workspace / "data.dvc").read_text()
    (tmp_path / "front").mkdir()
    (tmp_path / "garbage").mkdir()
    for i in range(3):
        (tmp_path / "garbage" / f"view{i}.jpg").write_bytes(b"not a picture " * 50)
    cases = [
        (["--label", "../x", "--captures", str(tmp_path / "front")], 1, "label '../x'"),
        (["--label", "kiwi", "--captures", str(tmp_path / "front")], 1, "holds no images"),
        (["--label", "kiwi", "--captures", str(tmp_path / "garbage")], 1,
         "none of the 3 image files"),
        (["--label", "kiwi", "--captures", str(tmp_path / "nowhere")], 1, "nowhere: no such folder"),
        (["--label", "kiwi"], 1, "no captures"),
    ]
    for args, code, message in cases:
        result = objreg("learn", *args, cwd=workspace)
        assert result.returncode == code, result.stderr
        assert message in _error_line(result)
        assert result.stderr.count("\n") == 1  # the one line, nothing else
        assert "Flow run" not in result.stderr  # refused before any flow run
    zero = objreg("learn", "--label", "kiwi", "--captures", str(tmp_path), "--time-budget", "0",
                  cwd=workspace)
    assert zero.returncode == 2 and "must be > 0" in zero.stderr
    absurd = objreg("learn", "--label", "kiwi", "--captures", str(tmp_path), "--time-budget", "99999",
                    cwd=workspace)
    assert absurd.returncode == 1 and "learn.time_budget_s" in _error_line(absurd)
    assert (workspace / "data.dvc").read_text() == before


def test_every_command_activates_the_workspace_before_importing_a_flow_module():
    """Prefect reads PREFECT_HOME and its server timeout once, at import: a flow module imported
    before ``activate`` runs its flows against ~/.prefect with the 20 s start timeout."""
    import ast

    tree = ast.parse((REPO / "flows" / "app" / "cli.py").read_text())
    late = []
    for fn in (n for n in tree.body if isinstance(n, ast.FunctionDef)):
        calls = [n.lineno for n in ast.walk(fn) if isinstance(n, ast.Call)
                 and getattr(n.func, "id", "") == "activate"]
        late += [f"{fn.name}: {node.module}" for node in ast.walk(fn)
                 if calls and isinstance(node, ast.ImportFrom)
                 and (node.module or "").startswith("flows.")
                 and node.module not in ("flows.app.runtime", "flows.label")  # no Prefect import
                 and node.lineno < min(calls)]
    assert late == []


def test_background_pictures_import_as_a_data_version(workspace, tmp_path, prefect_api_url):
    import cv2
    import numpy as np

    shelf = tmp_path / "shelf"
    shelf.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(shelf / f"shelf_{i}.jpg"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    env = {"PREFECT_API_URL": prefect_api_url}
    before = (workspace / "data.dvc").read_text()
    wrong = objreg("data", "import", str(shelf), "--format", "coco", "--role", "background",
                   cwd=workspace, env=env)
    assert wrong.returncode == 1 and "format images" in _error_line(wrong)
    assert (workspace / "data.dvc").read_text() == before
    done = objreg("data", "import", str(shelf), "--role", "background", "--split", "train",
                  cwd=workspace, env=env)
    assert done.returncode == 0, done.stderr
    assert "imported 3 images (3 rows) as session 'shelf'" in done.stdout
    manifest = pd.read_csv(workspace / "data" / "manifest.csv")
    imported = manifest[manifest["session"] == "shelf"]
    assert len(imported) == 3 and (imported["role"] == "background").all()
    assert (workspace / "data.dvc").read_text() != before
