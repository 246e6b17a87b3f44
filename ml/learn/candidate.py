"""The candidate model of a registration: the champion grown by the classes it lacks, trained
for the seconds the registration's budget leaves."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ml.config import EvaluateParams, LearnParams, LossParams, Params, TrainParams
from ml.detector.checkpoint import load_checkpoint, read_sidecar
from ml.detector.feature_cache import FeatureSource, FeatureStore
from ml.detector.features import body_fingerprint
from ml.detector.model import Detector, add_class
from ml.engine.data import image_records
from ml.engine.presets import scene_zoom_out
from ml.engine.runner import TrainResult, scene_transforms, train_detector
from ml.learn.budget import BusyMachineReserve
from ml.learn.cached_features import feature_store, sha_of, training_source
from ml.learn.confusion import confused_repeats, listed_images, mistaken_for
from ml.learn.freeze import KeepFrozenInEval, KeepOldRows, batch_norms, freeze
from ml.learn.imprint import box_features, imprint_new_class
from ml.learn.merge import balance_repeats, training_manifest
from ml.learn.repair import REPAIR_LR_FACTOR, RepairPlan
from ml.learn.scene_scale import new_views_colour, scene_zoom_range
from ml.openset.heads import open_set_hooks
from ml.sampling import evenly_spaced
from ml.tracking import connect

IMPRINT_VIEWS = 16  # new views whose box features start the new class's rows (new_class_init)


def grow_to(champion: Detector, classes: Sequence[str], seed: int = 0) -> tuple[Detector, list[str]]:
    """``champion`` with a new head row group for every name in ``classes`` it does not know
    (in ``classes`` order), and the names added. Usually one: the new object; more when an
    earlier registration stored its data but its model was not promoted, so that class is
    learned again here from its stored views. ``champion`` is left unchanged.

    Raises:
        ValueError: the champion knows a class that ``classes`` does not (retired classes are
            not removed from a model: retrain the base model).
    """
    extra = [c for c in champion.classes if c not in classes]
    if extra:
        raise ValueError(f"the champion knows {', '.join(extra)}, which the dataset no longer has "
                         "active: run `objreg train-base`")
    model, added = champion, []
    for i, name in enumerate(c for c in classes if c not in champion.classes):
        model = add_class(model, name, seed=seed + i)
        added.append(name)
    return model, added


def train_candidate(
    champion_path: Path,
    manifest: pd.DataFrame,
    data_root: Path,
    classes: list[str],
    params: Params,
    train_s: float,
    replay_images: list[str],
    out_dir: Path,
    tracking_uri: str,
    run_id: str,
    checkpoint_extra: dict[str, Any],
    resume_from: Path | None = None,
    feature_cache_dir: Path | None = None,
    repair: RepairPlan | None = None,
    first_pass: Path | None = None,
    judge_s: float = 0.0,
    reserve_s: float = 0.0,
    assumed_slowdown: float = 1.0,
    probe_s: float = 0.0,
    saved_probe_s: float = 0.0,
) -> dict[str, Any]:
    """Grow the champion by the classes it lacks and train it on the merged data for
    ``train_s`` seconds (``resume_from``: continue the interrupted training whose ``out_dir``
    that was; ``feature_cache_dir``: where the frozen body's maps are cached, see
    ``learn.feature_cache``); returns the checkpoint and what the training did. ``train_s``
    counts from the call: the set-up (the champion loaded and grown, the data, the two looks
    before training) comes out of it, so that the stage ends within the registration's budget.

    ``repair`` with ``first_pass`` (that pass's checkpoint): the second pass of
    :mod:`ml.learn.repair`, from the first pass's weights (no new rows to set, no look at the
    champion), its replay aimed by the plan; the old rows kept are still the champion's.

    ``judge_s``: seconds the judge takes on a quiet machine, which the split of the budget
    counted ``assumed_slowdown`` times (from the machine probe ``probe_s`` against the judging
    speeds' ``saved_probe_s``), and ``reserve_s`` kept besides: should the machine turn out
    busier while training, the training ends earlier by the difference, and when probing again
    finds it less slow than counted, later (:class:`ml.learn.budget.BusyMachineReserve`).

    The result's ``curve`` holds the training's ``loss_history`` and ``evals``, for the learning
    curve the caller draws once it is off the clock (:func:`ml.engine.hooks.log_learning_curve`)."""
    entered = time.perf_counter()
    busy = BusyMachineReserve(judge_s, reserve_s, assumed_slowdown, probe_s, saved_probe_s) \
        if judge_s > 0 else None  # from here
    learn = params.learn
    champion = load_with_loss(champion_path, params.loss)
    model, added = grow_to(champion, classes, seed=params.model.init_seed)
    if first_pass is not None:
        added = [c for c in classes if c not in champion.classes]
        model = load_with_loss(first_pass, params.loss)
    frozen = freeze(model, learn.freeze)
    if learn.freeze_bn_stats:
        frozen += batch_norms(model)  # weights still learn; running statistics stay
    hooks = [KeepFrozenInEval(frozen)] if frozen else []
    if learn.keep_old_rows:  # background + the champion's classes
        hooks.append(KeepOldRows(model.roi_heads.box_predictor, len(champion.classes) + 1))
    hooks += open_set_hooks(model)
    frame = training_manifest(manifest, added, learn.replay, replay_images)
    n_new = frame.loc[frame["class_name"].isin(added), "image"].nunique()
    n_other = frame["image"].nunique() - n_new
    old = [c for c in classes if c not in added]
    store = feature_store(model, learn, feature_cache_dir)
    started = time.perf_counter()
    imprinted = imprint(model, frame, added, Path(data_root), learn.new_class_init == "contrast", store) \
        if learn.new_class_init != "random" and first_pass is None else None
    imprinted_at = time.perf_counter()
    if repair is None:
        mistaken, focus, extra = replay_focus(champion, frame, model.classes, added, old, Path(data_root),
                                              learn, params.evaluate, store)
    else:
        mistaken, focus = None, {name: repair.repeats for name in repair.focus if name in old}
        others = _groups(frame, model.classes, added)
        extra = listed_images(others, focus) - len(others)
    looked_at = time.perf_counter()
    share = repair.new_share if repair is not None else learn.new_share
    repeats = {name: balance_repeats(n_new, n_other + extra, share) for name in added} \
        if n_other else {}
    repeats = {**focus, **repeats}
    zoom = scene_zoom_range(frame, added, old)
    group_transforms = new_view_zoom(frame, added, Path(data_root), zoom, learn.scene_zoom_p)
    group_transforms |= new_object_scenes(frame, added, model.classes, Path(data_root), params.train,
                                          learn.scene_p)
    ready_at = time.perf_counter()
    train = learn_train_params(params.train, learn, max(1.0, train_s - (ready_at - entered)))
    if first_pass is not None:  # its own warm-up and cosine, from where the first pass ended
        train = train.model_copy(update={"lr": learn.lr * REPAIR_LR_FACTOR})
    hooks += [busy] if busy is not None else []
    result: TrainResult = train_detector(
        model, frame, data_root, train, out_dir=out_dir, new_classes=added,
        mlflow_client=connect(tracking_uri), run_id=run_id, checkpoint_extra=checkpoint_extra,
        repeat_groups=repeats, hooks=hooks, lr_factors={"backbone.": learn.backbone_lr_factor},
        log_params={}, resume_from=resume_from, group_transforms=group_transforms,
        features=training_source(store, frame, added, learn, params.train.hflip),
        # neither drawn into the run here, where they took 1.7 s of the training's seconds (and
        # the learning curve 1.7 s more in a cold process): the flow draws the curve and the
        # detections sheet of the gate images after registering
        sample_images=0, learning_curve=False,
    )
    if store is not None:
        store.trim()
    return {"checkpoint": str(result.checkpoint_path), "added": added, "steps": result.steps,
            "epochs": round(result.epochs, 2), "seconds": round(result.seconds, 1),
            "stop_reason": result.stop_reason, "images_per_s": round(result.images_per_s, 2),
            "train_images": int(frame["image"].nunique()), "new_images": int(n_new),
            "repeats": repeats, "final_losses": result.final_losses, "mistaken_for": mistaken,
            "scene_zoom": [round(z, 2) for z in zoom] if zoom and learn.scene_zoom_p else None,
            "pasted_into": sorted(g for g in group_transforms if g not in added),
            "resumed_from": str(resume_from) if resume_from else None, "imprinted": imprinted,
            "repair": repair.summary() if repair is not None else None,
            "before_training_s": {"imprint": round(imprinted_at - started, 2),
                                  "confusion": round(looked_at - imprinted_at, 2),
                                  "setup": round(ready_at - entered - (looked_at - started), 2)},
            "feature_cache": dict(store.stats) if store is not None else None,
            "slowdown": round(busy.slowdown, 2) if busy is not None else None,
            "load": round(busy.load, 2) if busy is not None else None,
            "probe_s": busy.probe_s if busy is not None and busy.probe_s > 0 else None,
            "busy_reserve_s": round(busy.end_reserve_s, 1) if busy is not None else None,
            "curve": {"loss_history": result.loss_history, "evals": result.evals}}


def imprint(model: Detector, frame: pd.DataFrame, added: list[str], data_root: Path,
            contrast: bool = False, store: FeatureStore | None = None) -> dict[str, dict]:
    """Each added class's rows imprinted from :data:`IMPRINT_VIEWS` of its training views
    (:mod:`ml.learn.imprint`), with ``contrast`` against the old objects' boxes in as many
    replayed pictures; class -> what was set, or why nothing was (the rows then stay random).
    With a ``store``, the body maps of both come from it, and the new views' stay there for
    the confusion look (:func:`replay_focus`), which then runs only the champion's FPN and heads
    on the views the two share (0.4-1 s a registration)."""
    records = image_records(frame, model.classes, other_known="unknown")
    olds = [r for r in records if r.group not in added and len(r.boxes)]
    maps = _stored_maps(store, frame, data_root)
    negatives = None
    if contrast and olds:
        negatives = box_features(model, evenly_spaced(olds, IMPRINT_VIEWS), data_root, maps=maps)
    done: dict[str, dict] = {}
    for name in added:
        views = evenly_spaced([r for r in records if r.group == name and len(r.boxes)], IMPRINT_VIEWS)
        if not views:
            done[name] = {"skipped": "no labelled box in its training views"}
            continue
        done[name] = imprint_new_class(model, name, box_features(model, views, data_root, maps=maps),
                                       negatives=negatives)
    return done


def _groups(frame: pd.DataFrame, classes: Sequence[str], added: Sequence[str]) -> list[str]:
    """The groups of the pictures that are not the new views (one per picture), as
    :func:`replay_focus` counts them."""
    records = image_records(frame, classes, other_known="unknown")
    return [r.group for r in records if r.group not in added]


def _stored_maps(store: FeatureStore | None, frame: pd.DataFrame, data_root: Path):
    """A record -> its body maps from ``store`` (computed and kept on a miss), or None."""
    if store is None:
        return None
    sha = sha_of(frame)
    return lambda record: store.get(sha[record.image], data_root / record.image)


def replay_focus(champion: Detector, frame: pd.DataFrame, classes: list[str], added: list[str],
                 old: list[str], data_root: Path, learn: LearnParams, evaluate: EvaluateParams,
                 store: FeatureStore | None = None) -> tuple[dict[str, float] | None, dict[str, int], int]:
    """``(mistaken_for, repeat groups, extra images listed)``: the old classes the champion
    detects on the new object's training views (:mod:`ml.learn.confusion`) and, with
    ``learn.confused_replay_repeats`` > 1, their replayed images repeated; ``(None, {}, 0)``
    when off (or nothing is old). ``store``: body maps of the champion's body (the grown
    model's, still frozen as the champion had it), reused where imprinting left them."""
    if learn.confused_replay_repeats <= 1 or not old:
        return None, {}, 0
    records = image_records(frame, classes, other_known="unknown")
    views = evenly_spaced([r for r in records if r.group in added], learn.confusion_views)
    source = None
    if store is not None and body_fingerprint(champion) == store.fingerprint:
        source = FeatureSource(store, sha_of(frame))
    mistaken = mistaken_for(champion, views, data_root, evaluate.score_threshold, evaluate.batch_size,
                            features=source)
    focus = confused_repeats(mistaken, old, learn.confusion_min_share, learn.confused_replay_repeats)
    others = [r.group for r in records if r.group not in added]
    return mistaken, focus, listed_images(others, focus) - len(others)


def load_with_loss(path: Path, loss: LossParams):
    """The checkpoint at ``path`` with its classifier loss set to ``loss`` (params decide what a
    registration trains with, whatever loss the champion was trained with)."""
    if loss.kind == "standard" and "loss" not in read_sidecar(path):
        return load_checkpoint(path)
    from ml.openset.heads import OpenSetRoIHeads

    model = load_checkpoint(path, roi_heads_cls=OpenSetRoIHeads)
    model.roi_heads.set_loss(loss)
    return model


def learn_train_params(train: TrainParams, learn: LearnParams, seconds: float) -> TrainParams:
    """The ``train`` section as a registration trains: its budget, its learning rate and
    warm-up, its checkpoint period, no held-out split (the gate evaluates afterwards) and none
    of base training's scenes (``train.scene_p``): a registration composes only its new views,
    at ``learn.scene_p`` (:func:`new_object_scenes`), so the replayed pictures keep their
    cached body maps."""
    return train.model_copy(update={
        "time_budget_s": float(seconds), "lr": learn.lr, "warmup_steps": learn.warmup_steps,
        "val_fraction": 0.0, "checkpoint_every_s": learn.checkpoint_every_s,
        "max_epochs": None, "max_steps": None, "scene_p": 0.0,
    })


def new_view_zoom(frame: pd.DataFrame, added: Sequence[str], data_root: Path,
                  side_range: tuple[float, float] | None, p: float) -> dict[str, Any]:
    """Group transforms zooming the new classes' views out by ``side_range`` with probability
    ``p`` onto their work area's colour (see :mod:`ml.learn.scene_scale`); none when
    ``side_range`` is None or ``p`` is 0."""
    if side_range is None or p <= 0:
        return {}
    zoom = scene_zoom_out(side_range, new_views_colour(frame, added, data_root), p)
    return {name: zoom for name in added}


def new_object_scenes(frame: pd.DataFrame, added: Sequence[str], model_classes: Sequence[str],
                      data_root: Path, train: TrainParams, p: float) -> dict[str, Any]:
    """Group transforms composing ``p`` of the new classes' views into scenes
    (:class:`~ml.engine.scenes.ComposeScene` at ``train``'s scene params): their cut-outs
    beside the replayed classes' on ``frame``'s background pictures. Only the new views: the
    replayed pictures keep their cached body maps (a scene needs its pixels). None when ``p``
    is 0 or ``frame`` has no background picture."""
    if p <= 0:
        return {}
    scenes = scene_transforms(image_records(frame, model_classes), data_root,
                              train.model_copy(update={"scene_p": p}))
    return {name: scenes[name] for name in added if name in scenes}
