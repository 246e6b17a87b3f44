"""The trainer's side of a hand-over without servers: the settings it trains with, its clock, and
the one line a failed trainer run becomes (the whole hand-over runs in tests/flows/ops/test_services.py)."""

from __future__ import annotations

import time

import pytest

from flows.cells import CellsError, require_prefect_server
from flows.trainer import _handed_over_clock, _reason, deployment_name, trainer_params
from ml.config import Params, with_overrides


def test_a_trainer_trains_with_the_cells_settings_in_its_own_workspace():
    cell = with_overrides(Params(), {"learn": {"time_budget_s": 33.0, "new_share": 0.4},
                                     "registry": {"model_per_cell": True},
                                     "workspace": {"cell": "g", "trainer": "t1",
                                                   "mlflow_artifacts": "cell-art"}})
    own = with_overrides(Params(), {"workspace": {"mlflow_tracking_uri": "http://trainer:5000",
                                                  "dvc_remote": "/mnt/plant-remote"}})
    params = trainer_params(own, cell.model_dump(mode="json"))
    assert params.learn == cell.learn and params.registry == cell.registry
    assert params.detector_model == "objreg-detector-g"  # registers into the cell's model, tagged g
    assert params.workspace.mlflow_tracking_uri == "http://trainer:5000"
    assert params.workspace.dvc_remote == "/mnt/plant-remote"
    assert params.workspace.mlflow_artifacts == own.workspace.mlflow_artifacts
    assert params.workspace.trainer == ""  # it trains here: no second hand-over
    assert deployment_name("t1") == "train-registration/train-t1"


def test_the_trainers_clock_starts_at_the_trigger_and_names_the_hand_over():
    cell_stages = {"startup": 3.0, "queued": 5.0, "check": 1.0, "ingest": 2.0, "merge": 1.0}
    # triggered 20 s ago, of which 5 s queued and 7 s in the cell's stages: 8 s of hand-over
    clock = _handed_over_clock(time.time() - 20.0, cell_stages)
    assert {k: clock.stages[k] for k in cell_stages} == cell_stages
    assert abs(clock.stages["handoff"] - 8.0) < 0.5
    assert abs(clock.elapsed - 15.0) < 0.5  # the queue does not count against the budget


def test_a_failed_trainer_runs_message_loses_prefects_preamble():
    message = ("Flow run encountered an exception: LearnError: data version b955d656 could not be "
               "fetched (no remote); nothing was trained")
    assert _reason(message) == "data version b955d656 could not be fetched (no remote); nothing was trained"
    assert _reason("Flow run was cancelled: no trainer worker took it") == (
        "Flow run was cancelled: no trainer worker took it")
    assert _reason(None) == "no reason given"


def test_a_cell_training_on_a_trainer_needs_a_dvc_remote_both_reach(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")  # a server is set: the remote is next
    cell = with_overrides(Params(), {"workspace": {"trainer": "t1", "dvc_remote": ""}})
    with pytest.raises(CellsError, match=r"^training on trainer 't1' needs a DVC remote that both reach "
                                         r"\(workspace.dvc_remote\)$"):
        require_prefect_server(cell)
    require_prefect_server(with_overrides(cell, {"workspace": {"dvc_remote": "/mnt/plant-remote"}}))


def test_deploy_refuses_a_trainer_name_that_is_not_one():
    import typer

    from flows.app.cli import _trainer_name

    assert _trainer_name("t1") == "t1"
    with pytest.raises(typer.BadParameter, match="'no such': a trainer's name is letters, digits, - and _"):
        _trainer_name("no such")
