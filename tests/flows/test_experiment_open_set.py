"""The open-set experiment flow on a tiny workspace: one parent run, a child per loss, figures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ml.tracking import connect
from tests.flows.tiny import TINY_PARAMS


@pytest.mark.slow
def test_the_flow_compares_the_losses_in_one_parent_run(workspace, tmp_path):
    from flows.experiment_open_set import experiment_open_set

    figures = tmp_path / "figures"
    result = experiment_open_set(
        str(workspace), data="sim", time_budget_s=2.0, min_size=64, max_size=96, image_width=128,
        image_height=96, figures_dir=str(figures), train_instances=2, test_instances=1)
    assert [r["loss"] for r in result["rows"]] == ["standard", "objectosphere", "intraspread_objectosphere"]
    assert all(r["n_unknown_gt"] == 31 for r in result["rows"])  # kiwi 13 + ficus 18, never trained
    assert all({k: v["n_unknown_gt"] for k, v in r["by_set"].items()} == {"kiwi": 13, "ficus": 18}
               for r in result["rows"])
    client = connect(f"sqlite:///{workspace / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("open-set")
    runs = client.search_runs([experiment.experiment_id])
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == result["parent_run_id"]]
    assert sorted(r.data.tags["loss"] for r in children) == sorted(r["loss"] for r in result["rows"])
    for child in children:
        assert "test/wi_r80" in child.data.metrics and "test_rejected/unknown_fp_s80" in child.data.metrics
        assert "tsne.png" in [a.path for a in client.list_artifacts(child.info.run_id)]
        assert "eval/detections.jpg" in [a.path for a in client.list_artifacts(child.info.run_id, "eval")]
    losses = ("intraspread_objectosphere", "objectosphere", "standard")
    assert sorted(p.name for p in figures.iterdir()) == sorted(
        ["comparison_sim.md", *(f"tsne_sim_{k}.png" for k in losses),
         *(f"detections_sim_{k}.jpg" for k in losses)])
    table = (figures / "comparison_sim.md").read_text()
    assert "goal" in table and "| standard | kiwi | 13 |" in table


def test_the_command_refuses_an_unknown_dataset(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    done = subprocess.run([sys.executable, "-m", "flows.app.cli", "experiment", "open-set", "--data", "coco"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert done.returncode != 0
    assert "sim, eth80 or both" in done.stderr and "Traceback" not in done.stderr


def test_background_photos_without_the_photos_is_one_clear_error(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    done = subprocess.run([sys.executable, "-m", "flows.app.cli", "experiment", "open-set", "--data", "eth80",
                           "--background-photos", "5", "--real-unknowns", str(tmp_path / "none")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert "no test/ folder" in done.stderr
    (tmp_path / "fruit" / "test").mkdir(parents=True)
    done = subprocess.run([sys.executable, "-m", "flows.app.cli", "experiment", "open-set", "--data", "eth80",
                           "--background-photos", "5", "--real-unknowns", str(tmp_path / "fruit")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert done.returncode != 0 and "no train/ folder" in done.stderr


def test_both_datasets_without_eth80_is_refused_before_the_sim_run(tmp_path):
    """The ETH-80 folder is checked with the others, up front: not after the sim's comparison."""
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    done = subprocess.run([sys.executable, "-m", "flows.app.cli", "experiment", "open-set", "--data", "both",
                           "--eth80", str(tmp_path / "nowhere")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'nowhere'}: ETH-80 folder not found (give --eth80)"]
    assert "Flow run" not in done.stdout + done.stderr and not (tmp_path / "mlflow.db").exists()
