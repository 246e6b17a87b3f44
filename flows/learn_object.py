"""The ``learn-object`` flow: one run per new object, from its captures to a registered model.

Stages (paper Sect. 2, 3.2, 5), each timed:

1. **check** the request (label, captures, champion, budget) before anything changes;
2. **ingest** the captures: validate every file, quarantine the bad ones with a reason;
3. **label** them with the labeler from params (flagged views are left out, or reviewed);
4. **merge**: the labelled views (some held out for evaluation) as one new data version;
5. **train** the champion grown by the new class, on the new views + a replay of the old
   classes, for whatever the registration's budget leaves;
6. **judge** candidate against champion on the same gate images (new-class AP50, per-class
   forgetting) and apply the gates;
7. **register** a new model version: ``champion`` if the gates pass, else ``challenger``;
8. **export** for the FPGA when ``export.enabled`` (after a promotion).

With ``workspace.trainer`` set, stages 5-8 run on that trainer (:mod:`flows.trainer`): the cell
hands over the data version it committed and waits.

One registration holds the workspace at a time (a file lock, so CLI runs and deployment runs
queue alike); the second learns on top of the first. A failure after the data commit restores
the previous data version; the champion alias only moves in stage 7.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from flows.cells import follow_champion_data, model_slot
from flows.learn_request import (
    SUMMARY_FILE,
    LearnError,
    capture_folders,
    check_disk,
    check_label,
    find_champion,
    request_params,
    session_id,
)
from flows.registration import (
    LOCK_WAIT_S,
    StageClock,
    deployment_triggered_at,
    maybe_export,
    resume_point,
    train_judge_register,
)
from flows.reports import LearnSummary, learn_line, publish_learning
from ml.config import Params
from ml.dataset.fsutil import atomic_write_text
from ml.dataset.versioning import DataRepo, DataRepoError
from ml.faults import failpoint
from ml.learn.advice import advice_line
from ml.learn.lock import describe_place, registration_lock
from ml.learn.merge import quarantine_flagged, session_change
from ml.workspace import Workspace
from tasks.labeling import label_images, publish_contact_sheet, resolve_mixed_views
from tasks.versioning import checkout_data, commit_data, recover_data


@flow(name="learn-object", flow_run_name="learn-{label}", log_prints=True)
def learn_object(
    *,
    workspace: str,
    label: str,
    captures: str | None = None,
    captures_back: str | None = None,
    time_budget_s: float | None = None,
    update: bool = False,
    review: bool = False,
    camera: str | None = None,
    replay: str | None = None,
    freeze: str | None = None,
    export: bool | None = None,
    resume: bool = False,
    triggered_at: float | None = None,
    queued_s: float = 0.0,
) -> LearnSummary:
    """Learn the object ``label`` from its capture session and register the model.

    Args:
        workspace: the workspace root.
        label: the new object's class name (``update``: an existing class gets more views).
        captures: folder of the front-side views (or None with ``camera``).
        captures_back: folder of the views after the flip.
        time_budget_s: the whole registration's wall-clock budget (default ``learn.time_budget_s``).
        review: pause for the operator to accept flagged labels (Prefect UI), else leave them out.
        camera: an OpenCV device index ("0") or video path to capture from instead of a folder.
        replay / freeze / export: override ``learn.replay``, ``learn.freeze``, ``export.enabled``.
        resume: when this session's registration was interrupted while training, continue from
            its last checkpoint (else the training starts again from the champion).
        triggered_at: epoch seconds when the operator asked (``objreg learn`` passes its process
            start): the budget then covers trigger to registered model, not just the flow. A
            deployment run passes nothing and counts from when it was due.
        queued_s: seconds of that lead the request waited for another registration before this
            flow began (the warm worker's queue): stage ``queued``, not counted in the budget.
    Returns:
        A JSON-able summary (:class:`flows.reports.LearnSummary`), also written as summary.json.
    """
    clock = StageClock(triggered_at if triggered_at is not None else deployment_triggered_at(),
                       queued_s)
    ws = Workspace(Path(workspace))
    with clock("check"):
        params, repo, front, back, label = _check(ws, label, captures, captures_back, time_budget_s,
                                                  update, camera, replay, freeze, export)

    def say_place(place: int) -> None:  # on the terminal and on the run's page in the UI
        get_run_logger().warning(f"another registration is running in this workspace: "
                                 f"{describe_place(place)}")

    with registration_lock(ws.state_dir / "learn.lock", LOCK_WAIT_S, label, say_place) as waited, \
            model_slot(params, LOCK_WAIT_S) as waited_for_cells:
        waited += waited_for_cells
        clock.started += waited  # the budget counts from when this registration may start
        clock.stages["queued"] = round(clock.stages.get("queued", 0.0) + waited, 2)
        info = _register(ws, params, clock, repo, label, front, back, update, review, resume)
    publish_learning(info, detections="trainer" not in info)  # a trainer published its sheet
    print(learn_line(info))
    return info


def _check(ws: Workspace, label: str, captures: str | None, captures_back: str | None,
           time_budget_s: float | None, update: bool, camera: str | None, replay: str | None,
           freeze: str | None, export: bool | None):
    """Stage 1: ``(params, repo, front, back, label as stored)``, or the request's first problem
    as a :class:`LearnError` before anything changes."""
    params = request_params(ws, time_budget_s, replay, freeze, export)
    repo = DataRepo(ws, params.workspace)
    front, back = capture_folders(ws, params, label, captures, captures_back, camera)
    label, _ = check_label(ws, params, label, front, back, update, repo)
    check_disk(ws, params, [p for p in (front, back) if p], find_champion(ws, params)[0])
    return params, repo, front, back, label


def _register(ws: Workspace, params: Params, clock: StageClock, repo: DataRepo, label: str,
              front: Path, back: Path | None, update: bool, review: bool,
              resume: bool) -> dict[str, Any]:
    """Stages 2-8 under the registration lock."""
    recover_data(ws, params.workspace)
    try:
        repo.require_untouched()
    except DataRepoError as err:
        raise LearnError(f"{err}; nothing was changed") from None
    follow_champion_data(ws, params, repo)  # a shared model's cell: on what the champion knows
    label, resuming = check_label(ws, params, label, front, back, update, repo)  # again: after the queue
    champion_path, champion = find_champion(ws, params)
    session = session_id(label, [p for p in (front, back) if p is not None])
    work = ws.runs_dir / f"learn-{session}"
    prior = repo.current_version() or ""
    info: dict[str, Any] = {"label": label, "session": session, "champion": champion,
                            "data_version_before": prior, "resumed": resuming}
    if not resuming:
        info.update(_add_views(ws, params, clock, repo, label, session, front, back, work, review,
                               champion_path))
    else:
        print(f"session {session} is already in the data: continuing its registration")
        info["data_version"] = prior
    version = info["data_version"]
    try:
        if params.workspace.trainer:  # stages 5-8 on the trainer, export included
            info.update(_on_trainer(ws, params, clock, label, session, version, resume and resuming))
        else:
            resume_from = resume_point(work / "train") if resume and resuming else None
            info.update(train_judge_register(ws, params, clock, repo, label, session, version,
                                             champion_path, champion, work, resume_from))
    except RegisteredElsewhere:
        raise
    except BaseException:
        if not resuming and version != prior and prior:
            print(f"registration failed: restoring data version {prior[:8]}")
            checkout_data(ws, params.workspace, prior)
        raise
    info["verdict"] = {**info.get("verdict", {}),
                       "advice": advice_line(info, params.ingest.min_images,
                                             params.registry.new_class_min_ap50)}
    if info["verdict"]["advice"]:  # beside the version's description in the MLflow UI
        _tag_version(ws, params, info["registered"], ADVICE_TAG, info["verdict"]["advice"])
    if not params.workspace.trainer:
        with clock("export"):  # after registration: a failure here leaves data and model as they are
            info["export"] = maybe_export(ws, params, info["registered"], version)
    info.update(stages_s=dict(clock.stages), seconds=round(clock.elapsed, 1))
    work.mkdir(parents=True, exist_ok=True)
    atomic_write_text(work / SUMMARY_FILE, json.dumps(info, indent=1, default=str))
    shutil.rmtree(ws.staging_dir / session, ignore_errors=True)  # the views are in data/ now
    return info


ADVICE_TAG = "objreg.advice"  # a held-back version's one line for the operator


def _tag_version(ws: Workspace, params: Params, registered: dict[str, str], key: str, value: str) -> None:
    from ml.tracking import connect

    connect(ws.mlflow_tracking_uri(params)).set_model_version_tag(
        registered["model"], registered["version"], key, value)


def _on_trainer(ws: Workspace, params: Params, clock: StageClock, label: str, session: str,
                version: str, resume: bool) -> dict[str, Any]:
    """Stages 5-8 on ``workspace.trainer`` (:mod:`flows.trainer`). A run that failed after it
    registered raises :class:`RegisteredElsewhere`: the data then stays as the version knows it."""
    from flows.trainer import hand_over, registered_in_run

    uri = ws.mlflow_tracking_uri(params)
    try:
        return hand_over(params, uri, clock, label, session, version, resume)
    except Exception as err:
        try:
            registered = registered_in_run(uri, params.detector_model, session, version)
        except Exception:  # noqa: BLE001 - the registry is down too: the trainer could not register
            registered = None
        if registered is None:
            raise err from None
        raise RegisteredElsewhere(f"{err} (after registering {params.detector_model} v{registered}; "
                                  f"the data keeps version {version[:8]})") from None


class RegisteredElsewhere(LearnError):
    """The trainer registered the candidate, then failed."""


def _add_views(ws: Workspace, params: Params, clock: StageClock, repo: DataRepo, label: str,
               session: str, front: Path, back: Path | None, work: Path, review: bool,
               champion_path: Path | None) -> dict[str, Any]:
    """Stages 2-4: ingest, label and commit the views as a new data version; ``{"ingest",
    "views", "data_version"}``."""
    results, ingest = _ingest_and_label(ws, params, clock, front, back, session, work, review,
                                        champion_path)
    with clock("merge"):
        change, counts = session_change(results, label, session, ingest["labeler"],
                                        params.learn.holdout_fraction, Path(ingest["staging"]),
                                        new_class=label not in repo.classes().names)
        version = commit_data(ws, params.workspace, f"learn {label} ({session})", change)
    return {"ingest": ingest, "views": counts, "data_version": version}


def _ingest_and_label(ws: Workspace, params: Params, clock: StageClock, front: Path,
                      back: Path | None, session: str, work: Path, review: bool,
                      champion_path: Path | None):
    """Stages 2-3: the accepted, labelled views (capture order; a mixed view resolved by the
    champion) and a JSON-able summary."""
    from tasks.ingest import ingest_captures_task

    _set_aside(ws.staging_dir / session)  # left by an earlier, interrupted attempt
    _set_aside(ws.quarantine_dir / session)
    with clock("ingest"):
        ingested = ingest_captures_task(ws, front, back, params.ingest, session)
    with clock("label"):
        images = ingested.images
        checkpoint = None
        if params.label.labeler == "learned":  # the registry's champion labeler, or the param's
            from flows.label import learned_checkpoint

            checkpoint = Path(learned_checkpoint(params.label, ws))
        results = label_images(images, ingested.empty_image, params.label, checkpoint=checkpoint)
        results, mixed = resolve_mixed_views(results, champion_path, params.label)
        if mixed:
            print(f"{mixed} views show more than the new object: the champion named the known "
                  "ones, the rest boxed as the new object")
        failpoint("label")
        results, flagged = _keep_labelled(results, review)
        if flagged:
            quarantine_flagged(flagged, ws.quarantine_dir / session)
        if len(results) < params.ingest.min_images:
            raise LearnError(
                f"only {len(results)} of {len(images)} views got a trusted box, ingest.min_images "
                f"{params.ingest.min_images} needed: the labeler finds no clear single object in "
                f"the others (see {ws.quarantine_dir / session})")
        sheet = publish_contact_sheet(results + flagged, work / "contact_sheet.jpg",
                                      title=session, artifact_key="learn-labels")
    summary = {"accepted": ingested.n_accepted, "quarantined": ingested.n_quarantined + len(flagged),
               "labelled": len(results), "flagged": len(flagged), "mixed": mixed,
               "labeler": params.label.labeler,
               "quarantine": [*ingested.quarantined[["file", "reason"]].to_dict("records"),
                              *({"file": r.image.name, "reason": f"label: {r.flags_text}"}
                                for r in flagged)],
               "staging": str(ingested.staging), "contact_sheet": str(sheet)}
    return results, summary


def _set_aside(path: Path) -> None:
    """Rename a leftover folder to ``<name>.<time>`` (never deleted: it may hold captures)."""
    if path.exists():
        path.rename(path.with_name(f"{path.name}.{time.strftime('%Y%m%dT%H%M%S')}"))


def _keep_labelled(results, review: bool):
    """``(kept, flagged)``: unflagged results plus the flagged ones the operator accepts in the
    Prefect UI (``review``); by default flagged views are left out of training."""
    from ml.labeling import split_flagged

    accepted, flagged = split_flagged(results)
    if review and flagged:
        from flows.label import review_flagged

        taken = review_flagged(flagged)
        accepted += taken
        flagged = [r for r in flagged if r not in taken]
    order = {r.image: i for i, r in enumerate(results)}
    return sorted(accepted, key=lambda r: order[r.image]), flagged
