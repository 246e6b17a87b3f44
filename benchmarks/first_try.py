"""First try: how often a registration goes into service, across objects, judged on instances
no model saw.

    python -m benchmarks.first_try [--root DIR] [--eth80 apple,car,cow,cup,pear]
                                   [--sim pear,orange,plum,kiwi,ficus] [--seeds 0,1,2]
                                   [--modes cold,warm,plain] [--plain-seeds 0]
                                   [--base-budget 300] [--sim-base-budget 150]
                                   [--cold-budget S] [--warm-budget S]
                                   [--set SECTION.KEY=VALUE ...] [--busy] [--tag NAME]
                                   [--cold-from RESULT_JSON]
    python -m benchmarks.first_try --reweigh benchmarks/results/first_try.json

Cases:

- **ETH-80, leave one class out**: each class of ``../shared/data/eth80`` in turn is the new
  object, on a base of the other four (``objreg init --no-seed``, instances 1-3 imported as
  train, instance 4 as test: the gate's; ``objreg train-base --time-budget B``). It is learned
  from the 41 views of its instance 1 (``objreg learn --captures eth80/<class>/<class>1``).
  Unseen: the old classes' instance 5 and the new class's instances 2-5.
- **The simulated cell**: one base (``objreg init`` + ``train-base``; apple, tomato, lime,
  lemon, banana), and each ``--sim`` kind captured (30 views a side) and learned on it. Unseen:
  fresh simulated scenes of every class (40 boxes a class).

Every registration starts from a fresh copy of its case's base workspace, with ``train.seed``
set to the seed, and runs as an operator runs it:

- ``cold``: ``objreg learn`` in a fresh process, at the default budget (``learn.time_budget_s``);
- ``warm``: the same through ``objreg worker`` (``learn.warm_time_budget_s``);
- ``plain``: the baseline, the plain recipe: ``objreg learn`` with the registration's extra
  machinery switched off: the whole detector fine-tuned (nothing frozen, BatchNorm statistics
  free) on the new views plus ~60 replayed pictures chosen at random, new rows random, no
  confused-class replay, no old rows kept, no second pass; for the seconds the cold run of the
  same case and seed trained (``learn.max_train_s``; its budget does not bind: with nothing
  frozen nothing is cached, and its judge would otherwise eat its training). ``--cold-from``
  takes those seconds from a recorded result, so the baseline runs without its cold runs.

With ``--busy`` a CPU-bound process runs beside every registration (the budget must still hold).

Per registration: the verdict and how sure the gate was, registered-at seconds, the new class's
AP50 on the unseen instances, each old class's drop on them (its AP50 over the unseen old views
*and* the new object's other instances, against the champion's on the unseen old views alone:
an old class that fires on the new object loses what it loses in service), and the false
detections a picture between the new class and each old class (either called the other at
score >= ``evaluate.score_threshold``).

Outcomes (the definitions the docs quote):

- *fit for service*: no old class lost more than 2 points on the unseen instances, the new
  class reached ``registry.new_class_min_ap50`` there, and the new class and no old class
  made more than 0.10 false detections a picture between them (the issue's goal for a
  confusable pair: AP50 does not see a new class that fires on every cup below the scores of
  its own views);
- *false refusal*: held back, but fit for service; *false promotion*: promoted, but an old
  class lost more than 2 points there, or the pair made more than 0.10 false detections a
  picture (a new class weak on its category's *other* instances is not one: the gate only has
  the captured instance; its AP50 there is reported on its own).

Each row also keeps ``one_name``: the unseen figures again after a class-agnostic NMS on the
same detections, the champion's the same way (a what-if of ``model.box_one_name_iou`` at IoU
0.5 and 0.7, without a second registration); and ``at_score``: at operating scores 0.5, 0.7 and
0.8, the worst pair's false detections a picture and each class's share of boxes found (a
what-if of ``evaluate.score_threshold``).

Prints the table and the headline figures; writes ``benchmarks/results/first_try[_TAG].json``.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import ETH80, RESULTS, newest_summary, set_params, timed_run, write_result
from benchmarks.services import OBJREG, start_worker

ETH80_CLASSES = ("apple", "car", "cow", "cup", "pear")
TRAIN_INSTANCES, GATE_INSTANCE, UNSEEN_INSTANCE, CAPTURED_INSTANCE = (1, 2, 3), 4, 5, 1
SIM_KINDS = ("pear", "orange", "plum", "kiwi", "ficus")
SIM_CAPTURE_SEED = 11
SIM_UNSEEN_PER_CLASS = 40
FIT_MAX_DROP = 0.02  # an old class losing more than this on the unseen instances: not fit
FIT_MAX_CROSS = 0.10  # more false detections a picture between the new class and an old one: not fit
# The plain recipe: the same detector fine-tuned for the same seconds on the new views and ~60
# replayed pictures (15 of each of the 4-5 old classes, at random), none of objreg's extras.
PLAIN = ["learn.freeze=none", "learn.freeze_bn_stats=false", "learn.keep_old_rows=false",
         "learn.replay_selection=random", "learn.replay_per_class=15",
         "learn.confused_replay_repeats=1", "learn.new_class_init=random", "learn.feature_cache='off'",
         "learn.repair_share=0"]


@dataclass
class Case:
    """One new object on one base: where the base is, what is captured, what is unseen."""

    name: str  # eth80:cup, sim:pear
    label: str
    base: Path
    captures: list[Path]
    truth: Any = None  # manifest-like rows of the unseen pictures
    root: Path | None = None  # where their files are
    champion: dict = field(default_factory=dict)  # the base champion's AP50s on the unseen old views
    champion_one_name: dict = field(default_factory=dict)  # the same after one_name_a_box


def eth80_rows(classes: tuple[str, ...], instances: tuple[int, ...]):
    """``boxes.csv`` rows of ``classes`` x ``instances``: positions 1-5 of each class's
    instances in numeric order (car has car1, car2, car3, car5, car11: position 4 is car5)."""
    import pandas as pd

    boxes = pd.read_csv(ETH80 / "boxes.csv")
    number = boxes["instance"].str.extract(r"(\d+)$")[0].astype(int)
    position = number.groupby(boxes["category"]).rank(method="dense").astype(int)
    return boxes[boxes["category"].isin(classes) & position.isin(instances)]


def eth80_instance(label: str, position: int) -> str:
    """The folder name of ``label``'s instance at ``position`` (see :func:`eth80_rows`)."""
    return str(eth80_rows((label,), (position,))["instance"].iloc[0])


def truth_of(rows, root: Path):
    """Manifest-like truth of ``boxes.csv`` rows, with each file's sha256 (the body-map cache's key)."""
    import pandas as pd

    from ml.dataset.schema import COLUMNS

    sha = [hashlib.sha256((root / image).read_bytes()).hexdigest() for image in rows["image"]]
    return pd.DataFrame({
        "image": rows["image"].to_numpy(), "sha256": sha, "width": rows["width"].to_numpy(),
        "height": rows["height"].to_numpy(), "class_name": rows["category"].to_numpy(), "class_id": 0,
        "role": "known", "x1": rows["xmin"].to_numpy(), "y1": rows["ymin"].to_numpy(),
        "x2": rows["xmax"].to_numpy(), "y2": rows["ymax"].to_numpy(), "box_source": "mask",
        "flags": "", "split": "test", "session": "eth80", "added_at": ""})[list(COLUMNS)]


def ensure_eth80_base(ws: Path, old: tuple[str, ...], budget: float) -> None:
    """``objreg init --no-seed``, instances 1-3 of ``old`` as train and instance 4 as test
    (``objreg data import``), ``objreg train-base``; kept when ``ws`` has a champion."""
    from benchmarks.learn_object import _eth80_coco, _has_champion

    if _has_champion(ws):
        return
    if ws.exists():
        shutil.rmtree(ws)
    timed_run([OBJREG, "init", "--no-seed", str(ws)])
    for split, instances in (("train", TRAIN_INSTANCES), ("test", (GATE_INSTANCE,))):
        coco = _eth80_coco(eth80_rows(old, instances), ws.parent / f"{ws.name}-{split}.json")
        timed_run([OBJREG, "data", "import", str(coco), "--format", "coco", "--split", split,
                   "--session", f"eth80-{split}", "-w", str(ws)])
    timed_run([OBJREG, "train-base", "--time-budget", str(budget), "-w", str(ws)])


# in a base's .objreg/: its speeds, quiet (-3: 2-thread RoIAlign; -4: the negatives' maps primed)
SPEEDS_MEASURED = "bench-speeds-measured-4"


def measure_speeds(base: Path) -> None:
    """The base's judging speeds measured again, once, on the quiet machine: priming measures
    them inside base training, and a neighbour there (another job) makes every registration's
    budget keep too much for judging. As priming does: one image's body maps (timed on 8 gate
    images), then a judgement of the gate rehearsed (:func:`ml.learn.prime.measure_judging_speed`).
    And the replay's body maps stored as priming stores them now (:func:`ml.learn.prime.warm_replay_maps`),
    for a base primed by older code."""
    if (base / ".objreg" / SPEEDS_MEASURED).is_file():
        return
    from ml.dataset.versioning import DataRepo
    from ml.detector.checkpoint import load_checkpoint
    from ml.learn import registration_gate_images
    from ml.learn.cached_features import feature_store
    from ml.learn.prime import measure_judging_speed, warm_replay_maps
    from ml.learn.replay import ReplayMemory
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect
    from ml.workspace import Workspace
    from tasks.learn import prediction_cache

    ws = Workspace(base)
    params = ws.load_params()
    path, version = resolve_checkpoint("champion", ws, connect(ws.mlflow_tracking_uri(params)),
                                       params.detector_model)
    started = time.perf_counter()
    model = load_checkpoint(path)
    load_s = time.perf_counter() - started
    repo = DataRepo(ws, params.workspace)
    manifest = repo.manifest()
    gate = registration_gate_images(manifest, repo.classes().names, params.learn.old_eval_max_images,
                                    params.learn.unknown_eval_max_images)
    body_s = _body_seconds(model, manifest, gate, ws.data_dir)
    store = feature_store(model, params.learn, ws.feature_cache_dir)
    if store is not None:
        memory = ReplayMemory.load(ws.replay_memory_file)
        warm_replay_maps(store, manifest, {c: memory.images(c) for c in memory.entries}, ws.data_dir,
                         params.train.hflip)
    judge_s = measure_judging_speed(model, manifest, gate, ws.data_dir, params.evaluate,
                                    prediction_cache(ws, params.detector_model, str(version.version)),
                                    store, ws.state_dir, load_s, body_s)
    marker = base / ".objreg" / SPEEDS_MEASURED
    marker.write_text(f"judge {judge_s:.2f} s, body maps {body_s:.3f} s/image\n")
    print(f"  {base.name}: judging speeds measured again: judge {judge_s:.2f} s on {len(gate)} images, "
          f"body maps {body_s:.3f} s an image", flush=True)


def _body_seconds(model, manifest, gate: list[str], data_root: Path) -> float:
    """Seconds of one image's body maps (what a judge pays for an uncached view), timed as
    priming times them (:func:`ml.learn.prime.body_map_seconds`): 8 gate images into a store of
    their own, after 2 that pay the first calls."""
    import tempfile

    from ml.detector.feature_cache import FeatureStore
    from ml.learn.cached_features import sha_of
    from ml.learn.prime import body_map_seconds

    paths = {sha: data_root / image for image, sha in sha_of(manifest, gate[:10]).items()}
    with tempfile.TemporaryDirectory() as folder:
        store = FeatureStore(model, Path(folder))
        store.warm(dict(list(paths.items())[:2]))
        return body_map_seconds(store, dict(list(paths.items())[2:])) or 0.0


def eth80_case(root: Path, label: str, budget: float) -> Case:
    old = tuple(c for c in ETH80_CLASSES if c != label)
    base = root / f"eth80-no-{label}"
    ensure_eth80_base(base, old, budget)
    measure_speeds(base)
    unseen = [*((c, UNSEEN_INSTANCE) for c in old),
              *((label, n) for n in range(1, 6) if n != CAPTURED_INSTANCE)]
    import pandas as pd

    rows = pd.concat([eth80_rows((c,), (n,)) for c, n in unseen])
    return Case(f"eth80:{label}", label, base, [ETH80 / label / eth80_instance(label, CAPTURED_INSTANCE)],
                truth_of(rows, ETH80), ETH80)


def sim_case(root: Path, kind: str, budget: float) -> Case:
    from benchmarks.learn_object import capture, ensure_base, fresh_scenes
    from ml.workspace import Workspace

    base = root / "sim"
    ensure_base(base, budget)
    measure_speeds(base)
    folder = capture(base, kind, seed=SIM_CAPTURE_SEED)
    classes = [*Workspace(base).load_params().seed.classes, kind]
    truth, scenes = fresh_scenes(base, classes, SIM_UNSEEN_PER_CLASS)
    truth = truth.copy()
    truth["sha256"] = [hashlib.sha256((scenes / i).read_bytes()).hexdigest() for i in truth["image"]]
    return Case(f"sim:{kind}", kind, base, [folder / "front", folder / "back"], truth, scenes)


# -- one registration -------------------------------------------------------------------------
def copy_base(case: Case, mode: str, seed: int, tag: str) -> Path:
    """A fresh copy of the case's base workspace (its own folder: MLflow keeps a path's sqlite
    connection, so a store copied anew under a reused path would still read as the old one)."""
    out = case.base.with_name(f"{case.base.name}-{case.label}-{mode}-s{seed}{tag}")
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(case.base, out, symlinks=True, ignore=shutil.ignore_patterns("worker.json"))
    return out


# What a registration reads: the copy gets this code's defaults for them (the base keeps the
# model and train sections it was trained with), then the overrides.
REGISTRATION_SECTIONS = ("learn", "registry", "evaluate", "label", "ingest", "loss", "export")


def registration_params(ws: Path, overrides: list[str]) -> None:
    """The copy's params.yaml: :data:`REGISTRATION_SECTIONS` at the defaults of the code that
    runs, then ``section.key=value`` items (values parsed as YAML)."""
    from ml.config import Params

    defaults = Params().model_dump()
    set_params(ws, overrides, {section: defaults[section] for section in REGISTRATION_SECTIONS})


def _ensure_probe(ws: Path) -> None:
    """A base primed before the judging speeds carried a machine probe gets one taken now, on
    the quiet machine (what priming saves today), so that a busy registration can tell."""
    import json

    from ml.learn.budget import JUDGE_SPEED_FILE, machine_probe_s

    path = ws / ".objreg" / JUDGE_SPEED_FILE
    if path.is_file():
        saved = json.loads(path.read_text())
        if "probe_s" not in saved:
            path.write_text(json.dumps({**saved, "probe_s": round(machine_probe_s(), 6)}))


def _busy() -> subprocess.Popen:
    """A CPU-bound neighbour: one core spinning in pure Python until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def register(case: Case, mode: str, seed: int, extra: list[str], busy: bool, tag: str) -> dict[str, Any]:
    """One ``objreg learn`` of ``case`` in ``mode`` from a fresh copy: its summary and wall, or,
    for a registration that failed (say, its budget left nothing to train), the error line."""
    ws = copy_base(case, mode, seed, tag)
    registration_params(ws, [f"train.seed={seed}", *(PLAIN if mode == "plain" else []), *extra])
    if busy:
        _ensure_probe(ws)
    worker = start_worker(ws, ws.with_name(f"{ws.name}.worker.log")) if mode == "warm" else None
    neighbour = _busy() if busy else None
    back = ["--captures-back", str(case.captures[1])] if len(case.captures) > 1 else []
    started = time.perf_counter()
    try:
        done = subprocess.run([OBJREG, "learn", "--label", case.label, "--captures", str(case.captures[0]),
                               *back, "-w", str(ws)], stderr=subprocess.PIPE, text=True, timeout=3600)
    finally:
        for process in (neighbour, worker):
            if process is not None:
                process.send_signal(signal.SIGTERM)
                process.wait(timeout=120)
    wall = round(time.perf_counter() - started, 1)
    if done.returncode:
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        return {"workspace": ws, "wall_s": wall, "error": lines[-1] if lines else f"exit {done.returncode}"}
    return {"workspace": ws, "wall_s": wall, "summary": newest_summary(ws, case.label)}


# -- judged on what no model saw --------------------------------------------------------------
def _predict(model, truth, root: Path, features_dir: Path, images=None) -> dict:
    """``model``'s detections on the unseen pictures (its body's maps cached in ``features_dir``)."""
    from ml.detector.feature_cache import FeatureSource, FeatureStore
    from ml.learn.cached_features import sha_of
    from ml.learn.judge import predictions_on, records_for

    images = sorted(set(truth["image"])) if images is None else images
    records = records_for(truth, images, model.classes)
    source = FeatureSource(FeatureStore(model, features_dir, 4096.0), sha_of(truth))
    predictions, _ = predictions_on(model, records, root, 4, features=source)
    return predictions


def _ap50(model_classes, truth, images, predictions) -> dict[str, float]:
    from ml.config import EvaluateParams
    from ml.evaluation import evaluate_predictions
    from ml.learn.judge import _targets, records_for

    records = records_for(truth, images, model_classes)
    report = evaluate_predictions([predictions[r.image] for r in records], _targets(records),
                                  model_classes, backend=EvaluateParams().backend, ap50_95=False)
    return {str(r["class"]): float(r["ap50"]) for _, r in report.per_class.iterrows()}


def cross_detections(truth, predictions, classes: list[str], new: str, score: float) -> dict[str, float]:
    """Old class -> false detections a picture between it and ``new``: detections of one at
    ``score`` or above on a box of the other (IoU >= 0.5), over the pictures showing either."""
    import torch
    from torchvision.ops import box_iou

    out = {}
    by_image = {image: rows for image, rows in truth.groupby("image")}
    for old in (c for c in classes if c != new):
        pair, count, pictures = {new, old}, 0, 0
        for image, rows in by_image.items():
            rows = rows[rows["class_name"].isin(pair)]
            if not len(rows):
                continue
            pictures += 1
            p = predictions[image]
            keep = p["scores"] >= score
            names = [classes[int(i) - 1] for i in p["labels"][keep]]
            gt = torch.as_tensor(rows[["x1", "y1", "x2", "y2"]].to_numpy(float), dtype=torch.float32)
            iou = box_iou(p["boxes"][keep], gt) if len(names) else torch.zeros(0, len(rows))
            for d, name in enumerate(names):
                if name not in pair:
                    continue
                hit = [rows["class_name"].iloc[g] for g in range(len(rows)) if iou[d, g] >= 0.5]
                if hit and name not in hit:
                    count += 1
        out[old] = round(count / max(pictures, 1), 3)
    return out


def recall_at(truth, predictions, classes: list[str], score: float) -> dict[str, float]:
    """Class -> the share of its boxes found at the operating ``score``: a detection of that
    class at ``score`` or above with IoU >= 0.5 (what a robot acting on that score picks up)."""
    import torch
    from torchvision.ops import box_iou

    found = {c: [0, 0] for c in classes}
    for image, rows in truth.groupby("image"):
        p = predictions[image]
        keep = p["scores"] >= score
        boxes, names = p["boxes"][keep], [classes[int(i) - 1] for i in p["labels"][keep]]
        gt = torch.as_tensor(rows[["x1", "y1", "x2", "y2"]].to_numpy(float), dtype=torch.float32)
        iou = box_iou(gt, boxes) if len(names) else torch.zeros(len(rows), 0)
        for g, name in enumerate(rows["class_name"]):
            if name in found:
                found[name][1] += 1
                found[name][0] += any(iou[g, d] >= 0.5 and names[d] == name for d in range(len(names)))
    return {c: round(hit / total, 4) for c, (hit, total) in found.items() if total}


SCORES_WHAT_IF = (0.5, 0.7, 0.8)  # the what-if: the same detections, another operating score


def score_what_if(case: Case, classes: list[str], predictions: dict) -> dict[str, dict[str, float]]:
    """At each of :data:`SCORES_WHAT_IF`: the worst pair's false detections a picture (as
    ``cross_worst``), the new class's recall and the lowest old-class recall, on the unseen
    pictures (a what-if of ``evaluate.score_threshold``, without a second registration)."""
    out = {}
    for score in SCORES_WHAT_IF:
        recall = recall_at(case.truth, predictions, classes, score)
        cross = cross_detections(case.truth, predictions, classes, case.label, score)
        out[str(score)] = {"cross_worst": max(cross.values()), "new_recall": recall.get(case.label),
                           "old_recall_min": min(v for c, v in recall.items() if c != case.label)}
    return out


ONE_NAME_IOUS = (0.5, 0.7)  # the what-if: detections of other classes overlapping this much, one kept


def one_name_a_box(predictions: dict, iou: float) -> dict:
    """The detections as a class-agnostic NMS (``torchvision.ops.nms`` at ``iou``) after the
    per-class one would leave them: one name an object, the highest-scoring. A what-if the
    benchmark reports beside the model's own output (``one_name``)."""
    from torchvision.ops import nms

    out = {}
    for image, p in predictions.items():
        keep = nms(p["boxes"], p["scores"], iou)
        out[image] = {k: v[keep] for k, v in p.items() if k in ("boxes", "scores", "labels")}
    return out


def _unseen_figures(case: Case, classes: list[str], predictions: dict, champion: dict[str, float]
                    ) -> dict[str, Any]:
    from ml.config import EvaluateParams

    truth = case.truth
    after = _ap50(classes, truth, sorted(set(truth["image"])), predictions)
    drops = {c: round(champion[c] - after[c], 4) for c in classes if c != case.label}
    cross = cross_detections(truth, predictions, classes, case.label, EvaluateParams().score_threshold)
    return {"new_ap50": round(after[case.label], 4), "drops": drops, "cross": cross}


def judge_unseen(case: Case, registered: dict[str, Any], features_dir: Path) -> dict[str, Any]:
    """The registered version against the base champion on the unseen pictures (see the module
    docstring for how an old class's drop is counted)."""
    from ml.registry import load_model
    from ml.tracking import connect
    from ml.workspace import Workspace

    ws = Workspace(registered["workspace"])
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    summary = registered["summary"]
    candidate = load_model(str(summary["registered"]["version"]), ws, client, params.detector_model)
    truth, classes = case.truth, list(candidate.classes)
    old_images = sorted(set(truth["image"]) - set(truth.loc[truth["class_name"] == case.label, "image"]))
    if not case.champion:
        champion = load_model(str(summary["champion"]["version"]), ws, client, params.detector_model)
        before = _predict(champion, truth, case.root, features_dir, old_images)
        case.champion = _ap50(champion.classes, truth, old_images, before)
        case.champion_one_name = {iou: _ap50(champion.classes, truth, old_images,
                                             one_name_a_box(before, iou)) for iou in ONE_NAME_IOUS}
    predictions = _predict(candidate, truth, case.root, features_dir)
    raw = _unseen_figures(case, classes, predictions, case.champion)
    one = {iou: _unseen_figures(case, classes, one_name_a_box(predictions, iou), case.champion_one_name[iou])
           for iou in ONE_NAME_IOUS}
    drops, cross = raw["drops"], raw["cross"]
    worst = max(drops, key=drops.get)
    mistaken = (summary.get("training") or {}).get("mistaken_for") or {}
    taken_for = max(mistaken, key=mistaken.get) if mistaken else max(cross, key=cross.get)
    return {"unseen_new_ap50": raw["new_ap50"], "unseen_drops": drops,
            "unseen_worst_old_drop": drops[worst], "unseen_worst_old_class": worst,
            "unseen_champion_ap50": case.champion, "cross_per_picture": cross, "taken_for": taken_for,
            "one_name": {str(iou): {"unseen_new_ap50": f["new_ap50"],
                                    "unseen_worst_old_drop": max(f["drops"].values()),
                                    "cross_worst": max(f["cross"].values()), "cross_per_picture": f["cross"]}
                         for iou, f in one.items()},
            "cross_taken_for": cross[taken_for], "cross_worst": max(cross.values()),
            "at_score": score_what_if(case, classes, predictions)}


# -- the table --------------------------------------------------------------------------------
def outcome(row: dict[str, Any], new_min: float) -> dict[str, bool]:
    old_kept = row["unseen_worst_old_drop"] <= FIT_MAX_DROP and row["cross_worst"] <= FIT_MAX_CROSS
    fit = old_kept and row["unseen_new_ap50"] >= new_min
    promoted = row["promoted"]
    return {"fit": fit, "false_refusal": not promoted and fit,
            "false_promotion": promoted and not old_kept}


def row_of(case: Case, mode: str, seed: int, registered: dict[str, Any], unseen: dict[str, Any],
           new_min: float) -> dict[str, Any]:
    s = registered["summary"]
    training = s.get("training", {})
    row = {"case": case.name, "mode": mode, "seed": seed, "wall_s": registered["wall_s"],
           "registered_at_s": s["registered_at_s"], "budget_s": s["time_budget_s"],
           "promoted": bool(s["promoted"]), "alias": s["registered"]["alias"], "gate": s["gate"],
           "certainty": (s.get("verdict") or {}).get("certainty"),
           "advice": (s.get("verdict") or {}).get("advice"),
           "passes": len(s.get("passes") or []) or 1,
           "gate_new_ap50": s.get("new_ap50"), "gate_worst_old_drop": s.get("worst_old_drop"),
           "steps": training.get("steps"), "train_s": training.get("seconds"),
           "stages_s": s.get("stages_s"), "load_factor": s.get("load_factor"),
           "slowdown": s.get("slowdown"), "train_slowdown": training.get("slowdown"),
           "busy_reserve_s": training.get("busy_reserve_s"), "train_load": training.get("load"),
           "before_training_s": training.get("before_training_s"),
           # for weighing other gate rules afterwards: the gate's table and each class's spread
           "gate_table": s.get("table"), "spread": s.get("spread"), "confusions": s.get("confusions"),
           "margins": s.get("margins"), **unseen}
    return {**row, **outcome(row, new_min)}


def table(rows: list[dict[str, Any]]) -> str:
    failed = [r for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    lines = ["| case | mode | seed | verdict (sure) | passes | registered at s / budget | gate: new AP50, "
             "worst old drop | unseen: new AP50 | worst old drop (class) | false det./picture with the "
             "class taken for; worst | outcome |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        what = ("false promotion" if r["false_promotion"] else "false refusal" if r["false_refusal"]
                else "promoted; new class weak unseen" if r["promoted"] and not r["fit"] else "right")
        sure = f" ({r['certainty']:.0%})" if r.get("certainty") is not None else ""
        lines.append(
            f"| {r['case']} | {r['mode']} | {r['seed']} | {r['alias']}{sure} | {r['passes']} | "
            f"{r['registered_at_s']:.1f} / {r['budget_s']:.0f} | {r['gate_new_ap50']:.3f}, "
            f"{100 * r['gate_worst_old_drop']:+.1f} | {r['unseen_new_ap50']:.3f} | "
            f"{100 * r['unseen_worst_old_drop']:+.1f} ({r['unseen_worst_old_class']}) | "
            f"{_cross_text(r)} | {what} |")
    lines += [f"| {r['case']} | {r['mode']} | {r['seed']} | failed: {r['error']} |||||||" for r in failed]
    return "\n".join(lines)


def _cross_text(row: dict[str, Any]) -> str:
    """The false detections a picture with the class the new one was taken for, and with the
    worst pair where that is another class (the fit rule reads the worst)."""
    cross = row["cross_per_picture"]
    worst = max(cross, key=cross.get)
    text = f"{row['cross_taken_for']:.2f} ({row['taken_for']})"
    return text if worst == row["taken_for"] else f"{text}; {cross[worst]:.2f} ({worst})"


def headline(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per mode: promoted on the first try, false refusals and promotions, medians."""
    out = []
    for mode in dict.fromkeys(r["mode"] for r in rows):
        failed = sum("error" in r for r in rows if r["mode"] == mode)
        mine = [r for r in rows if r["mode"] == mode and "error" not in r]
        if not mine:
            out.append({"mode": mode, "registrations": failed, "failed": failed})
            continue
        over = [r["registered_at_s"] - r["budget_s"] for r in mine]
        out.append({
            "mode": mode, "registrations": len(mine) + failed, "failed": failed,
            "promoted": sum(r["promoted"] for r in mine),
            "fit_for_service": sum(r["fit"] for r in mine),
            "false_refusals": sum(r["false_refusal"] for r in mine),
            "false_promotions": sum(r["false_promotion"] for r in mine),
            "median_unseen_new_ap50": round(statistics.median(r["unseen_new_ap50"] for r in mine), 3),
            "median_unseen_worst_old_drop": round(statistics.median(r["unseen_worst_old_drop"]
                                                                    for r in mine), 4),
            "worst_unseen_old_drop": round(max(r["unseen_worst_old_drop"] for r in mine), 4),
            "median_cross_taken_for": round(statistics.median(r["cross_taken_for"] for r in mine), 3),
            "worst_cross": round(max(r["cross_worst"] for r in mine), 3),
            "median_registered_at_s": round(statistics.median(r["registered_at_s"] for r in mine), 1),
            "most_over_budget_s": round(max(over), 1),
            "within_budget": sum(o <= 0 for o in over),
            **_one_name_headline(mine), **_score_headline(mine)})
    return out


def _score_headline(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The what-if of another operating score (``score_what_if``) over the rows that recorded
    it: per score, the rows whose worst pair stays within the fit bar, and medians."""
    rows = [r for r in rows if r.get("at_score")]
    out = {}
    for score in SCORES_WHAT_IF if rows else ():
        figures = [r["at_score"][str(score)] for r in rows]
        out[str(score)] = {
            "registrations": len(rows),
            "pair_within": sum(f["cross_worst"] <= FIT_MAX_CROSS for f in figures),
            "median_cross_worst": round(statistics.median(f["cross_worst"] for f in figures), 3),
            "median_new_recall": round(statistics.median(f["new_recall"] for f in figures), 3),
            "median_old_recall_min": round(statistics.median(f["old_recall_min"] for f in figures), 3)}
    return {"at_score": out} if out else {}


def _one_name_headline(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The what-if of one name a box (``one_name_a_box``) over the rows that recorded it: how
    many would be fit for service, and the false detections a picture (median / worst)."""
    from ml.config import RegistryParams

    rows = [r for r in rows if r.get("one_name")]
    out = {}
    for iou in ONE_NAME_IOUS if rows else ():
        figures = [r["one_name"][str(iou)] for r in rows]
        fit = [outcome({**f, "promoted": True}, RegistryParams().new_class_min_ap50)["fit"] for f in figures]
        cross = [f["cross_worst"] for f in figures]
        drop = [f["unseen_worst_old_drop"] for f in figures]
        out[str(iou)] = {"registrations": len(rows), "fit_for_service": sum(fit),
                         "median_unseen_worst_old_drop": round(statistics.median(drop), 4),
                         "median_cross_worst": round(statistics.median(cross), 3),
                         "worst_cross": round(max(cross), 3)}
    return {"one_name": out} if out else {}


def headline_table(summary: list[dict[str, Any]]) -> str:
    lines = ["| mode | promoted first try | fit for service | false refusals | false promotions | "
             "unseen new AP50 (median) | worst old drop median / worst | false det./picture median "
             "/ worst | registered at s (median) | within budget |", "|---" * 10 + "|"]
    for h in summary:
        n = h["registrations"]
        if "promoted" not in h:
            lines.append(f"| {h['mode']} | 0 of {n} (all {n} failed) |||||||||")
            continue
        lines.append(
            f"| {h['mode']} | {h['promoted']} of {n} | {h['fit_for_service']} of {n} | "
            f"{h['false_refusals']} | {h['false_promotions']} | {h['median_unseen_new_ap50']:.3f} | "
            f"{100 * h['median_unseen_worst_old_drop']:.1f} / {100 * h['worst_unseen_old_drop']:.1f} | "
            f"{h['median_cross_taken_for']:.2f} / {h['worst_cross']:.2f} | "
            f"{h['median_registered_at_s']:.1f} | {h['within_budget']} of {n} |")
    one = [(h["mode"], iou, f) for h in summary for iou, f in (h.get("one_name") or {}).items()]
    if one:
        lines += ["", "What if one name a box (a class-agnostic NMS after the model's own, on the "
                  "same detections; the champion's the same way):", "",
                  "| mode | IoU | fit for service | worst old drop (median) | false det./picture worst "
                  "pair: median / worst |", "|---|---|---|---|---|"]
        lines += [f"| {mode} | {iou} | {f['fit_for_service']} of {f['registrations']} | "
                  f"{100 * f['median_unseen_worst_old_drop']:.1f} | "
                  f"{f['median_cross_worst']:.2f} / {f['worst_cross']:.2f} |" for mode, iou, f in one]
    scores = [(h["mode"], score, f) for h in summary for score, f in (h.get("at_score") or {}).items()]
    if scores:
        lines += ["", "What if another operating score (the same detections on the unseen pictures):", "",
                  "| mode | score | worst pair within 0.10 a picture | false det./picture worst pair "
                  "(median) | new class recall (median) | lowest old-class recall (median) |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {mode} | {score} | {f['pair_within']} of {f['registrations']} | "
                  f"{f['median_cross_worst']:.2f} | {f['median_new_recall']:.3f} | "
                  f"{f['median_old_recall_min']:.3f} |" for mode, score, f in scores]
    return "\n".join(lines)


def _plain_seconds(rows: list[dict[str, Any]], case: str, seed: int) -> list[str]:
    """The plain recipe's overrides: the training seconds of the cold run of ``case`` and
    ``seed`` (30 s without one), and a budget that does not bind."""
    cold = [r for r in rows if r["case"] == case and r["mode"] == "cold" and r["seed"] == seed
            and r.get("train_s")]
    seconds = cold[-1]["train_s"] if cold else 30.0
    return [f"learn.max_train_s={seconds}", "learn.time_budget_s=600"]


def _recorded_cold(path: Path | None) -> list[dict[str, Any]]:
    """The cold rows of a recorded first_try result (none without ``path``)."""
    if path is None:
        return []
    import json

    if not path.is_file():
        raise SystemExit(f"--cold-from: {path} is not a file")
    return [r for r in json.loads(path.read_text()).get("rows", []) if r.get("mode") == "cold"]


QUANTILE_OF = {0.8: ("q20", "q80"), 0.9: ("q10", "q90"), 0.95: ("q5", "q95")}


def reweigh(rows: list[dict[str, Any]], max_drop: float, confidence: float, max_confused: float | None,
            new_min: float) -> dict[str, Any]:
    """The verdicts another gate rule gives the recorded registrations (their first judgement's
    table, spread and confusions; only where no second pass ran), and how they fare on the
    unseen instances: promoted, false refusals, false promotions."""
    import pandas as pd

    from ml.config import RegistryParams
    from ml.gates import learn_gate

    gates = RegistryParams(max_old_class_drop=max_drop, gate_confidence=confidence,
                           new_class_min_ap50=new_min, max_confused_share=max_confused or 1.0)
    low_q, high_q = QUANTILE_OF[confidence]
    judged = [r for r in rows if "error" not in r and r.get("passes", 1) == 1 and r.get("spread")]
    out = {"rule": f"drop {max_drop:g}, confidence {confidence:g}, confused "
                   f"{'-' if max_confused is None else f'{max_confused:g}'}",
           "registrations": len(judged), "promoted": 0, "false_refusals": 0, "false_promotions": 0}
    for r in judged:
        table = pd.DataFrame(r["gate_table"])
        spread = r["spread"]
        table["ci_low"] = [spread.get(c, {}).get(low_q) for c in table["class"]]
        table["ci_high"] = [spread.get(c, {}).get(high_q) for c in table["class"]]
        passed = learn_gate(table, gates, confusions=r.get("confusions") or ()).passed
        fit = outcome({**r, "promoted": passed}, new_min)
        out["promoted"] += passed
        out["false_refusals"] += fit["false_refusal"]
        out["false_promotions"] += fit["false_promotion"]
    return out


def reweigh_table(rows: list[dict[str, Any]], new_min: float) -> str:
    lines = ["| gate rule (allowed drop, confidence, confused share) | promoted | false refusals | "
             "false promotions |", "|---|---|---|---|"]
    for drop in (0.02, 0.05):
        for confidence in (0.8, 0.9, 0.95):
            for confused in (None, 0.1):
                w = reweigh(rows, drop, confidence, confused, new_min)
                lines.append(f"| {w['rule']} | {w['promoted']} of {w['registrations']} | "
                             f"{w['false_refusals']} | {w['false_promotions']} |")
    return "\n".join(lines)


def _names(text: str, allowed: tuple[str, ...], flag: str) -> list[str]:
    names = [n for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in allowed]
    if bad:
        raise SystemExit(f"{flag}: {', '.join(bad)} not among {', '.join(allowed)}")
    return names


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/objreg-first-try"))
    parser.add_argument("--eth80", default=",".join(ETH80_CLASSES),
                        help="ETH-80 classes learned in turn on a base of the others ('' for none).")
    parser.add_argument("--sim", default=",".join(SIM_KINDS), help="Simulated kinds ('' for none).")
    parser.add_argument("--seeds", default="0,1,2", help="train.seed of the cold and warm runs.")
    parser.add_argument("--plain-seeds", default="0", help="train.seed of the plain recipe's runs.")
    parser.add_argument("--modes", default="cold,warm,plain")
    parser.add_argument("--base-budget", type=float, default=300.0, help="ETH-80 bases' train-base s.")
    parser.add_argument("--sim-base-budget", type=float, default=150.0)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="A params override for every registration (repeatable).")
    parser.add_argument("--cold-budget", type=float, default=None,
                        help="learn.time_budget_s of the cold and plain runs (default: params').")
    parser.add_argument("--warm-budget", type=float, default=None,
                        help="learn.warm_time_budget_s of the warm runs (default: params').")
    parser.add_argument("--busy", action="store_true", help="A CPU-bound process beside each one.")
    parser.add_argument("--tag", default="", help="Suffix of the result file and the copies.")
    parser.add_argument("--cold-from", type=Path, default=None, metavar="RESULT_JSON",
                        help="The cold runs' training seconds for the plain recipe from a recorded "
                        "first_try result (otherwise from this run's cold rows).")
    parser.add_argument("--reweigh", type=Path, default=None, metavar="RESULT_JSON",
                        help="Run nothing: the verdicts other gate rules give the registrations "
                        "recorded in RESULT_JSON (a first_try result).")
    args = parser.parse_args(argv)
    if args.reweigh is not None:
        import json

        from ml.config import RegistryParams

        new_min = RegistryParams().new_class_min_ap50
        recorded = [r if "error" in r else {**r, **outcome(r, new_min)}  # today's definitions
                    for r in json.loads(args.reweigh.read_text())["rows"]]
        print(table(recorded) + "\n\n" + headline_table(headline(recorded)) + "\n\n"
              + reweigh_table(recorded, new_min))
        return {"rows": recorded}
    modes = _names(args.modes, ("cold", "warm", "plain"), "--modes")
    eth80 = _names(args.eth80, ETH80_CLASSES, "--eth80")
    if eth80 and not (ETH80 / "boxes.csv").is_file():
        print(f"skipped ETH-80: {ETH80} is absent", flush=True)
        eth80 = []
    from ml.sim import KNOWN_KINDS

    sim = _names(args.sim, tuple(KNOWN_KINDS), "--sim")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    plain_seeds = [int(s) for s in args.plain_seeds.split(",") if s.strip()]
    root = args.root.resolve()
    root.mkdir(parents=True, exist_ok=True)
    tag = f"-{args.tag}" if args.tag else ""
    from ml.config import RegistryParams

    new_min = RegistryParams().new_class_min_ap50
    budgets = [*([f"learn.time_budget_s={args.cold_budget}"] if args.cold_budget else []),
               *([f"learn.warm_time_budget_s={args.warm_budget}"] if args.warm_budget else [])]
    rows: list[dict[str, Any]] = []
    recorded_cold = _recorded_cold(args.cold_from)
    result_path = RESULTS / f"first_try{tag.replace('-', '_')}.json"
    cases = [("eth80", c) for c in eth80] + [("sim", k) for k in sim]
    for data, label in cases:
        case = eth80_case(root, label, args.base_budget) if data == "eth80" \
            else sim_case(root, label, args.sim_base_budget)
        for mode in modes:
            for seed in plain_seeds if mode == "plain" else seeds:
                print(f"== {case.name} {mode} seed {seed}", flush=True)
                extra = [*budgets, *args.set]
                if mode == "plain":
                    extra += _plain_seconds(recorded_cold + rows, case.name, seed)
                registered = register(case, mode, seed, extra, args.busy, tag)
                if "error" in registered:
                    rows.append({"case": case.name, "mode": mode, "seed": seed, **registered,
                                 "workspace": str(registered["workspace"])})
                    print(f"   failed: {registered['error']}", flush=True)
                else:
                    unseen = judge_unseen(case, registered, root / "unseen-features")
                    rows.append(row_of(case, mode, seed, registered, unseen, new_min))
                shutil.rmtree(registered["workspace"], ignore_errors=True)  # GBs over a full run
                print(table(rows[-1:]), flush=True)
                write_result(result_path, {"root": str(root), "set": args.set, "busy": args.busy,
                                           "rows": rows, "headline": headline(rows)})
    summary = headline(rows)
    print("\n" + table(rows) + "\n\n" + headline_table(summary))
    print(f"wrote {result_path}")
    return {"rows": rows, "headline": summary}


if __name__ == "__main__":
    main()
