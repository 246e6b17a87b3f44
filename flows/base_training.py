"""The ``base-training`` flow: train the detector on the current data version and register it.

Steps: read the data version -> open an MLflow run (tagged with data version + git revision,
the manifest logged as its dataset) -> train under ``train.time_budget_s`` -> evaluate on the
base test split -> register a new ``objreg-detector`` version -> ``champion`` if the gates pass,
else ``challenger`` -> a markdown summary artifact. Run by ``objreg train-base`` and, on the
cron schedule from params, by the ``base-retrain`` deployment (``objreg serve``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow

from flows.cells import follow_champion_data, model_slot
from flows.reports import BaseTrainingSummary, base_training_line, publish_base_training
from ml.config import Params, with_overrides
from ml.dataset.versioning import DataRepo
from ml.gates import base_description, base_gate
from ml.openset.rejection import rule_facts
from ml.workspace import Workspace
from tasks.evaluation import evaluate_checkpoint, fit_unknown_rule, publish_test_detections
from tasks.labeling import register_labeler, train_labeler
from tasks.learn import prime_learning
from tasks.registry import register_model
from tasks.tracking import tracked_run
from tasks.training import train_base_detector
from tasks.versioning import recover_data

SLOT_WAIT_S = 3 * 3600.0  # a shared model's base training waits for the others' this long


def _rebuild_labeler(ws: Workspace, params, uri: str, manifest, version: str, checkpoint: Path,
                     registered: dict[str, str]) -> dict[str, Any] | None:
    """Train and register the learned labeler from the new champion when ``label.rebuild_labeler``
    asks for it and the registered labeler was built on other data (paper Sect. 5)."""
    mode = params.label.rebuild_labeler
    if mode == "never" or (mode == "auto" and params.label.labeler != "learned"):
        return None
    from ml.tracking import connect, get_version

    name = params.registry.labeler_model_name
    try:
        if get_version(connect(uri), name, "champion").tags.get("data_version") == version:
            return None  # already built on this data
    except Exception:  # noqa: BLE001 - none registered yet: build the first
        pass
    with tracked_run(ws, params, params.registry.experiment_base,
                     f"labeler-{version[:8]}", {"objreg.flow": "base-training", "kind": "labeler"},
                     manifest, version) as run_id:
        budget = with_overrides(params, {"train": {"time_budget_s": params.label.labeler_time_budget_s}})
        trained = train_labeler(checkpoint, manifest, ws.data_dir, budget.train,
                                ws.runs_dir / "labeler", params.label, uri, run_id,
                                {"data_version": version, "base_version": registered["version"]})
        reg = register_labeler(uri, run_id, Path(trained["checkpoint"]), name,
                               {"data_version": version, "base_version": registered["version"]})
    return {**trained, **reg}


def _base_params(ws: Workspace, time_budget_s: float | None, min_map50: float | None) -> Params:
    params = ws.load_params()
    if time_budget_s is not None:
        params = with_overrides(params, {"train": {"time_budget_s": float(time_budget_s)}})
    if min_map50 is not None:
        params = with_overrides(params, {"registry": {"base_min_map50": float(min_map50)}})
    return params


def _train_evaluate_register(ws: Workspace, params: Params, run_id: str, classes: list[str],
                             manifest, version: str, resume: bool) -> dict[str, Any]:
    """Inside the MLflow run: train, fit the unknown rule, evaluate, gate, register."""
    uri = ws.mlflow_tracking_uri(params)
    out_dir = ws.runs_dir / "base-training"  # --resume continues what was left here
    training = train_base_detector(classes, manifest, ws.data_dir, params.model, params.train,
                                   out_dir, uri, run_id, {"data_version": version, "run_id": run_id},
                                   resume=resume, loss=params.loss)
    checkpoint = Path(training["checkpoint"])
    rejection = fit_unknown_rule(checkpoint, manifest, ws.data_dir, params.evaluate, params.train)
    evaluation = evaluate_checkpoint(checkpoint, manifest, ws.data_dir, params.evaluate, uri, run_id,
                                     split="test", artifact_key="base-training-evaluation")
    publish_test_detections(checkpoint, manifest, ws.data_dir, params.evaluate,
                            out_dir / "detections.jpg", uri, run_id)
    gate = base_gate(evaluation["summary"], params.registry)
    registered = register_model(
        uri, run_id, params.detector_model, checkpoint,
        {"data_version": version, "kind": "base", "classes": ",".join(classes), "gate": gate.describe()},
        promote=gate.passed, description=base_description(evaluation["summary"], gate, version))
    return {"training": training, "evaluation": evaluation, "gate": gate, "registered": registered,
            "unknown_rejection": rejection}


def _train_register_prime(ws: Workspace, params: Params, resume: bool, started: float) -> BaseTrainingSummary:
    """On the current data (a shared model's: its champion's): train, evaluate, register; a new
    champion also gets the caches a registration reuses, and the labeller rebuilt."""
    recover_data(ws, params.workspace)
    repo = DataRepo(ws, params.workspace)
    repo.require_untouched()  # never train on (and register a model of) edited data
    follow_champion_data(ws, params, repo)
    version, classes = repo.current_version() or "", repo.classes().names
    if not classes:
        raise ValueError("the dataset has no classes yet (run `objreg init` or `objreg data import`)")
    manifest = repo.manifest()
    uri = ws.mlflow_tracking_uri(params)
    with tracked_run(ws, params, params.registry.experiment_base,
                     f"base-{version[:8]}", {"objreg.flow": "base-training"}, manifest, version) as run_id:
        done = _train_evaluate_register(ws, params, run_id, classes, manifest, version, resume)
    gate, registered, checkpoint = done["gate"], done["registered"], Path(done["training"]["checkpoint"])
    labeler = None
    if gate.passed:  # the new champion: prepare what each registration on top of it reuses
        prime_learning(ws, manifest, classes, params.learn, params.evaluate, checkpoint, registered,
                       params.train.seed, params.train.hflip)
        labeler = _rebuild_labeler(ws, params, uri, manifest, version, checkpoint, registered)
    return BaseTrainingSummary(
        data_version=version, run_id=run_id, classes=classes, training=done["training"],
        evaluation=done["evaluation"], gate=gate.describe(), registered=registered,
        seconds=round(time.perf_counter() - started, 1), labeler=labeler,
        unknown_rejection=rule_facts(done["unknown_rejection"]))


@flow(name="base-training", flow_run_name="base-training", log_prints=True)
def base_training(
    workspace: str, time_budget_s: float | None = None, resume: bool = False,
    min_map50: float | None = None,
) -> BaseTrainingSummary:
    """Train, evaluate, register and (if the gates pass) promote a base detector.

    Args:
        workspace: the workspace root.
        time_budget_s: overrides ``train.time_budget_s`` for this run.
        resume: continue the last interrupted base training from its checkpoint.
        min_map50: overrides the gate ``registry.base_min_map50`` for this run (the demo's
            short training).
    Returns:
        A JSON-able summary (:class:`flows.reports.BaseTrainingSummary`).
    """
    started = time.perf_counter()
    ws = Workspace(Path(workspace))
    params = _base_params(ws, time_budget_s, min_map50)
    with model_slot(params, SLOT_WAIT_S):  # cells sharing the model: one training at a time
        info = _train_register_prime(ws, params, resume, started)
    publish_base_training(info)
    print(base_training_line(info))
    return info
