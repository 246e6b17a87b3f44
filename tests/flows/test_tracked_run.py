"""tasks.tracking.tracked_run: the MLflow run a flow opens ends FINISHED, or FAILED on error."""

from __future__ import annotations

import pytest

from ml.tracking import connect
from ml.workspace import Workspace
from tasks.tracking import tracked_run


def test_a_run_ends_finished_or_failed_with_its_block(workspace, prefect_api):
    ws = Workspace(workspace)
    params = ws.load_params()
    uri = ws.mlflow_tracking_uri(params)
    args = (ws, params, "tracked-run-test")
    with tracked_run(*args, "ok", {"objreg.flow": "test"}) as good:
        pass
    with pytest.raises(RuntimeError, match="boom"), tracked_run(*args, "bad", {}) as bad:
        raise RuntimeError("boom")
    client = connect(uri)
    assert client.get_run(good).info.status == "FINISHED"
    assert client.get_run(bad).info.status == "FAILED"
    assert client.get_run(good).data.tags["objreg.flow"] == "test"


def test_opening_and_closing_are_retried_tasks_the_context_is_not():
    from prefect import Task

    from tasks.tracking import end_run, start_run

    assert isinstance(start_run, Task) and isinstance(end_run, Task) and end_run.retries == 2
    assert not isinstance(tracked_run, Task)
