"""The stages of a registration that the ``learn-object`` flow (:mod:`flows.learn_object`) and
the trainer's ``train-registration`` flow (:mod:`flows.trainer`) share: the stage clock and when
it started, stages 5-8 (train, judge, register, export) and resuming an interrupted training.
Neither flow is imported here, so each can import this module.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import pandas as pd

from ml.config import Params
from ml.dataset.versioning import DataRepo
from ml.gates import learn_description
from ml.learn import judging_seconds, registration_gate_images, sheet_images, training_seconds
from ml.learn.budget import (
    MachineShare,
    body_seconds_per_image,
    judge_seconds_per_image,
    load_between,
    machine_probe_s,
    save_registration_judge_speed,
    saved_probe_s,
)
from ml.learn.cached_features import caches_body_maps
from ml.learn.repair import REPAIR_MIN_TRAIN_S, plan_repair, second_pass_seconds
from ml.learn.scene_views import scene_scale_views
from ml.openset.rejection import report_unknowns
from ml.tracking import CHAMPION
from ml.workspace import Workspace
from tasks.evaluation import save_detections
from tasks.learn import (
    judge_candidate,
    prime_next_registration,
    remember_predictions,
    train_candidate,
    update_replay_memory,
)
from tasks.registry import register_model
from tasks.tracking import log_learning_curve, tracked_run

log = logging.getLogger(__name__)

LOCK_WAIT_S = 3600.0  # a queued registration waits this long for the one before it


class StageClock:
    """Seconds per stage, from the flow's start, or from ``triggered_at`` (epoch seconds) when
    the caller says when the operator asked: the time before the flow began is stage
    ``startup`` and counts against the budget, but for ``queued_s`` of it, spent waiting for
    another registration (stage ``queued``)."""

    def __init__(self, triggered_at: float | None = None, queued_s: float = 0.0) -> None:
        self.started = time.perf_counter()
        self.stages: dict[str, float] = {}
        if queued_s > 0:
            self.stages["queued"] = round(queued_s, 2)
        lead = max(0.0, time.time() - triggered_at - queued_s) if triggered_at else 0.0
        if lead:
            self.started -= lead
            self.stages["startup"] = round(lead, 2)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        print(f"[{self.elapsed:5.1f} s] {name} ...")
        try:
            yield
        finally:
            self.stages[name] = round(self.stages.get(name, 0.0) + time.perf_counter() - t0, 2)
            print(f"[{self.elapsed:5.1f} s] {name} done in {time.perf_counter() - t0:.1f} s")

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.started


def due_at(scheduled_start: float, states: list[tuple[float, str]]) -> float:
    """When a deployment run was due (epoch seconds): its scheduled start, or, when it waited
    for a concurrency slot (states ``(timestamp, name)``, any order), the moment it got one."""
    due = scheduled_start
    for (_, name), (next_at, _) in pairwise(sorted(states)):
        if name == "AwaitingConcurrencySlot":
            due = max(due, next_at)
    return due


def deployment_triggered_at() -> float | None:
    """In a deployment's flow run: when it was due (see :func:`due_at`), so that its budget
    covers the runner's polling and the process start, as ``objreg learn``'s covers the
    command's. None in any other run, or when the API does not say."""
    from prefect.client.orchestration import get_client
    from prefect.context import FlowRunContext

    context = FlowRunContext.get()
    run = context.flow_run if context else None
    if run is None or run.deployment_id is None or run.expected_start_time is None:
        return None
    try:
        with get_client(sync_client=True) as client:
            states = client.read_flow_run_states(run.id)
    except Exception:  # noqa: BLE001 - the budget then counts from the flow's start
        log.warning("could not read the flow run's states; its budget counts from the flow start")
        return None
    return due_at(run.expected_start_time.timestamp(),
                  [(s.timestamp.timestamp(), s.name) for s in states if s.timestamp])


def resume_point(train_dir: Path) -> Path | None:
    """``train_dir`` when an interrupted training left its state there, else None (said)."""
    if (train_dir / "last.state.pt").is_file() and (train_dir / "last.pt").is_file():
        print(f"resuming the interrupted training from {train_dir / 'last.pt'}")
        return train_dir
    print(f"nothing to resume in {train_dir}: training starts again from the champion")
    return None


def train_judge_register(ws: Workspace, params: Params, clock: StageClock, repo: DataRepo,
                         label: str, session: str, version: str, champion_path: Path,
                         champion: dict[str, str], work: Path,
                         resume_from: Path | None = None) -> dict[str, Any]:
    """Stages 5-7 in one MLflow run (with a second, aimed pass of training and judging when
    the first judgement calls for it and the budget allows: :mod:`ml.learn.repair`), then the
    registered version's leftovers (its gate detections kept for the next registration, the
    detections sheet)."""
    manifest, classes = repo.manifest(), repo.classes().names
    uri = ws.mlflow_tracking_uri(params)
    with tracked_run(ws, params, params.registry.experiment_learn,
                     f"learn-{label}", {"objreg.flow": "learn-object", "objreg.label": label,
                                        "objreg.session": session}, manifest, version) as run_id:
        run = _Run(ws, params, clock, manifest, classes, label, version, uri, run_id)
        first = _train(run, champion_path, champion, work, resume_from)
        judging = MachineShare()
        with clock("judge"):
            verdict = _judge(run, first.training, first, champion_path, champion)
        save_registration_judge_speed(ws.state_dir, clock.stages["judge"], len(first.images),
                                      (verdict.feature_cache or {}).get("computed", 0), first.probe_s,
                                      slowdown=judging.slowdown())
        passes = [pass_record(1, first.training, verdict)]
        training, verdict = _second_pass(run, first, verdict, champion_path, champion, work, passes)
        _log_judgement(uri, run_id, verdict, clock, params)
        registered = _register_candidate(run, session, Path(training["checkpoint"]), verdict)
    registered_at = round(clock.elapsed, 1)
    with clock("after"):
        sheet, primed = _after_registration(run, registered, verdict, first.images, training, work)
    training = {k: v for k, v in training.items() if k != "curve"}  # drawn, not summarised
    summary = verdict.summary()
    return {"run_id": run_id, "classes": classes, "training": training,
            **first.budget, "gate_images": len(first.images),
            "gate_scene_views": first.scene_views, **summary,
            "passes": passes, "verdict": {"certainty": summary["certainty"]},
            "registered": registered, "registered_at_s": registered_at,
            "time_budget_s": params.learn.time_budget_s, "detections_sheet": sheet,
            "primed_next": primed,
            "score_threshold": params.evaluate.score_threshold}


@dataclass(frozen=True)
class _Run:
    """What stages 5-7 of one registration share."""

    ws: Workspace
    params: Params
    clock: StageClock
    manifest: pd.DataFrame
    classes: list[str]
    label: str
    version: str  # the data version trained on
    uri: str
    run_id: str


@dataclass(frozen=True)
class _FirstPass:
    """Stage 5's outcome: what the first pass trained, on what it is judged, the budget's split."""

    training: dict[str, Any]
    images: list[str]  # the gate images
    gate_manifest: pd.DataFrame  # the run's manifest and the rows of the zoomed held-out views
    scene_views: int  # zoomed held-out views among the gate images (ml.learn.scene_views)
    replay_images: list[str]
    budget: dict[str, float]  # train_budget_s, repair_budget_s, judge_estimate_s, load_factor
    probe_s: float  # the lowest ml.learn.budget.machine_probe_s: the split's, the training's re-probes
    load: float  # how much slower than when the judging speeds were measured (that probe's)


def _train(run: _Run, champion_path: Path, champion: dict[str, str], work: Path,
           resume_from: Path | None) -> _FirstPass:
    """Stage 5 (and the replay memory before it): the first pass, trained for the seconds the
    budget leaves but ``learn.repair_share`` of them (kept for a second pass; a resumed
    training takes them all)."""
    ws, params, clock = run.ws, run.params, run.clock
    with clock("replay"):
        old = [c for c in run.classes if c != run.label]
        memory = update_replay_memory(ws, run.manifest, old, params.learn, champion_path,
                                      champion["version"], params.train.seed)
    replay_images = sorted({img for imgs in memory.values() for img in imgs})
    images = registration_gate_images(run.manifest, run.classes, params.learn.old_eval_max_images,
                                      params.learn.unknown_eval_max_images)
    zoomed = scene_scale_views(run.manifest, images, [run.label], old, ws.data_dir, work / "scene-views") \
        if params.learn.gate_scene_views else run.manifest.iloc[0:0]
    gate_manifest = pd.concat([run.manifest, zoomed], ignore_index=True)
    scene_views = list(zoomed["image"].drop_duplicates())
    images = [*images, *scene_views]
    probe_s, saved_s = machine_probe_s(), saved_probe_s(ws.state_dir)
    load = load_between(probe_s, saved_s)
    speeds = _speeds(run, gate_manifest, images, load)
    train_s = training_seconds(params.learn.time_budget_s, clock.elapsed, len(images),
                               reserve_s=params.learn.reserve_s, **speeds)
    train_s = min(train_s, params.learn.max_train_s or train_s)
    judge_s = judging_seconds(len(images), speeds["seconds_per_image"])  # a second judgement's
    kept = 0.0 if resume_from is not None else second_pass_seconds(train_s, judge_s, params.learn)
    judge_estimate_s = judging_seconds(len(images), **speeds)
    budget = {"train_budget_s": round(train_s - kept, 1), "repair_budget_s": round(kept, 1),
              "judge_estimate_s": round(judge_estimate_s, 2), "load_factor": round(load, 2)}
    # what the machine gives is measured while training (torch's threads busy, as in judging):
    # the CPU others take while this process only imports or waits would over-count them
    with clock("train"):
        training = train_candidate(champion_path, run.manifest, ws.data_dir, run.classes, params,
                                   train_s - kept, replay_images, work / "train", run.uri, run.run_id,
                                   _checkpoint_facts(run), resume_from, ws.feature_cache_dir,
                                   judge_s=judge_estimate_s / load, reserve_s=params.learn.reserve_s,
                                   assumed_slowdown=load, probe_s=probe_s, saved_probe_s=saved_s)
    # the hook's readings start at the split's and only fall
    probe_s, load = training.get("probe_s") or probe_s, training.get("load") or load
    return _FirstPass(training, images, gate_manifest, len(scene_views), replay_images, budget,
                      probe_s, load)


def _speeds(run: _Run, gate_manifest: pd.DataFrame, images: list[str], load: float) -> dict[str, float]:
    """The measured judging speeds :func:`ml.learn.budget.training_seconds` counts with, on a
    machine ``load`` times slower than when they were measured (:func:`ml.learn.budget.load_factor`)."""
    return {"seconds_per_image": load * judge_seconds_per_image(run.ws.state_dir),
            "uncached_images": _uncached(run, gate_manifest, images),
            "body_s_per_image": load * body_seconds_per_image(run.ws.state_dir)}


def _checkpoint_facts(run: _Run) -> dict[str, str]:
    return {"data_version": run.version, "run_id": run.run_id, "label": run.label}


def _judge(run: _Run, training: dict[str, Any], first: _FirstPass, champion_path: Path,
           champion: dict[str, str]):
    return judge_candidate(run.ws, Path(training["checkpoint"]), champion_path, champion,
                           first.gate_manifest, first.images, run.params.evaluate,
                           run.params.registry, training["added"], run.params.learn)


def _second_pass(run: _Run, first: _FirstPass, verdict, champion_path: Path,
                 champion: dict[str, str], work: Path, passes: list[dict[str, Any]]):
    """``(training, verdict)`` of the candidate to register: the first pass's, or, when its
    judgement calls for a repair (:func:`ml.learn.repair.plan_repair`) and the budget leaves
    :data:`~ml.learn.repair.REPAIR_MIN_TRAIN_S` after a second judgement, the second pass's
    (unless the first passed the gate and the second does not). ``passes`` gets its record."""
    params, clock = run.params, run.clock
    plan = plan_repair(verdict.table, verdict.confusions, verdict.gate.passed, params.registry,
                       params.learn) if params.learn.repair_share > 0 else None
    if plan is None:
        return first.training, verdict
    quiet_judge_s = judging_seconds(len(first.images), judge_seconds_per_image(run.ws.state_dir))
    load = max(first.load, first.training.get("slowdown") or 1.0)  # as the first training saw it
    judge_s = load * quiet_judge_s
    left = min(params.learn.time_budget_s - clock.elapsed - judge_s - params.learn.reserve_s,
               first.budget["repair_budget_s"] - judge_s)
    if left < REPAIR_MIN_TRAIN_S:
        passes[-1]["repair"] = f"not tried: {max(left, 0):.1f} s left for it ({plan.describe()})"
        return first.training, verdict
    print(f"second pass for {left:.1f} s: {plan.describe()}")
    with clock("repair"):
        second = train_candidate(champion_path, run.manifest, run.ws.data_dir, run.classes, params,
                                 left, first.replay_images, work / "repair", run.uri, run.run_id,
                                 _checkpoint_facts(run), feature_cache_dir=run.ws.feature_cache_dir,
                                 repair=plan, first_pass=Path(first.training["checkpoint"]),
                                 judge_s=quiet_judge_s, reserve_s=params.learn.reserve_s,
                                 assumed_slowdown=load)  # no re-probing: ``load`` may be the share's
    with clock("judge"):
        repaired = _judge(run, second, first, champion_path, champion)
    passes.append(pass_record(2, second, repaired, plan.describe()))
    if verdict.gate.passed and not repaired.gate.passed:
        passes[-1]["kept"] = False
        return first.training, verdict
    passes[0]["kept"] = False
    return second, repaired


def pass_record(number: int, training: dict[str, Any], verdict, aim: str = "") -> dict[str, Any]:
    """One pass in the summary: what it trained and what the judge found."""
    new = verdict.table[verdict.table["status"] == "new"]
    old = verdict.table[(verdict.table["status"] == "old") & verdict.table["drop"].notna()]
    worst = old.loc[old["drop"].idxmax()] if len(old) else None
    return {"pass": number, "aim": aim, "steps": training["steps"], "train_s": training["seconds"],
            "gate": verdict.gate.describe(), "promoted": verdict.gate.passed,
            "certainty": verdict.gate.certainty,
            "new_ap50": float(new["candidate_ap50"].min()) if len(new) else None,
            "worst_old_drop": float(worst["drop"]) if worst is not None else None,
            "worst_old_class": str(worst["class"]) if worst is not None else None,
            "judge_s": round(verdict.seconds, 2), "kept": True}


def _uncached(run: _Run, gate_manifest: pd.DataFrame, images: list[str]) -> int:
    """Gate images whose body maps the judge will have to compute: the new object's held-out
    views and their zoomed copies (none cached yet), when the judge uses cached maps at all."""
    if not caches_body_maps(run.params.learn):
        return 0
    new = set(gate_manifest.loc[gate_manifest["class_name"] == run.label, "image"])
    return sum(image in new for image in images)


def _register_candidate(run: _Run, session: str, checkpoint: Path, verdict) -> dict[str, str]:
    """Stage 7: the candidate as a new version, champion when the gates passed."""
    with run.clock("register"):
        tags = {"data_version": run.version, "kind": "learn", "label": run.label, "session": session,
                "classes": ",".join(run.classes), "gate": verdict.gate.describe(),
                "seconds_to_register": f"{run.clock.elapsed:.1f}"}
        return register_model(run.uri, run.run_id, run.params.detector_model,
                              checkpoint, tags, promote=verdict.gate.passed,
                              description=learn_description(verdict.table, verdict.gate, run.version),
                              unknown_rejection=verdict.unknown_rejection)


def _after_registration(run: _Run, registered: dict[str, str], verdict, images: list[str],
                        training: dict[str, Any], work: Path) -> tuple[dict[str, Any], dict | None]:
    """Off the budget's clock: the version's gate detections kept for the next registration
    and, when it is the champion now, the next registration primed (the new class's replay
    memory, the body maps it replays); the kept pass's learning curve and the detections sheet
    of its held-out views and gate images (``{"path", "images"}``) drawn into the run. Returns
    the sheet and what priming did (None when not promoted, or when it failed)."""
    log_learning_curve(run.uri, run.run_id, training.get("curve") or {})
    added = training["added"]
    kept = set(run.manifest["image"])  # not the zoomed views: no later gate shows them
    remember_predictions(run.ws, registered["model"], registered["version"], run.classes,
                         {i: p for i, p in verdict.candidate_predictions.items() if i in kept})
    primed = None
    if registered["alias"] == CHAMPION:
        primed = prime_next_registration(run.ws, run.manifest, run.classes, run.params.learn,
                                         Path(training["checkpoint"]), registered["version"],
                                         run.params.train.seed, run.params.train.hflip)
    shown = sheet_images(run.manifest, images, added)
    predictions = [report_unknowns(verdict.candidate_predictions[i], verdict.unknown_rejection)
                   for i in shown]
    sheet = save_detections([run.ws.data_dir / i for i in shown], predictions, run.classes,
                            work / "detections.jpg", run.params.evaluate.score_threshold,
                            run.uri, run.run_id)
    return {"path": str(sheet), "images": len(shown)}, primed


def _log_judgement(uri: str, run_id: str, verdict, clock: StageClock, params: Params) -> None:
    """Metrics named like every learn run's (comparable side by side in the MLflow UI)."""
    from ml.tracking import connect, log_metrics, log_params

    client = connect(uri)
    metrics = {f"gate/{k}": float(v) for k, v in verdict.candidate.summary.items()
               if isinstance(v, (int, float)) and v == v}  # NaN: not measured (AP50:95)
    if verdict.unknown_fp is not None:
        metrics.update(dict(zip(("gate/unknown_fp_s80_champion", "gate/unknown_fp_s80_candidate",
                                 "gate/unknown_objects"), map(float, verdict.unknown_fp), strict=True)))
    if verdict.unknown_rejection is not None:
        metrics["unknown_rejection/threshold"] = verdict.unknown_rejection["threshold"]
    for row in verdict.table.to_dict("records"):
        metrics[f"gate/ap50/{row['class']}"] = float(row["candidate_ap50"])
        if row["drop"] is not None and row["drop"] == row["drop"]:
            metrics[f"gate/drop/{row['class']}"] = float(row["drop"])
    metrics.update({f"time/{k}_s": float(v) for k, v in clock.stages.items()})
    log_metrics(client, run_id, metrics)
    client.log_table(run_id, data=verdict.table, artifact_file="eval/forgetting.json")
    log_params(client, run_id, {"learn": params.learn.model_dump(), "label": params.label.labeler,
                                "loss": params.loss.model_dump()})


def maybe_export(ws: Workspace, params: Params, registered: dict[str, str], version: str) -> dict | None:
    """Stage 8: the FPGA bundle of a newly promoted model, when ``export.enabled``."""
    if not params.export.enabled or registered["alias"] != "champion":
        return None
    from flows.export import default_out_dir
    from tasks.export import export_fpga_bundle

    repo = DataRepo(ws, params.workspace)
    out = default_out_dir(ws, registered["model"], registered["version"])
    return export_fpga_bundle(ws.mlflow_tracking_uri(params), registered["model"], registered["version"],
                              out, params.export, repo.manifest(), ws.data_dir, version)
