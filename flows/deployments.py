"""``objreg serve``: the workspace's Prefect deployments, served from this process.

``base-retrain`` runs the base-training flow on the cron schedule from ``serve`` params (and on
demand from the Prefect UI or ``prefect deployment run 'base-training/base-retrain'``).
``learn-object`` registers a new object from the UI's parameter form or
``prefect deployment run 'learn-object/learn-object' --param label=kiwi --param captures=DIR``;
its concurrency limit of 1 queues a second registration until the first is done (the flow's
workspace lock does the same for CLI runs, so the two ways can be mixed).
Schedules need a real Prefect server: start one with ``prefect server start`` and point
``PREFECT_API_URL`` at it before ``objreg serve``.
"""

from __future__ import annotations

from prefect import serve
from prefect.deployments.runner import RunnerDeployment
from prefect.schedules import Cron

from flows.base_training import base_training
from flows.learn_object import learn_object
from ml.config import Params
from ml.workspace import Workspace

BASE_RETRAIN = "base-retrain"
LEARN_OBJECT = "learn-object"


def build_deployments(ws: Workspace, params: Params) -> list[RunnerDeployment]:
    """The deployments ``objreg serve`` offers, bound to this workspace."""
    retrain = base_training.to_deployment(
        name=BASE_RETRAIN,
        schedules=[Cron(params.serve.base_retrain_cron, timezone=params.serve.timezone)],
        parameters={"workspace": str(ws.root)},
        description="Retrain the base detector on the current data version.",
        tags=["objreg"],
        concurrency_limit=1,
    )
    learn = learn_object.to_deployment(
        name=LEARN_OBJECT,
        parameters={"workspace": str(ws.root)},
        description="Learn a new object from its capture folder(s) and register the model.",
        tags=["objreg"],
        concurrency_limit=1,
    )
    return [retrain, learn]


def serve_workspace(ws: Workspace, params: Params) -> None:
    """Register the deployments and execute their runs until interrupted."""
    serve(*build_deployments(ws, params), query_seconds=params.serve.poll_s)
