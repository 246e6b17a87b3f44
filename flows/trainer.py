"""Training on a trainer: the cell ingests, labels and commits its views; a trainer trains, judges
and registers (stages 5-8 of ``learn-object``).

A cell hands its registrations over when ``workspace.trainer`` names a trainer. After the data
commit, which pushes the new version to the DVC remote that every machine reaches, the cell's
``learn-object`` run starts the trainer's deployment ``train-registration/train-<name>`` (put on a
work pool by ``objreg deploy --trainer <name>``) and waits for it:

- the trainer's run checks out that data version in its own workspace (pulled from the remote),
  fetches the champion from the MLflow registry, trains, judges and registers with the *cell's*
  settings (its ``params.yaml`` travels with the request; the trainer's own file says only where
  the trainer's workspace, registry and remote are), and logs its summary to its MLflow run;
- the cell reads that summary back from MLflow when the run completes, and restores its previous
  data version when the run fails before registering, as a failed local training does.

The budget still counts from the operator's trigger: the trainer's clock starts from the cell's
stages, and the time from the cell's hand-over to the trainer's start is stage ``handoff``.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from flows.cells import held_slot
from flows.learn_request import LearnError, find_champion
from flows.registration import LOCK_WAIT_S, StageClock, maybe_export, resume_point, train_judge_register
from flows.reports import LearnSummary, publish_detections
from ml.config import Params
from ml.dataset.versioning import DataRepo, DataRepoError
from ml.learn.lock import describe_place, registration_lock
from ml.workspace import Workspace
from tasks.versioning import checkout_data, recover_data

TRAIN_REGISTRATION = "train-registration"
SUMMARY_ARTIFACT = "learn/summary.json"  # in the trainer's MLflow run: what the cell reads back
_WAITING = ("SCHEDULED", "PENDING")  # a run no worker has started yet
_ENDED = ("COMPLETED", "FAILED", "CRASHED", "CANCELLED")
RUN_GRACE_S = 300.0  # what a trainer run may take past the registration's budget (a slow first look)


def training_slot_name(model: str) -> str:
    """The Prefect global concurrency limit a trainer run holds while it trains ``model``: two
    trainers given the same request train it once, the second finding the first's version."""
    return f"objreg-train-{model}"


def deployment_name(trainer: str) -> str:
    """The deployment a cell with ``workspace.trainer: <trainer>`` starts."""
    return f"{TRAIN_REGISTRATION}/train-{trainer}"


def trainer_params(own: Params, cell: dict[str, Any]) -> Params:
    """The settings a trainer trains a cell's request with: the cell's (``cell``: its params as
    JSON), but for the trainer's own workspace section (registry address, DVC remote, paths),
    which keeps the cell's name so that versions and runs are tagged with it."""
    workspace = {**own.workspace.model_dump(), "cell": cell["workspace"]["cell"], "trainer": ""}
    return Params.model_validate({**cell, "workspace": workspace})


@flow(name=TRAIN_REGISTRATION, flow_run_name="train-{label}", log_prints=True)
def train_registration(
    workspace: str,
    label: str,
    session: str,
    data_version: str,
    cell_params: dict[str, Any],
    triggered_at: float,
    cell_stages: dict[str, float],
    resume: bool = False,
) -> LearnSummary:
    """Stages 5-8 of a cell's registration, on this trainer.

    Args:
        workspace: the trainer's workspace root (the deployment binds it).
        label / session: the new class and its capture session, as the cell stored them.
        data_version: the cell's data version with the new views (on the shared DVC remote).
        cell_params: the cell's ``Params`` as JSON (see :func:`trainer_params`).
        triggered_at: epoch seconds when the operator asked; the budget counts from there.
        cell_stages: the cell's stage seconds so far (``queued`` among them is not budgeted).
        resume: continue this session's interrupted training from its last checkpoint here.
    Returns:
        The registration's stages 5-8 summary (also logged as ``learn/summary.json`` to its run).
    """
    ws = Workspace(Path(workspace))
    params = trainer_params(ws.load_params(), cell_params)
    clock = _handed_over_clock(triggered_at, cell_stages)
    print(f"trainer: registration of {label!r} from cell {params.workspace.cell or '-'}, data "
          f"{data_version[:8]}, {clock.elapsed:.1f} s after the trigger")

    def say_place(place: int) -> None:
        get_run_logger().warning(f"this trainer is busy with another registration: {describe_place(place)}")

    uri = ws.mlflow_tracking_uri(params)
    with registration_lock(ws.state_dir / "learn.lock", LOCK_WAIT_S, label, say_place) as waited, \
            held_slot(training_slot_name(params.detector_model), LOCK_WAIT_S) as waited_for_trainers:
        waited += waited_for_trainers
        clock.started += waited  # the budget counts from when the trainer may start
        clock.stages["queued"] = round(clock.stages.get("queued", 0.0) + waited, 2)
        done = registered_in_run(uri, params.detector_model, session, data_version)
        if done is not None:  # the same request twice (a cell's retry): one trains, once
            print(f"session {session} on data {data_version[:8]} is already registered as "
                  f"{params.detector_model} v{done}: not training it again")
            return _summary_of_version(uri, params.detector_model, done)
        info = _train_here(ws, params, clock, label, session, data_version, resume)
    publish_detections({"label": label, **info})  # the sheet is on this machine; the cell publishes the rest
    return info


def _handed_over_clock(triggered_at: float, cell_stages: dict[str, float]) -> StageClock:
    """A clock from the trigger whose stages are the cell's plus ``handoff``: the time between
    the cell's last stage and this run's start (flow-run scheduling, the worker's poll, the
    process start). Assumes the two machines' clocks agree (NTP)."""
    queued = cell_stages.get("queued", 0.0)
    clock = StageClock(triggered_at, queued)
    lead = clock.stages.get("startup", 0.0)  # trigger to now, the queue aside
    spent = sum(v for k, v in cell_stages.items() if k != "queued")
    clock.stages = {**cell_stages, "handoff": round(max(0.0, lead - spent), 2)}
    return clock


def _train_here(ws: Workspace, params: Params, clock: StageClock, label: str, session: str,
                data_version: str, resume: bool) -> dict[str, Any]:
    recover_data(ws, params.workspace)
    repo = DataRepo(ws, params.workspace)
    try:
        repo.require_untouched()
    except DataRepoError as err:
        raise LearnError(f"{err}; nothing was trained") from None
    with clock("pull"):
        try:
            checkout_data(ws, params.workspace, data_version)
        except DataRepoError as err:
            raise LearnError(f"data version {data_version[:8]} could not be fetched ({err}); "
                             "nothing was trained") from None
    champion_path, champion = find_champion(ws, params)
    work = ws.runs_dir / f"learn-{session}"
    resume_from = resume_point(work / "train") if resume else None
    info = train_judge_register(ws, params, clock, repo, label, session, data_version, champion_path,
                                champion, work, resume_from)
    with clock("export"):
        info["export"] = maybe_export(ws, params, info["registered"], data_version)
    info.update(champion=champion, stages_s=dict(clock.stages))
    _log_summary(ws, params, info)
    return info


def _log_summary(ws: Workspace, params: Params, info: dict[str, Any]) -> None:
    from ml.tracking import connect

    client = connect(ws.mlflow_tracking_uri(params))
    client.log_text(info["run_id"], json.dumps(info, default=str), SUMMARY_ARTIFACT)


# ------------------------------------------------------------------------------ the cell's side
def hand_over(params: Params, tracking_uri: str, clock: StageClock, label: str, session: str,
              data_version: str, resume: bool) -> dict[str, Any]:
    """Start the trainer's run for this registration, wait for it, and return its summary (with
    ``trainer``: name, flow run). ``clock`` gets the trainer's stages.

    Raises:
        LearnError: no worker started the run within ``workspace.trainer_pickup_s``, or the run
            did not complete (its message said); :func:`registered_in_run` tells whether it
            registered before it failed.
    """
    from prefect.deployments import run_deployment
    from prefect.exceptions import ObjectNotFound

    trainer = params.workspace.trainer
    name = deployment_name(trainer)
    print(f"[{clock.elapsed:5.1f} s] handing over to trainer {trainer} ({name}) ...")
    try:
        run = run_deployment(name, timeout=0, parameters={
            "label": label, "session": session, "data_version": data_version,
            "cell_params": params.model_dump(mode="json"), "triggered_at": time.time() - clock.elapsed,
            "cell_stages": dict(clock.stages), "resume": resume})
    except ObjectNotFound:
        raise LearnError(f"no trainer {trainer} on the Prefect server: run `objreg deploy --trainer "
                         f"{trainer}` in the trainer's workspace") from None
    # past its budget and a grace, a run is taken for lost (its machine died: Prefect keeps it
    # Running) and cancelled, so that it cannot register behind the cell's back later
    run_s = max(0.0, params.learn.time_budget_s - clock.elapsed) + RUN_GRACE_S
    state = _wait_for(run.id, trainer, params.workspace.trainer_pickup_s, run_s)
    if state.type.value != "COMPLETED":
        raise LearnError(f"trainer {trainer}, run {run.name}, {state.name.lower()}: {_reason(state.message)}")
    # the version it registered (the first run's, when this one found the request trained)
    version = registered_in_run(tracking_uri, params.detector_model, session, data_version)
    if version is None:
        raise LearnError(f"trainer {trainer}, run {run.name}, completed but registered no version")
    info = _summary_of_version(tracking_uri, params.detector_model, version)
    clock.stages.update(info.get("stages_s", {}))
    print(f"[{clock.elapsed:5.1f} s] trainer {trainer} registered "
          f"{info['registered']['model']} v{info['registered']['version']}")
    return {**info, "trainer": {"name": trainer, "flow_run": run.name, "flow_run_id": str(run.id)}}


def _reason(message: str | None) -> str:
    """A failed run's state message without Prefect's preamble and the exception's class name."""
    text = " ".join((message or "no reason given").split())
    text = text.removeprefix("Flow run encountered an exception: ")
    head, sep, rest = text.partition(": ")
    return (rest if sep and head.isidentifier() and head.endswith("Error") else text)[:400]


def _wait_for(flow_run_id, trainer: str, pickup_s: float, run_s: float):
    """The run's final state. LearnError when no worker starts it within ``pickup_s``, or when it
    runs ``run_s`` past its start; the run is then cancelled, so that a worker started later (or
    a trainer that was only slow) does not train or register it behind the cell's back."""
    from prefect.client.orchestration import get_client
    from prefect.states import Cancelled

    created = time.monotonic()
    started = None
    with get_client(sync_client=True) as client:
        while True:
            state = client.read_flow_run(flow_run_id).state
            if state.type.value in _ENDED:
                return state
            now = time.monotonic()
            if state.type.value not in _WAITING:
                started = started or now
            problem = None
            if started is None and now - created > pickup_s:
                problem = (f"no worker of trainer {trainer} started the run within {pickup_s:g} s "
                           f"(workspace.trainer_pickup_s): is `prefect worker start --pool <pool> "
                           f"--work-queue {trainer}` running?")
            elif started is not None and now - started > run_s:
                problem = (f"trainer {trainer}'s run was still running {run_s:.0f} s after it started "
                           "(learn.time_budget_s and a grace): taken for lost and cancelled")
            if problem:
                client.set_flow_run_state(flow_run_id, Cancelled(message=problem), force=True)
                raise LearnError(problem)
            time.sleep(0.5)


def _run_summary(client, run_id: str) -> dict[str, Any]:
    """The summary a trainer logged to MLflow run ``run_id``."""
    with tempfile.TemporaryDirectory() as tmp:
        return json.loads(Path(client.download_artifacts(run_id, SUMMARY_ARTIFACT, tmp)).read_text())


def _summary_of_version(tracking_uri: str, model: str, version: str) -> dict[str, Any]:
    """The summary that the trainer run which registered ``model`` ``version`` logged."""
    from ml.tracking import connect, get_version

    client = connect(tracking_uri)
    return _run_summary(client, get_version(client, model, version).run_id)


def registered_in_run(tracking_uri: str, model: str, session: str, data_version: str) -> str | None:
    """The version a trainer registered for this session and data version, if any (a run that
    failed after registering: the cell must then keep its data)."""
    from ml.tracking import connect, list_versions

    for version in list_versions(connect(tracking_uri), model):
        if version.tags.get("session") == session and version.tags.get("data_version") == data_version:
            return version.version
    return None
