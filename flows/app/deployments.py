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

from typing import Any, get_args

from prefect import deploy, serve
from prefect.deployments.runner import EntrypointType, RunnerDeployment
from prefect.schedules import Cron
from prefect.utilities.callables import ParameterSchema

from flows.app.runtime import environment as runtime_environment
from flows.app.runtime import require_lasting_prefect_server
from flows.base_training import base_training
from flows.learn_object import learn_object
from ml.config import LearnParams, Params
from ml.workspace import Workspace

BASE_RETRAIN = "base-retrain"
LEARN_OBJECT = "learn-object"


def build_deployments(ws: Workspace, params: Params, **placement: Any) -> list[RunnerDeployment]:
    """The deployments ``objreg serve`` offers, bound to this workspace. ``placement``: what
    :func:`deploy_to_pool` adds (work pool and queue, the flow runs' environment)."""
    name_suffix = f"-{params.workspace.cell}" if params.workspace.cell else ""
    retrain = base_training.to_deployment(
        name=BASE_RETRAIN + name_suffix,
        schedules=[Cron(params.serve.base_retrain_cron, timezone=params.serve.timezone)],
        parameters={"workspace": str(ws.root)},
        description="Retrain the base detector on the current data version.",
        tags=["objreg"],
        concurrency_limit=1,
        **placement,
    )
    learn = learn_object.to_deployment(
        name=LEARN_OBJECT + name_suffix,
        parameters={"workspace": str(ws.root)},
        description="Learn a new object from its capture folder(s) and register the model.",
        tags=["objreg"],
        concurrency_limit=1,
        **placement,
    )
    # Prefect builds the form from the flow's signature; there is no public way to shape it
    learn._parameter_openapi_schema = operator_form(learn._parameter_openapi_schema, params)
    return [retrain, learn]


# Parameters an operator never types: the deployment binds the workspace, a deployment run's
# budget counts from when it was due (its own queue is Prefect's), and the camera is the cell's
# terminal's business.
FORM_HIDDEN = ("workspace", "triggered_at", "queued_s", "camera")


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


def deploy_to_pool(ws: Workspace, params: Params, pool: str, queue: str | None = None) -> list[str]:
    """Put this workspace's deployments on process work pool ``pool`` (created when missing), in
    work queue ``queue`` (default: the cell's name, else the pool's default queue), so that
    ``prefect worker start --pool <pool> --work-queue <queue>`` on the cell runs them. The flow
    runs get the workspace's environment; the code is found by module path, so any machine with
    objreg installed can be the worker. Returns the deployments' full names.

    Raises:
        RuntimeError: no Prefect server is configured (deployments need one that lasts).
    """
    require_lasting_prefect_server("deploying to a work pool")
    _ensure_process_pool(pool)
    queue = queue or params.workspace.cell or None
    environment = {k: v for k, v in runtime_environment(ws, params).items() if k != "PREFECT_API_URL"}
    deployments = build_deployments(ws, params, work_pool_name=pool, work_queue_name=queue,
                                    job_variables={"env": environment},
                                    entrypoint_type=EntrypointType.MODULE_PATH)
    deploy(*deployments, work_pool_name=pool, build=False, push=False, print_next_steps_message=False,
           ignore_warnings=True)
    return [f"{d.flow_name}/{d.name}" for d in deployments]


def deploy_trainer(ws: Workspace, params: Params, name: str, pool: str, queue: str | None = None) -> str:
    """Make this workspace trainer ``name``: put ``train-registration/train-<name>`` on process work
    pool ``pool`` (created when missing), in work queue ``queue`` (default: ``name``). Cells with
    ``workspace.trainer: <name>`` then hand their training to the workers of that queue. Returns
    the deployment's full name.

    Raises:
        RuntimeError: no Prefect server is configured.
    """
    from flows.trainer import train_registration

    require_lasting_prefect_server("deploying a trainer")
    _ensure_process_pool(pool)
    environment = {k: v for k, v in runtime_environment(ws, params).items() if k != "PREFECT_API_URL"}
    # no concurrency limit: a second cell's run starts and waits in the trainer's registration
    # queue (saying its place), rather than looking to its cell like a trainer nobody runs
    trainer = train_registration.to_deployment(
        name=f"train-{name}", parameters={"workspace": str(ws.root)}, tags=["objreg", "trainer"],
        description=f"Train, judge and register cells' new objects on trainer {name}.",
        work_pool_name=pool, work_queue_name=queue or name, job_variables={"env": environment},
        entrypoint_type=EntrypointType.MODULE_PATH)
    deploy(trainer, work_pool_name=pool, build=False, push=False, print_next_steps_message=False,
           ignore_warnings=True)
    return f"{trainer.flow_name}/{trainer.name}"


def _ensure_process_pool(pool: str) -> None:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.exceptions import ObjectAlreadyExists, ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            found = client.read_work_pool(pool)
        except ObjectNotFound:
            try:
                client.create_work_pool(WorkPoolCreate(name=pool, type="process"))
            except ObjectAlreadyExists:  # another cell made it meanwhile
                pass
            return
    if found.type != "process":
        raise RuntimeError(f"work pool {pool!r} is of type {found.type!r}; objreg deploys to process "
                           "pools (docs/cells.md shows Docker and Kubernetes job variables)")


def serve_workspace(ws: Workspace, params: Params) -> None:
    """Register the deployments and execute their runs until interrupted."""
    serve(*build_deployments(ws, params), query_seconds=params.serve.poll_s)
