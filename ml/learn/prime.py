"""What a registration needs ready before its minute starts: the replay memory of the old
classes, the champion's detections on the gate images, the frozen body's maps of both, and a
measured judging speed. Base training primes it all after a promotion, and a registration
whose candidate is promoted primes the next one (:func:`prime_next_registration`); a
registration still refreshes the replay memory of any class it lacks."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pandas as pd

from ml.config import EvaluateParams, LearnParams, RegistryParams
from ml.detector.checkpoint import load_checkpoint
from ml.detector.feature_cache import FeatureSource, FeatureStore
from ml.detector.model import Detector
from ml.engine.data import image_records
from ml.learn.budget import machine_probe_s, save_judge_seconds_per_image
from ml.learn.cached_features import feature_store, sha_of
from ml.learn.gate_selection import registration_gate_images
from ml.learn.judge import judge, predictions_on, records_for
from ml.learn.merge import negative_images
from ml.learn.predictions import PredictionCache
from ml.learn.replay import ReplayMemory, by_class
from ml.progress import ProgressFn, progress_bar

WARM_UP_IMAGES = 8  # a first judgement's first calls paid on these, not in the measured one


def refresh_replay_memory(memory_file: Path, manifest: pd.DataFrame, classes: list[str],
                          learn: LearnParams, model_path: Path, model_version: str, data_root: Path,
                          seed: int = 0, feature_dir: Path | None = None,
                          model: Detector | None = None) -> dict[str, list[str]]:
    """The replay memory of ``classes`` (``learn.replay_per_class`` training images each, chosen
    now by ``learn.replay_selection`` for the classes missing or stale), saved to
    ``memory_file``; returns each class's images. ``feature_dir``: the body-map cache, which
    herding reads (and fills) instead of running the frozen body on every image again.
    ``model``: ``model_path``'s weights when the caller has them loaded already."""
    memory = ReplayMemory.load(memory_file)
    records = image_records(manifest[manifest["split"] == "train"], classes, other_known="unknown")
    groups = by_class(records, classes)
    stale = memory.missing(groups, learn.replay_per_class, learn.replay_selection)
    if stale:
        if learn.replay_selection != "herding":
            model = None
        elif model is None:
            model = load_checkpoint(model_path)
        store = feature_store(model, learn, feature_dir) if model is not None else None
        sha = sha_of(manifest) if store is not None else {}
        maps = (lambda record: store.get(sha[record.image], data_root / record.image)) if store else None
        with progress_bar("replay memory") as progress:
            for name in stale:
                memory.choose(name, groups[name], learn.replay_per_class, learn.replay_selection,
                              model=model, data_root=data_root, model_version=model_version,
                              seed=seed, progress=progress, maps=maps)
        memory.save(memory_file)
    return {name: memory.images(name) for name in classes}


def prime_caches(model: Detector, manifest: pd.DataFrame, memory: dict[str, list[str]],
                 learn: LearnParams, evaluate: EvaluateParams, data_root: Path, state_dir: Path,
                 cache: PredictionCache, store: FeatureStore | None, hflip: float = 0.0,
                 load_s: float = 0.0) -> dict[str, Any]:
    """Fill ``cache`` with ``model``'s detections on the gate images and ``store`` (None: no
    feature cache) with its body's maps of the gate images and of what a registration replays
    (:func:`warm_replay_maps`: ``memory``'s images and the negative pictures), in both
    orientations when training flips (``hflip``); then rehearse a judgement (the model against
    itself) and save, in ``state_dir`` for the first registration's budget, its seconds per
    gate image (with ``load_s``, the seconds of loading a model, twice: a registration loads the
    candidate and the champion) and those of one image's body maps (timed on the replay
    memory's). Returns counts and the rehearsal's seconds."""
    classes = list(memory)
    images = registration_gate_images(manifest, classes, learn.old_eval_max_images,
                                      learn.unknown_eval_max_images)
    source = FeatureSource(store, sha_of(manifest, images)) if store is not None else None
    with progress_bar("gate images") as progress:
        predictions, ran = predictions_on(model, records_for(manifest, images, model.classes),
                                          data_root, evaluate.batch_size, cache, progress, source)
    cache.store(model.classes, predictions)
    body_s = None  # the seconds of one image's body maps, what a judge pays for an uncached one
    if store is not None:
        body_s = warm_replay_maps(store, manifest, memory, data_root, hflip)
    judge_s = measure_judging_speed(model, manifest, images, data_root, evaluate, cache, store,
                                    state_dir, load_s, body_s)
    return {"replay_classes": len(classes), "gate_images": len(images), "predicted": ran,
            "body_maps_computed": store.stats["computed"] if store is not None else 0,
            "judge_s": round(judge_s, 2)}


def warm_replay_maps(store: FeatureStore, manifest: pd.DataFrame, memory: dict[str, list[str]],
                     data_root: Path, hflip: float = 0.0) -> float | None:
    """Store the body maps of what a registration replays from the cache: ``memory``'s images
    and the negative pictures (:func:`ml.learn.merge.negative_images`, replayed every time), in
    both orientations when training flips (``hflip``), then trim the store. Returns the seconds
    of one computed map (None: all were stored)."""
    replayed = [i for images in memory.values() for i in images] + negative_images(manifest)
    paths = {sha: data_root / image for image, sha in sha_of(manifest, replayed).items()}
    with progress_bar("feature cache") as progress:
        body_s = body_map_seconds(store, paths, (False, True) if hflip > 0 else (False,), progress)
    store.trim()
    return body_s


def prime_next_registration(memory_file: Path, manifest: pd.DataFrame, classes: list[str],
                            learn: LearnParams, model_path: Path, model_version: str,
                            data_root: Path, feature_dir: Path | None, seed: int = 0,
                            hflip: float = 0.0) -> dict[str, Any]:
    """After a registration's candidate became the champion (``model_path``, of ``classes``):
    the replay memory of the class it learned, chosen now, and the body maps of what the next
    registration replays (:func:`warm_replay_maps`), so that registration's minute does not
    pay for them. Returns the classes memorised, the maps computed and the seconds taken."""
    started = time.perf_counter()
    model = load_checkpoint(model_path)
    memory = refresh_replay_memory(memory_file, manifest, classes, learn, model_path, model_version,
                                   data_root, seed, feature_dir, model)
    store = feature_store(model, learn, feature_dir)
    computed = 0
    if store is not None:
        warm_replay_maps(store, manifest, memory, data_root, hflip)
        computed = store.stats["computed"]
    return {"replay_classes": len(memory), "body_maps_computed": computed,
            "seconds": round(time.perf_counter() - started, 2)}


def body_map_seconds(store: FeatureStore, images: dict[str, Path],
                     mirrored: tuple[bool, ...] = (False,),
                     progress: ProgressFn | None = None) -> float | None:
    """``store.warm(images, mirrored)`` timed: the seconds of one image's body maps (read,
    resized, through the body, stored), what a judge pays for a view it has no maps of; None
    when every map was stored already."""
    started = time.perf_counter()
    computed = store.warm(images, mirrored, progress)
    return (time.perf_counter() - started) / computed if computed else None


def measure_judging_speed(model: Detector, manifest: pd.DataFrame, gate: list[str], data_root: Path,
                          evaluate: EvaluateParams, cache: PredictionCache | None,
                          store: FeatureStore | None, state_dir: Path, load_s: float = 0.0,
                          body_s: float | None = None) -> float:
    """The first calls paid (:func:`pay_first_calls`), then a judgement of ``gate`` rehearsed;
    its seconds per gate image, with ``load_s`` (the seconds of loading a model) twice, since a
    registration loads the candidate and the champion, saved in ``state_dir`` for the next
    registration's budget (and ``body_s``, the seconds of one image's body maps, when given).
    Returns the rehearsal's seconds."""
    pay_first_calls(model, manifest, gate, data_root, evaluate, cache, store)
    probe_s = machine_probe_s()
    judge_s = rehearse_judgement(model, manifest, gate, data_root, evaluate, cache, store)
    probe_s = min(probe_s, machine_probe_s())  # the machine as it was while judging
    save_judge_seconds_per_image(state_dir, (judge_s + 2 * load_s) / max(len(gate), 1), body_s,
                                 probe_s)
    return judge_s


def rehearse_judgement(model: Detector, manifest: pd.DataFrame, images: list[str], data_root: Path,
                       evaluate: EvaluateParams, cache: PredictionCache | None,
                       store: FeatureStore | None) -> float:
    """Judge ``model`` against itself on ``images`` as a registration would (its detections
    from ``cache``, its body maps from ``store``); returns the seconds. The first judgement in a
    process pays for first calls (5.5 s against 3.5-3.7 s for the same 98 sim gate images,
    2026-12-22): priming and the warm worker run :func:`pay_first_calls` first."""
    return judge(model, model, manifest, images, data_root, evaluate, RegistryParams(), [], cache,
                 features=store).seconds


def pay_first_calls(model: Detector, manifest: pd.DataFrame, gate: list[str], data_root: Path,
                    evaluate: EvaluateParams, cache: PredictionCache | None,
                    store: FeatureStore | None) -> float:
    """:func:`rehearse_judgement` on the first :data:`WARM_UP_IMAGES` of the ``gate`` images
    (those priming cached), so that the process's next judgement runs at its usual speed."""
    return rehearse_judgement(model, manifest, gate[:WARM_UP_IMAGES], data_root, evaluate, cache, store)
