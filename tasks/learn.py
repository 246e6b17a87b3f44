"""Prefect tasks of the learn-object flow (thin wrappers: the logic lives in ``ml.learn``).

None is cached: each reads or changes live workspace state (data, registry, files).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams, LearnParams, RegistryParams
from ml.detector.checkpoint import load_checkpoint
from ml.detector.feature_cache import FeatureSource
from ml.engine.data import image_records
from ml.learn import ReplayMemory, by_class, candidate, registration_gate_images
from ml.learn.budget import save_judge_seconds_per_image
from ml.learn.cached_features import feature_store, sha_of
from ml.learn.gates import PredictionCache
from ml.learn.judge import Judgement, judge, predictions_on, records_for
from ml.progress import progress_bar
from ml.workspace import Workspace


def replay_memory_file(ws: Workspace) -> Path:
    return ws.state_dir / "replay-memory.json"


def prediction_cache(ws: Workspace, model_name: str, version: str) -> PredictionCache:
    return PredictionCache(ws.state_dir / "cache" / "predictions", model_name, version)


def feature_cache_dir(ws: Workspace) -> Path:
    """Where the frozen body's maps are cached (``learn.feature_cache``); safe to delete."""
    return ws.state_dir / "cache" / "features"


@task(name="replay-memory", cache_policy=NO_CACHE)
def update_replay_memory(
    ws: Workspace,
    manifest: pd.DataFrame,
    classes: list[str],
    learn: LearnParams,
    model_path: Path,
    model_version: str,
    seed: int = 0,
) -> dict[str, list[str]]:
    """The replay memory of ``classes`` (chosen now for those missing or stale); saved."""
    memory = ReplayMemory.load(replay_memory_file(ws))
    records = image_records(manifest[manifest["split"] == "train"], classes, other_known="unknown")
    groups = by_class(records, classes)
    stale = memory.missing(groups, learn.replay_per_class, learn.replay_selection)
    if stale:
        model = load_checkpoint(model_path) if learn.replay_selection == "herding" else None
        with progress_bar("replay memory") as progress:
            for name in stale:
                memory.choose(name, groups[name], learn.replay_per_class, learn.replay_selection,
                              model=model, data_root=ws.data_dir, model_version=model_version,
                              seed=seed, progress=progress)
        memory.save(replay_memory_file(ws))
    return {name: memory.images(name) for name in classes}


# The timed training of a registration, as a task (its signature is the library's).
train_candidate = task(name="train-candidate", cache_policy=NO_CACHE,
                       log_prints=False)(candidate.train_candidate)  # pycocotools prints


@task(name="judge-candidate", cache_policy=NO_CACHE, log_prints=False)
def judge_candidate(
    ws: Workspace,
    candidate_path: Path,
    champion_path: Path,
    champion: dict[str, str],
    manifest: pd.DataFrame,
    images: list[str],
    evaluate: EvaluateParams,
    gates: RegistryParams,
    new_classes: list[str],
    learn: LearnParams,
) -> Judgement:
    """Candidate and champion on the gate images (the champion's detections cached, and the
    frozen body's maps when ``learn.feature_cache`` is on)."""
    cache = prediction_cache(ws, champion["model"], champion["version"])
    model = load_checkpoint(candidate_path)
    features = feature_store(model, learn, feature_cache_dir(ws))
    with progress_bar("judge") as progress:
        return judge(model, load_checkpoint(champion_path), manifest, images, ws.data_dir,
                     evaluate, gates, new_classes, cache, progress, features)


@task(name="remember-predictions", cache_policy=NO_CACHE)
def remember_predictions(ws: Workspace, model_name: str, version: str, classes: list[str],
                         predictions: dict) -> None:
    """Keep a registered version's gate-image detections for the next registration."""
    prediction_cache(ws, model_name, version).store(classes, predictions)


@task(name="prime-learning", cache_policy=NO_CACHE, log_prints=False)
def prime_learning(
    ws: Workspace,
    manifest: pd.DataFrame,
    classes: list[str],
    learn: LearnParams,
    evaluate: EvaluateParams,
    checkpoint: Path,
    registered: dict[str, str],
    seed: int = 0,
    hflip: float = 0.0,
) -> dict[str, float]:
    """After a base model is promoted: choose its classes' replay memory, cache its
    detections on the gate images and (``learn.feature_cache``) its body's maps of the gate
    images and the replay memory, in both orientations when training flips (``hflip``), so the
    first registration spends its minute on learning."""
    memory = update_replay_memory.fn(ws, manifest, classes, learn, checkpoint, registered["version"],
                                     seed)
    model = load_checkpoint(checkpoint)
    images = registration_gate_images(manifest, classes, learn.old_eval_max_images,
                                      learn.unknown_eval_max_images)
    cache = prediction_cache(ws, registered["model"], registered["version"])
    store = feature_store(model, learn, feature_cache_dir(ws))
    source = FeatureSource(store, sha_of(manifest, images)) if store is not None else None
    with progress_bar("gate images") as progress:
        predictions, ran = predictions_on(model, records_for(manifest, images, model.classes),
                                          ws.data_dir, evaluate.batch_size, cache, progress, source)
    cache.store(model.classes, predictions)
    if store is not None:  # the replay memory's maps, as training flips them
        replay = sha_of(manifest, [i for name in classes for i in memory[name]])
        with progress_bar("feature cache") as progress:
            store.warm({sha: ws.data_dir / image for image, sha in replay.items()},
                       (False, True) if hflip > 0 else (False,), progress)
        store.trim()
    # A registration's judging rehearsed (the model against itself, from the caches just
    # filled): its measured speed sizes the first registration's training instead of a guess.
    rehearsal = judge(model, model, manifest, images, ws.data_dir, evaluate, RegistryParams(), [],
                      cache, features=store)
    save_judge_seconds_per_image(ws.state_dir, rehearsal.seconds / max(len(images), 1))
    return {"replay_classes": len(classes), "gate_images": len(images), "predicted": ran,
            "body_maps_computed": store.stats["computed"] if store is not None else 0,
            "judge_s": round(rehearsal.seconds, 2)}
