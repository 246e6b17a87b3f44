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

from typing import get_args

from prefect import serve
from prefect.deployments.runner import RunnerDeployment
from prefect.schedules import Cron
from prefect.utilities.callables import ParameterSchema

from flows.base_training import base_training
from flows.learn_object import learn_object
from ml.config import LearnParams, Params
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
    # Prefect builds the form from the flow's signature; there is no public way to shape it
    learn._parameter_openapi_schema = operator_form(learn._parameter_openapi_schema, params)
    return [retrain, learn]


# Parameters an operator never types: the deployment binds the workspace, a deployment run's
# budget counts from when it was due, and the camera is the cell's terminal's business.
FORM_HIDDEN = ("workspace", "triggered_at", "camera")


def operator_form(schema: ParameterSchema, params: Params) -> ParameterSchema:
    """The learn-object form as an operator needs it: label and captures folder first and
    required, every optional knob with its real default shown as a value (no "None" type to
    switch away from), and nothing an operator should not type (:data:`FORM_HIDDEN`)."""
    learn = params.learn
    fields = {
        "label": {"type": "string", "description": "The new object's name, as the detector will "
                  "call it (letters, digits, - and _)."},
        "captures": {"type": "string", "description": "Folder of the views of the first side "
                     "(on the machine this deployment runs on)."},
        "captures_back": {"type": "string", "default": "", "description": "Folder of the views "
                          "after the flip (empty: none)."},
        "time_budget_s": {"type": "number", "default": learn.time_budget_s, "exclusiveMinimum": 0,
                          "description": "Seconds for the whole registration."},
        "update": {"type": "boolean", "default": False,
                   "description": "Add these views to an existing class."},
        "review": {"type": "boolean", "default": False,
                   "description": "Pause for you to accept flagged labels here."},
        "replay": {"type": "string", "enum": list(get_args(LearnParams.model_fields["replay"].annotation)),
                   "default": learn.replay, "description": "Old data replayed against forgetting."},
        "freeze": {"type": "string", "enum": list(get_args(LearnParams.model_fields["freeze"].annotation)),
                   "default": learn.freeze, "description": "What stays frozen while training."},
        "export": {"type": "boolean", "default": params.export.enabled,
                   "description": "Export for the FPGA after a promotion."},
        "resume": {"type": "boolean", "default": False, "description": "Continue an interrupted "
                   "registration's training from its last checkpoint."},
    }
    properties = {}
    for key, value in schema.properties.items():
        if key in FORM_HIDDEN:
            continue
        kept = {k: v for k, v in value.items() if k in ("title", "position")}
        properties[key] = {**kept, **fields.get(key, value)}
    return schema.model_copy(update={"properties": properties, "required": ["label", "captures"]})


def serve_workspace(ws: Workspace, params: Params) -> None:
    """Register the deployments and execute their runs until interrupted."""
    serve(*build_deployments(ws, params), query_seconds=params.serve.poll_s)
