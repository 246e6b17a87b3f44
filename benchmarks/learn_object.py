"""Registering a new object: trigger to registered model, stage times, and the ways to not forget.

    python -m benchmarks.learn_object [--workspace DIR] [--base-budget 600] [--kind pear]
                                      [--second-kind plum] [--variant-train-s 30] [--no-served]
                                      [--real cup/cup1] [--real-base-budget 480] [--real-only]
                                      [--variants 1,4,6]

1. A workspace with the default params (5 simulated fruit classes) and a base champion: made
   with ``objreg init`` + ``objreg train-base --time-budget B`` when ``--workspace`` has none.
2. A capture session of ``--kind`` (a kind the base model never saw; 30 views a side) is learned
   with ``objreg learn`` in a fresh process, Prefect in ephemeral mode: wall time from the
   command to its exit, and the flow's own stage times.
3. Unless ``--no-served``: a Prefect server and ``objreg serve`` are started, and
   ``--second-kind`` is registered through the ``learn-object`` deployment (trigger ->
   completed run), on top of the first.
4. Side by side, from the same base champion on the same merged data and gate images, each
   training ``--variant-train-s`` seconds: naive fine-tuning (no replay), replay of all old
   data, a replay memory chosen by herding, one chosen at random, a frozen backbone, and the
   default (memory + frozen backbone) with 25 instead of all captured views, and with the new
   object pasted into the replayed scenes or its views zoomed out to the scenes' object size.
   Each is also judged on fresh simulated scenes (``--fresh-per-class`` boxes a class).
5. Real photographs (``--real``, skipped when ``../shared/data/eth80`` is absent): a second
   workspace made with ``objreg init --no-seed`` and ``objreg data import`` of ETH-80 (apple,
   car, cow, pear; instances 1-4 train, 5 test), a base trained for ``--real-base-budget`` s,
   then ``objreg learn`` of one instance of another category from its 41 views. The registered
   model is run on the category's other instances and on the old classes' test instance, and
   the variants of step 4 are rerun on this workspace.

Prints the tables; writes ``benchmarks/results/learn_object.json`` (steps 1-4) and
``learn_object_real.json`` (step 5).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from benchmarks.common import ETH80, RESULTS, newest_summary, timed_run, write_result
from benchmarks.services import OBJREG, child, prefect_server, wait_for_deployment
from ml.sampling import evenly_spaced


def _has_champion(ws: Path) -> bool:
    if not (ws / "params.yaml").is_file():
        return False
    from ml.tracking import connect, get_version
    from ml.workspace import Workspace

    w = Workspace(ws)
    params = w.load_params()
    try:
        get_version(connect(w.mlflow_tracking_uri(params)), params.detector_model,
                    "champion")
        return True
    except Exception:  # noqa: BLE001 - no store, no model, no alias: all mean "train one"
        return False


def ensure_base(ws: Path, budget: float) -> dict[str, float]:
    """``objreg init`` + ``objreg train-base`` unless the workspace already has a champion."""
    if _has_champion(ws):
        print(f"using the champion in {ws}", flush=True)
        return {}
    times = {"init_s": timed_run([OBJREG, "init", str(ws)])}
    times["train_base_s"] = timed_run([OBJREG, "train-base", "--time-budget", str(budget), "-w", str(ws)])
    return times


def capture(ws: Path, kind: str, seed: int, views: int | None = None) -> Path:
    from ml.sim import capture_session
    from ml.workspace import Workspace

    folder = ws.parent / f"{ws.name}-captures" / kind
    if not (folder / "front").is_dir():
        capture_session(folder, kind, Workspace(ws).load_params().sim, seed, views_per_side=views)
    return folder


def learn_ephemeral(ws: Path, kind: str, folder: Path) -> dict[str, Any]:
    wall = timed_run([OBJREG, "learn", "--label", kind, "--captures", str(folder / "front"),
                 "--captures-back", str(folder / "back"), "-w", str(ws)])
    return {"mode": "ephemeral (objreg learn)", "wall_s": round(wall, 1), **newest_summary(ws, kind)}


def learn_served(ws: Path, kind: str, folder: Path) -> dict[str, Any]:
    """Through the ``learn-object`` deployment of ``objreg serve`` on a real Prefect server."""
    env = {**os.environ, "PREFECT_HOME": str(ws / ".prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    previous_url = os.environ.get("PREFECT_API_URL")
    with prefect_server(env) as url:
        env["PREFECT_API_URL"] = url
        try:
            with child([OBJREG, "serve", "-w", str(ws)], env):
                os.environ["PREFECT_API_URL"] = url
                from prefect.deployments import run_deployment

                wait_for_deployment(url, "learn-object/learn-object", ws)
                started = time.perf_counter()
                run = run_deployment("learn-object/learn-object", timeout=1800, poll_interval=1,
                                     parameters={"label": kind, "captures": str(folder / "front"),
                                                 "captures_back": str(folder / "back")})
                wall = time.perf_counter() - started
        finally:
            # the server is going: later commands must not inherit its URL
            if previous_url is None:
                os.environ.pop("PREFECT_API_URL", None)
            else:
                os.environ["PREFECT_API_URL"] = previous_url
    if not run.state.is_completed():
        raise RuntimeError(f"the served run ended {run.state.type}: {run.state.message}")
    # The API's own figure: from the run's creation (the trigger) to its Completed state.
    api_wall = (run.end_time - run.created).total_seconds()
    return {"mode": "served (learn-object deployment)", "wall_s": round(api_wall, 1),
            "wall_s_polled": round(wall, 1), **newest_summary(ws, kind)}


VARIANTS = [  # each names what it trains, whatever the workspace's params say
    ("naive fine-tuning (no replay)", {"replay": "none", "freeze": "none"}, None),
    ("memory, BN statistics updated", {"replay": "memory", "freeze": "none",
                                       "freeze_bn_stats": False}, None),
    ("replay all old data", {"replay": "all", "freeze": "none"}, None),
    ("replay memory, herding", {"replay": "memory", "replay_selection": "herding", "freeze": "none"},
     None),
    ("replay memory, random", {"replay": "memory", "replay_selection": "random", "freeze": "none"},
     None),
    ("memory + frozen backbone (default)", {"replay": "memory", "freeze": "backbone",
                                            "scene_p": 0.0, "scene_zoom_p": 0.0}, None),
    ("memory + frozen backbone, 25 views captured", {"replay": "memory", "freeze": "backbone"}, 25),
    ("memory + frozen backbone, new views composed into scenes",
     {"replay": "memory", "freeze": "backbone", "scene_p": 0.5}, None),
    ("memory + frozen backbone, new views zoomed out",
     {"replay": "memory", "freeze": "backbone", "scene_zoom_p": 0.75}, None),
]


_B = {"replay": "memory", "freeze": "backbone"}
FORGETTING_VARIANTS = [  # --variant-set forgetting: the knobs against the new class taking old detections
    ("new_share 0.5, 20 a class (default)", _B, None),
    ("new_share 0.3", {**_B, "new_share": 0.3}, None),
    ("new_share 0.35", {**_B, "new_share": 0.35}, None),
    ("new_share 0.4", {**_B, "new_share": 0.4}, None),
    ("replay 40 a class", {**_B, "replay_per_class": 40}, None),
    ("new_share 0.3 + replay 40", {**_B, "new_share": 0.3, "replay_per_class": 40}, None),
    ("new_share 0.4 + replay 30", {**_B, "new_share": 0.4, "replay_per_class": 30}, None),
    ("lr 0.005", {**_B, "lr": 0.005}, None),
    ("classes mistaken for the new one not replayed more (1x)", {**_B, "confused_replay_repeats": 1},
     None),
    ("classes mistaken for the new one replayed 2x", {**_B, "confused_replay_repeats": 2}, None),
    ("new class's rows imprinted from its views", {**_B, "new_class_init": "imprint"}, None),
    ("imprinted against the old objects' boxes", {**_B, "new_class_init": "contrast"}, None),
]
CACHE_VARIANTS = [  # --variant-set cache: the frozen body's maps computed every step or cached
    ("body maps not cached", {**_B, "feature_cache": "off"}, None),
    ("old pictures' maps cached (default)", {**_B, "feature_cache": "old"}, None),
    ("all pictures' maps cached, new views too", {**_B, "feature_cache": "all"}, None),
]
VARIANT_SETS = {"default": VARIANTS, "forgetting": FORGETTING_VARIANTS, "cache": CACHE_VARIANTS}


def _fewer_views(manifest, label: str, captured: int, holdout: float):
    """Keep ``captured * (1 - holdout)`` of the new class's train views, evenly spaced."""
    train = manifest[(manifest["class_name"] == label) & (manifest["split"] == "train")]
    images = list(dict.fromkeys(train["image"]))
    keep_n = max(1, round(captured * (1 - holdout)))
    keep = set(evenly_spaced(images, keep_n))
    drop = set(images) - keep
    return manifest[~manifest["image"].isin(drop)], len(keep)


def ap50_by_class(model, truth, root: Path) -> dict[str, float]:
    """Per-class AP50 of ``model`` on the ``truth`` rows (manifest columns) of images in ``root``."""
    from ml.config import EvaluateParams
    from ml.evaluation import evaluate

    report = evaluate(model, truth, root, EvaluateParams(), split="test")
    return {str(r["class"]): round(float(r["ap50"]), 4) for _, r in report.per_class.iterrows()}


def fresh_scenes(ws: Path, classes: list[str], per_class: int, seed: int = 4242):
    """Simulated cell scenes no model trained on, ``per_class`` boxes of each of ``classes``
    (rendered once, beside the workspace): the manifest-like truth and the image root."""
    from ml.dataset.ground_truth import read_ground_truth
    from ml.sim import render_base_scenes
    from ml.workspace import Workspace

    root = ws.with_name(f"{ws.name}-fresh-{seed}-{per_class}-{'-'.join(classes)}")
    if not (root / "ground_truth.csv").is_file():
        render_base_scenes(root, classes, per_class, Workspace(ws).load_params().sim, seed)
    return read_ground_truth(root / "ground_truth.csv"), root


def _unseen_row(before: dict[str, float], after: dict[str, float], label: str) -> dict[str, Any]:
    old = [c for c in before if c != label]
    drops = {c: before[c] - after.get(c, 0.0) for c in old}
    worst = max(drops, key=drops.get)
    return {"unseen_new_ap50": after.get(label, 0.0),
            "unseen_old_map50": round(sum(after.get(c, 0.0) for c in old) / len(old), 4),
            "unseen_old_map50_before": round(sum(before[c] for c in old) / len(old), 4),
            "unseen_worst_old_drop": round(drops[worst], 4), "unseen_worst_old_class": worst,
            "unseen_drops": {c: round(d, 4) for c, d in drops.items()}}


def _gate_row(verdict, size: int | None = None) -> dict[str, Any]:
    """The gate's figures of one judgement (keys suffixed ``_g<size>`` for a second gate)."""
    t = verdict.table
    old_rows = t[t["status"] == "old"]
    row = {"new_ap50": round(float(t.loc[t["status"] == "new", "candidate_ap50"].min()), 4),
           "old_map50": round(float(old_rows["candidate_ap50"].mean()), 4),
           "old_map50_before": round(float(old_rows["champion_ap50"].mean()), 4),
           "worst_old_drop": round(float(old_rows["drop"].max()), 4),
           "worst_old_class": str(old_rows.loc[old_rows["drop"].idxmax(), "class"]),
           "gate": verdict.gate.describe(), "judge_s": round(verdict.seconds, 2),
           "drops": {str(r["class"]): round(float(r["drop"]), 4) for r in old_rows.to_dict("records")},
           "old_boxes": int(old_rows["n_gt"].sum())}
    return row if size is None else {f"{k}_g{size}": v for k, v in row.items()}


def _warm_features(w, params, frame, label: str, images: list[str]) -> dict[str, Any]:
    """The body's maps of the old training pictures (both orientations) and the gate images,
    as base training and earlier registrations leave them, before any variant is timed."""
    from ml.detector.checkpoint import load_checkpoint
    from ml.learn.cached_features import feature_store, sha_of
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect

    client = connect(w.mlflow_tracking_uri(params))
    path, _ = resolve_checkpoint("champion", w, client, params.detector_model)
    store = feature_store(load_checkpoint(path), params.learn.model_copy(update={"feature_cache": "old"}),
                          w.feature_cache_dir)
    train = frame[(frame["split"] == "train") & (frame["class_name"] != label)]
    started = time.perf_counter()
    old = {sha: w.data_dir / image for image, sha in sha_of(train).items()}
    store.warm(old, (False, True))
    store.warm({sha: w.data_dir / image for image, sha in sha_of(frame, images).items()})
    return {"computed": store.stats["computed"], "hits": store.stats["hits"],
            "seconds": round(time.perf_counter() - started, 1)}


def variants(ws: Path, label: str, base_version: str, train_s: float, unseen=None, only: str = "",
             table=None, gate_sizes: tuple[int, ...] = (),
             seeds: tuple[int, ...] = (0,)) -> list[dict[str, Any]]:
    """Each variant trained from base version ``base_version`` for ``train_s`` seconds, judged
    on the registration's gate images and, when ``unseen`` = (truth, root) is given, on those
    pictures too (more boxes per class than the gate has). ``only``: comma-separated numbers
    (1-based, in :data:`VARIANTS` order) of the variants to run; empty: all. ``table``: another
    list of variants (:data:`FORGETTING_VARIANTS`, :data:`CACHE_VARIANTS`). ``gate_sizes``:
    more gates (``learn.old_eval_max_images`` values) each candidate is also judged on.
    ``seeds``: each variant is trained once per ``train.seed`` (paired: every variant gets the
    same seeds)."""
    from ml.config import with_overrides
    from ml.dataset.versioning import DataRepo
    from ml.detector.checkpoint import load_checkpoint
    from ml.learn import registration_gate_images
    from ml.learn.cached_features import feature_store
    from ml.learn.candidate import train_candidate
    from ml.learn.judge import judge
    from ml.learn.prime import refresh_replay_memory
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect, ensure_experiment
    from ml.workspace import Workspace
    from tasks.learn import prediction_cache

    w = Workspace(ws)
    params = w.load_params()
    repo = DataRepo(w, params.workspace)
    manifest = repo.manifest()
    classes = repo.classes().names
    classes = classes[: classes.index(label) + 1]  # the classes as they were for this label
    client = connect(w.mlflow_tracking_uri(params))
    name = params.detector_model
    base_path, _ = resolve_checkpoint(base_version, w, client, name)
    champion = load_checkpoint(base_path)
    images = registration_gate_images(manifest, classes, params.learn.old_eval_max_images,
                                      params.learn.unknown_eval_max_images)
    experiment = ensure_experiment(client, "benchmark-learn", w.mlflow_artifacts_dir(params))
    more_gates = {n: registration_gate_images(manifest, classes, n, params.learn.unknown_eval_max_images)
                  for n in gate_sizes}
    warmed = _warm_features(w, params, manifest, label, sorted({*images, *(i for g in more_gates.values()
                                                                            for i in g)}))
    print(f"  feature cache warmed: {warmed}", flush=True)
    rows, before = [], None
    chosen = {int(n) for n in only.split(",") if n.strip()}
    for (title, learn, captured), seed in [(v, seed) for i, v in enumerate(table or VARIANTS, 1)
                                           if not chosen or i in chosen for seed in seeds]:
        p = with_overrides(params, {"learn": learn, "train": {"seed": seed}})
        frame, n_new = manifest, None
        if captured is not None:
            frame, n_new = _fewer_views(manifest, label, captured, p.learn.holdout_fraction)
        old = [c for c in classes if c != label]
        memory = refresh_replay_memory(w.replay_memory_file, frame, old, p.learn, base_path,
                                       base_version, w.data_dir, p.train.seed)  # as the flow
        replay = sorted({i for imgs in memory.values() for i in imgs})
        run = client.create_run(experiment, run_name=title)
        started = time.perf_counter()
        trained = train_candidate(base_path, frame, w.data_dir, classes, p, train_s, replay,
                                  w.runs_dir / "benchmark-variant", w.mlflow_tracking_uri(params),
                                  run.info.run_id, {"variant": title},
                                  feature_cache_dir=w.feature_cache_dir)
        train_wall = time.perf_counter() - started
        client.set_terminated(run.info.run_id)
        candidate = load_checkpoint(Path(trained["checkpoint"]))
        store = feature_store(candidate, p.learn, w.feature_cache_dir)
        judged = {None: judge(candidate, champion, manifest, images, w.data_dir, p.evaluate, p.registry,
                              [label], prediction_cache(w, name, base_version), features=store)}
        for size, gate in more_gates.items():
            judged[size] = judge(candidate, champion, manifest, gate, w.data_dir, p.evaluate,
                                 p.registry, [label], prediction_cache(w, name, base_version),
                                 features=store)
        if unseen is not None:
            before = before or ap50_by_class(champion, *unseen)
            after = ap50_by_class(candidate, *unseen)
        rows.append({
            "variant": title, "seed": seed, "train_s": round(train_wall, 1), "steps": trained["steps"],
            "mistaken_for": trained.get("mistaken_for"),
            "steps_per_s": round(trained["steps"] / trained["seconds"], 3),
            "feature_cache": trained["feature_cache"], "gate_images": len(images),
            "new_train_views": n_new or trained["new_images"],
            **{k: v for size, verdict in judged.items() for k, v in _gate_row(verdict, size).items()},
            **(_unseen_row(before, after, label) if unseen is not None else {}),
        })
        print(f"  {title} (seed {seed}): new AP50 {rows[-1]['new_ap50']:.3f}, old mAP50 "
              f"{rows[-1]['old_map50']:.3f}, worst drop {rows[-1]['worst_old_drop']:+.3f}", flush=True)
    return rows


REAL_BASE = ("apple", "car", "cow", "pear")  # the real workspace's old classes
REAL_TEST_INSTANCE = 5  # their test split; instances 1-4 train


def _eth80_coco(rows, out: Path) -> Path:
    """COCO JSON of ``boxes.csv`` rows, file names absolute (the data stays in shared/)."""
    names = sorted(rows["category"].unique())
    coco = {"categories": [{"id": i + 1, "name": n} for i, n in enumerate(names)],
            "images": [], "annotations": []}
    for k, r in enumerate(rows.itertuples(), start=1):
        coco["images"].append({"id": k, "file_name": str(ETH80 / r.image), "width": int(r.width),
                               "height": int(r.height)})
        coco["annotations"].append({
            "id": k, "image_id": k, "category_id": names.index(r.category) + 1, "iscrowd": 0,
            "bbox": [int(r.xmin), int(r.ymin), int(r.xmax - r.xmin), int(r.ymax - r.ymin)]})
    out.write_text(json.dumps(coco))
    return out


def ensure_real_base(ws: Path, budget: float) -> dict[str, float]:
    """A workspace of real photographs: ``objreg init --no-seed``, ETH-80 instances 1-4 of
    ``REAL_BASE`` imported as train and instance 5 as test (``objreg data import``), then
    ``objreg train-base``. Skipped when ``ws`` already has a champion."""
    if _has_champion(ws):
        print(f"using the champion in {ws}", flush=True)
        return {}
    import pandas as pd

    boxes = pd.read_csv(ETH80 / "boxes.csv")
    base = boxes[boxes["category"].isin(REAL_BASE)]
    test = base["instance"].str.endswith(str(REAL_TEST_INSTANCE))
    times = {"init_s": timed_run([OBJREG, "init", "--no-seed", str(ws)])}
    started = time.perf_counter()
    for split, rows in (("train", base[~test]), ("test", base[test])):
        coco = _eth80_coco(rows, ws.parent / f"{ws.name}-eth80-{split}.json")
        timed_run([OBJREG, "data", "import", str(coco), "--format", "coco", "--split", split,
              "--session", f"eth80-{split}", "-w", str(ws)])
    times["import_s"] = round(time.perf_counter() - started, 1)
    times["train_base_s"] = timed_run([OBJREG, "train-base", "--time-budget", str(budget), "-w", str(ws)])
    return times


def eth80_unseen(category: str, instance: str):
    """Manifest-like truth of the ETH-80 views no model trained on: ``category``'s other
    instances and the old classes' test instance."""
    import pandas as pd

    from ml.dataset.schema import COLUMNS

    boxes = pd.read_csv(ETH80 / "boxes.csv")
    rows = boxes[((boxes["category"] == category) & (boxes["instance"] != instance))
                 | (boxes["category"].isin(REAL_BASE)
                    & boxes["instance"].str.endswith(str(REAL_TEST_INSTANCE)))]
    return pd.DataFrame({
        "image": rows["image"], "sha256": "", "width": rows["width"], "height": rows["height"],
        "class_name": rows["category"], "class_id": 0, "role": "known", "x1": rows["xmin"],
        "y1": rows["ymin"], "x2": rows["xmax"], "y2": rows["ymax"], "box_source": "mask",
        "flags": "", "split": "test", "session": "eth80", "added_at": ""})[list(COLUMNS)]


def learn_real(ws: Path, category: str, instance: str) -> dict[str, Any]:
    """Learn an ETH-80 object from its 41 views (blue cloth, no empty shot) on top of the real
    workspace's champion with ``objreg learn``."""
    wall = timed_run([OBJREG, "learn", "--label", category, "--captures", str(ETH80 / category / instance),
                 "-w", str(ws)])
    return {"mode": "ephemeral (objreg learn), real ETH-80 views", "wall_s": round(wall, 1),
            **newest_summary(ws, category)}


def judge_unseen(ws: Path, info: dict[str, Any], category: str, instance: str) -> dict[str, Any]:
    """The champion before and the version ``info``'s registration made (champion or not) on
    the ETH-80 views no model trained on: AP50 per class."""
    from ml.registry import load_model
    from ml.tracking import connect
    from ml.workspace import Workspace

    truth = eth80_unseen(category, instance)
    w = Workspace(ws)
    params = w.load_params()
    client = connect(w.mlflow_tracking_uri(params))
    name = params.detector_model
    unseen = {role: ap50_by_class(load_model(version, w, client, name), truth, ETH80)
              for role, version in (("before", info["champion"]["version"]),
                                    ("after", info["registered"]["version"]))}
    n_new = int((truth["class_name"] == category).sum())
    old_after = [v for k, v in unseen["after"].items() if k != category]
    print(f"  {category} on {n_new} views of its other instances: AP50 "
          f"{unseen['after'].get(category, 0.0):.3f}; old classes on instance "
          f"{REAL_TEST_INSTANCE}: mAP50 {sum(old_after) / len(old_after):.3f}", flush=True)
    return {"new_images": n_new, "old_images": int(len(truth)) - n_new, **unseen}


def paired_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant over its seeds: the median and range of the new class's AP50 and of the worst
    old drop, on the gate and on the unseen pictures (when judged there)."""
    import statistics

    out = []
    for name in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == name]
        row: dict[str, Any] = {"variant": name, "seeds": len(mine)}
        for key in ("new_ap50", "worst_old_drop", "unseen_new_ap50", "unseen_worst_old_drop"):
            values = [r[key] for r in mine if key in r]
            if values:
                row[key] = (f"{statistics.median(values):.3f} "
                            f"({min(values):.3f}-{max(values):.3f})")
        out.append(row)
    return out


def gate_agreement(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per gate: its old boxes and how far its per-class drops are from those on the unseen
    pictures (mean and largest absolute difference over variants x old classes), and how often
    the two agree on the verdict ``drop > registry.max_old_class_drop``."""
    from ml.config import RegistryParams

    limit = RegistryParams().max_old_class_drop
    out = []
    for suffix in sorted({k.removeprefix("drops") for r in rows for k in r if k.startswith("drops")}):
        diffs, agree = [], []
        for r in rows:
            if "unseen_drops" not in r:
                continue
            for c, d in r[f"drops{suffix}"].items():
                u = r["unseen_drops"][c]
                diffs.append(abs(d - u))
                agree.append((d > limit) == (u > limit))
        if diffs:
            out.append({"gate": suffix.removeprefix("_g") or "default",
                        "old boxes": rows[0][f"old_boxes{suffix}"], "pairs": len(diffs),
                        "mean |gate - unseen| drop": round(sum(diffs) / len(diffs), 4),
                        "max |gate - unseen| drop": round(max(diffs), 4),
                        f"verdicts agree (drop > {limit:g})": f"{sum(agree)}/{len(agree)}"})
    return out


def _flow_table(runs: list[dict[str, Any]]) -> str:
    lines = ["| mode | object | wall s (trigger -> done) | registered at s (in flow) | stages (s) | "
             "train s | new AP50 | old mAP50 (before) | worst old drop | alias |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stages_s"].items())
        lines.append(
            f"| {r['mode']} | {r['label']} | {r['wall_s']:.1f} | {r['registered_at_s']:.1f} | {stages} | "
            f"{r['training']['seconds']:.1f} | {r['new_ap50']:.3f} | {r['old_map50']:.3f} "
            f"({r['old_map50_before']:.3f}) | {r['worst_old_drop']:+.3f} | {r['registered']['alias']} |")
    return "\n".join(lines)


def _unseen_table(flow: dict[str, Any]) -> str:
    """AP50 per class on ETH-80 views no model saw, before and after the registration."""
    u = flow["unseen"]
    lines = [f"unseen views ({u['new_images']} of {flow['label']}'s other instances, "
             f"{u['old_images']} of the old classes' test instance):",
             "| class | champion AP50 | registered AP50 |", "|---|---|---|"]
    for cls, after in u["after"].items():
        before = u["before"].get(cls)
        lines.append(f"| {cls} | {'-' if before is None else f'{before:.3f}'} | {after:.3f} |")
    return "\n".join(lines)


def _variant_table(rows: list[dict[str, Any]], unseen: str = "") -> str:
    """One row per variant: the gate's figures, any larger gate's (``_g<N>`` keys) and, with
    ``unseen`` (what those pictures are), the same on them."""
    more = unseen and all("unseen_new_ap50" in r for r in rows)
    sizes = sorted({int(k.rsplit("_g", 1)[1]) for r in rows for k in r if k.startswith("judge_s_g")})
    head = ("| variant | train s | steps (per s) | new train views | new AP50 | old mAP50 (before) | "
            "worst old drop (class) | judge s |")
    for n in sizes:
        head += f" gate {n}: new AP50 | worst old drop (class) | judge s |"
    if more:
        head += f" {unseen}: new AP50 | old mAP50 (before) | worst old drop (class) |"
    lines = [head, "|---" * head.count(" |") + "|"]
    seeded = len({r.get("seed", 0) for r in rows}) > 1
    for r in rows:
        name = f"{r['variant']} (seed {r['seed']})" if seeded else r["variant"]
        line = (f"| {name} | {r['train_s']:.1f} | {r['steps']} ({r.get('steps_per_s', 0):.2f}) | "
                f"{r['new_train_views']} | {r['new_ap50']:.3f} | {r['old_map50']:.3f} "
                f"({r['old_map50_before']:.3f}) | {r['worst_old_drop']:+.3f} ({r['worst_old_class']}) | "
                f"{r.get('judge_s', float('nan')):.1f} |")
        for n in sizes:
            line += (f" {r[f'new_ap50_g{n}']:.3f} | {r[f'worst_old_drop_g{n}']:+.3f} "
                     f"({r[f'worst_old_class_g{n}']}) | {r[f'judge_s_g{n}']:.1f} |")
        if more:
            line += (f" {r['unseen_new_ap50']:.3f} | {r['unseen_old_map50']:.3f} "
                     f"({r['unseen_old_map50_before']:.3f}) | {r['unseen_worst_old_drop']:+.3f} "
                     f"({r['unseen_worst_old_class']}) |")
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=Path("/tmp/objreg-bench-learn"))
    parser.add_argument("--base-budget", type=float, default=600.0)
    parser.add_argument("--kind", default="pear")
    parser.add_argument("--second-kind", default="plum")
    parser.add_argument("--variant-train-s", type=float, default=30.0)
    parser.add_argument("--no-served", action="store_true")
    parser.add_argument("--reuse-flows", action="store_true", help="Take the flow runs from the "
                        "workspace's last registrations of --kind / --second-kind (no new runs).")
    parser.add_argument("--real", default="cup/cup1", help="ETH-80 category/instance to learn "
                        f"on a base of {', '.join(REAL_BASE)} ('' to skip)")
    parser.add_argument("--real-workspace", type=Path, default=None,
                        help="The ETH-80 workspace (default: <workspace>-real).")
    parser.add_argument("--real-base-budget", type=float, default=480.0)
    parser.add_argument("--no-real-variants", action="store_true")
    parser.add_argument("--variants", default="", help="Comma-separated numbers of the variants "
                        "to run (1-based, in VARIANTS order; default: all).")
    parser.add_argument("--variant-set", choices=sorted(VARIANT_SETS), default="default",
                        help="forgetting: FORGETTING_VARIANTS (new_share, replay size, lr); "
                        "cache: CACHE_VARIANTS (body maps cached or not); default: VARIANTS.")
    parser.add_argument("--gate-sizes", default="", help="Comma-separated learn.old_eval_max_images "
                        "values each variant is also judged with (the gate's agreement with the "
                        "unseen pictures, by its size).")
    parser.add_argument("--seeds", default="0", help="Comma-separated train.seed values each variant "
                        "is trained with (paired runs: the same seeds for every variant).")
    parser.add_argument("--real-only", action="store_true", help="Only the ETH-80 workspace.")
    parser.add_argument("--fresh-per-class", type=int, default=120, help="Boxes per class in the "
                        "fresh simulated scenes the variants are also judged on (0: none).")
    args = parser.parse_args(argv)
    ws = args.workspace.resolve()
    gate_sizes = tuple(int(n) for n in args.gate_sizes.split(",") if n.strip())
    seeds = tuple(int(n) for n in args.seeds.split(",") if n.strip()) or (0,)

    base, runs, rows = {}, [], []
    if not args.real_only:
        base = ensure_base(ws, args.base_budget)
        if args.reuse_flows:
            runs = [{"mode": "ephemeral (objreg learn)", "wall_s": float("nan"),
                     **newest_summary(ws, args.kind)}]
            if not args.no_served:
                runs.append({"mode": "served (learn-object deployment)", "wall_s": float("nan"),
                             **newest_summary(ws, args.second_kind)})
        else:
            runs = [learn_ephemeral(ws, args.kind, capture(ws, args.kind, seed=11))]
            if not args.no_served:
                runs.append(learn_served(ws, args.second_kind,
                                         capture(ws, args.second_kind, seed=12)))
        unseen = None
        if args.fresh_per_class:
            from ml.workspace import Workspace

            old = Workspace(ws).load_params().seed.classes  # the base champion's
            unseen = fresh_scenes(ws, [*old, args.kind], args.fresh_per_class)
        rows = variants(ws, args.kind, runs[0]["champion"]["version"], args.variant_train_s,
                        unseen, args.variants, VARIANT_SETS[args.variant_set], gate_sizes, seeds)
    real = {}
    if args.real and not (ETH80 / "boxes.csv").is_file():
        print(f"skipped the real object: {ETH80} is absent", flush=True)
    elif args.real:
        category, instance = args.real.split("/")
        real_ws = (args.real_workspace or ws.with_name(ws.name + "-real")).resolve()
        real["base"] = ensure_real_base(real_ws, args.real_base_budget)
        if args.reuse_flows:
            real["flow"] = {"mode": "ephemeral (objreg learn), real ETH-80 views",
                            "wall_s": float("nan"), **newest_summary(real_ws, category)}
        else:
            real["flow"] = learn_real(real_ws, category, instance)
        real["flow"]["unseen"] = judge_unseen(real_ws, real["flow"], category, instance)
        if not args.no_real_variants:
            real["variants"] = variants(real_ws, category, real["flow"]["champion"]["version"],
                                        args.variant_train_s, (eth80_unseen(category, instance),
                                                               ETH80), args.variants,
                                        VARIANT_SETS[args.variant_set], gate_sizes, seeds)
    # each part to its own file: a run of one part leaves the other's figures alone
    written = []
    if not args.real_only:
        written.append(write_result(RESULTS / "learn_object.json", {
            "workspace": str(ws), "base": base, "flows": runs,
            "variants": rows, "variant_train_s": args.variant_train_s,
            "gate_agreement": gate_agreement(rows), "paired": paired_summary(rows),
            "fresh_per_class": args.fresh_per_class}))
    if real:
        written.append(write_result(RESULTS / "learn_object_real.json", {
            "real": args.real, "base_classes": list(REAL_BASE), "variant_train_s":
            args.variant_train_s, **real}))
    print("\n" + _flow_table(runs + ([real["flow"]] if real else [])))
    if rows:
        print("\nsimulated cell:\n" + _variant_table(rows, "fresh scenes"))
        if len({r.get("seed", 0) for r in rows}) > 1:
            import pandas as pd

            print("\nmedian (range) over the seeds:\n"
                  + pd.DataFrame(paired_summary(rows)).to_markdown(index=False))
        agreement = gate_agreement(rows)
        if agreement:
            import pandas as pd

            print("\nthe gate against the fresh scenes, per old class:\n"
                  + pd.DataFrame(agreement).to_markdown(index=False))
    if real.get("variants"):
        print(f"\nETH-80 ({', '.join(REAL_BASE)} + {args.real}):\n"
              + _variant_table(real["variants"], "unseen views"))
    if "unseen" in real.get("flow", {}):
        print("\n" + _unseen_table(real["flow"]))
    print("wrote " + ", ".join(map(str, written)))
    return {"flows": runs, "variants": rows, "real": real}


if __name__ == "__main__":
    main()
