"""Prefect tasks of the learn-object flow (thin wrappers: the logic lives in ``ml.learn``).

None is cached: each reads or changes live workspace state (data, registry, files).
"""

from __future__ import annotations

import time
from pathlib import Path

import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams, LearnParams, RegistryParams
from ml.detector.checkpoint import load_checkpoint
from ml.learn import candidate
from ml.learn.cached_features import feature_store
from ml.learn.judge import Judgement, judge
from ml.learn.predictions import PredictionCache
from ml.learn.prime import prime_caches, refresh_replay_memory
from ml.learn.prime import prime_next_registration as prime_next
from ml.progress import progress_bar
from ml.workspace import Workspace


def prediction_cache(ws: Workspace, model_name: str, version: str) -> PredictionCache:
    return PredictionCache(ws.prediction_cache_dir, model_name, version)


@task(name="replay-memory", cache_policy=NO_CACHE)
def update_replay_memory(ws: Workspace, manifest: pd.DataFrame, classes: list[str], learn: LearnParams,
                         model_path: Path, model_version: str, seed: int = 0) -> dict[str, list[str]]:
    """:func:`ml.learn.prime.refresh_replay_memory` in the workspace's memory file."""
    return refresh_replay_memory(ws.replay_memory_file, manifest, classes, learn, model_path,
                                 model_version, ws.data_dir, seed, ws.feature_cache_dir)


# The timed training of a registration, as a task (its signature is the library's).
train_candidate = task(name="train-candidate", cache_policy=NO_CACHE,
                       log_prints=False)(candidate.train_candidate)  # pycocotools prints


@task(name="judge-candidate", cache_policy=NO_CACHE, log_prints=False)
def judge_candidate(ws: Workspace, candidate_path: Path, champion_path: Path, champion: dict[str, str],
                    manifest: pd.DataFrame, images: list[str], evaluate: EvaluateParams,
                    gates: RegistryParams, new_classes: list[str], learn: LearnParams) -> Judgement:
    """Candidate and champion on the gate images (the champion's detections cached, and the
    frozen body's maps when ``learn.feature_cache`` is on)."""
    cache = prediction_cache(ws, champion["model"], champion["version"])
    model = load_checkpoint(candidate_path)
    features = feature_store(model, learn, ws.feature_cache_dir)
    with progress_bar("judge") as progress:
        return judge(model, load_checkpoint(champion_path), manifest, images, ws.data_dir,
                     evaluate, gates, new_classes, cache, progress, features)


@task(name="remember-predictions", cache_policy=NO_CACHE)
def remember_predictions(ws: Workspace, model_name: str, version: str, classes: list[str],
                         predictions: dict) -> None:
    """Keep a registered version's gate-image detections for the next registration."""
    prediction_cache(ws, model_name, version).store(classes, predictions)


@task(name="prime-next-registration", cache_policy=NO_CACHE, log_prints=False)
def prime_next_registration(ws: Workspace, manifest: pd.DataFrame, classes: list[str], learn: LearnParams,
                            checkpoint: Path, version: str, seed: int = 0,
                            hflip: float = 0.0) -> dict[str, float] | None:
    """After a registration's candidate is promoted: :func:`ml.learn.prime.prime_next_registration`.
    A failure is logged, never raised (the model is registered; the next registration then
    chooses its replay and computes its maps itself): None."""
    try:
        return prime_next(ws.replay_memory_file, manifest, classes, learn, checkpoint, version,
                          ws.data_dir, ws.feature_cache_dir, seed, hflip)
    except Exception as err:  # noqa: BLE001 - a head start must not fail a registration
        get_run_logger().warning(f"the next registration was not primed: {err}")
        return None


@task(name="prime-learning", cache_policy=NO_CACHE, log_prints=False)
def prime_learning(ws: Workspace, manifest: pd.DataFrame, classes: list[str], learn: LearnParams,
                   evaluate: EvaluateParams, checkpoint: Path, registered: dict[str, str],
                   seed: int = 0, hflip: float = 0.0) -> dict[str, float]:
    """After a base model is promoted: its replay memory and :func:`ml.learn.prime.prime_caches`,
    so the first registration spends its minute on learning."""
    memory = update_replay_memory.fn(ws, manifest, classes, learn, checkpoint, registered["version"], seed)
    started = time.perf_counter()
    model = load_checkpoint(checkpoint)
    return prime_caches(model, manifest, memory, learn, evaluate, ws.data_dir, ws.state_dir,
                        prediction_cache(ws, registered["model"], registered["version"]),
                        feature_store(model, learn, ws.feature_cache_dir), hflip,
                        load_s=time.perf_counter() - started)
