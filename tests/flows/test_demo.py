"""``objreg demo`` as a user runs it from a checkout: a workspace of its own, the checkout untouched."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import yaml

from tests.flows.app.test_cli import _error_line, objreg
from tests.flows.learning import LEARN, OPEN_GATES
from tests.flows.tiny import TINY_PARAMS

TINY_DEMO = {**TINY_PARAMS, **LEARN, **OPEN_GATES,
             "demo": {"base_time_budget_s": 3.0, "scenes_per_class": 1},
             "sim": {**TINY_PARAMS["sim"], "views_per_side": 6}}


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True,
                          check=True).stdout


def _checkout(root: Path) -> Path:
    """A source checkout as a user clones it: a git repository whose params.yaml is committed."""
    root.mkdir()
    (root / "params.yaml").write_text(yaml.safe_dump(TINY_DEMO))
    (root / ".gitignore").write_text("/.objreg/\n")  # as this repository's
    _git(root, "init", "-q")
    _git(root, "add", "params.yaml", ".gitignore")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "source")
    return root


@pytest.mark.slow
def test_demo_builds_its_own_workspace_and_leaves_the_checkout_alone(tmp_path, prefect_api_url):
    checkout = _checkout(tmp_path / "checkout")
    before = _git(checkout, "status", "--porcelain"), _git(checkout, "log", "--format=%H")
    done = objreg("demo", cwd=checkout, env={"PREFECT_API_URL": prefect_api_url})
    assert done.returncode == 0, done.stderr
    demo = checkout / ".objreg" / "demo"
    assert f"demo workspace: {demo}" in done.stdout
    assert "new simulated scenes: mAP50" in done.stdout
    status, log = _git(checkout, "status", "--porcelain"), _git(checkout, "log", "--format=%H")
    assert (status, log) == before
    assert not (checkout / "data.dvc").exists() and not (checkout / "mlflow.db").exists()
    # the demo's data history is its own: the seed, then the new object
    history = _git(demo, "log", "--format=%s")
    assert "data: learn pear" in history and "data: seed" in history
    assert yaml.safe_load((demo / "params.yaml").read_text())["demo"]["scenes_per_class"] == 1


def test_demo_refuses_a_folder_it_did_not_make(tmp_path):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    done = objreg("demo", str(other), cwd=tmp_path)
    assert done.returncode != 0
    assert "not made by objreg demo" in _error_line(done)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
