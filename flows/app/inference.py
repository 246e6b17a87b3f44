"""``objreg detect`` and ``objreg evaluate``: use a model; nothing in the workspace changes.

Plain functions rather than flows: they neither change nor version anything, and a person waiting
for detections should not wait for a Prefect server to start.
"""

from __future__ import annotations

from pathlib import Path

from ml.config import Params
from ml.dataset.ground_truth import read_ground_truth
from ml.dataset.versioning import DataRepo
from ml.evaluation import evaluate, predict, write_coco_detections
from ml.openset.rejection import describe_rule, edge_prediction, label_unknowns
from ml.registry import load_model
from ml.tracking import connect
from ml.workspace import Workspace

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def collect_images(paths: list[Path]) -> list[Path]:
    """Image files named directly or found (recursively) in the named folders, sorted."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            found += sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file():
            found.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    if not found:
        raise ValueError("no images found in " + ", ".join(str(p) for p in paths))
    return found


def _model(ws: Workspace, params: Params, ref: str):
    client = connect(ws.mlflow_tracking_uri(params))
    return load_model(ref, ws, client, params.detector_model)


def _unknown_summary(predictions: list[dict], rule: dict | None, mode: str, note: str | None) -> str:
    """What the unknown-object rule did, for the one-line summary (``note``: why it was not
    applied)."""
    if mode == "off":
        return "unknown objects: off"
    if rule is None:
        return f"unknown objects: {note or 'not checked (the model has no fitted unknown-object rule)'}"
    if mode == "drop":
        return f"unknown objects dropped ({describe_rule(rule)})"
    n = sum(int(p["unknown"].sum()) for p in predictions)
    return f"{n} reported as unknown ({describe_rule(rule)})"


def _finish(predictions: list[dict], files: list[Path], classes: list[str], out_file: Path,
            rule: dict | None, unknown: str, threshold: float, source: str,
            note: str | None = None) -> str:
    """Apply the unknown-object rule, write the COCO file, and say what was written."""
    predictions = [label_unknowns(p, rule, unknown) for p in predictions]
    write_coco_detections(predictions, [str(f) for f in files], classes, out_file)
    n = sum(len(p["labels"]) for p in predictions)
    return (f"{n} detections in {len(files)} images (score >= {threshold}{source}; "
            f"{_unknown_summary(predictions, rule, unknown, note)}) -> {out_file}")


def detect(ws: Workspace, params: Params, ref: str, images: list[Path], out_file: Path,
           score_threshold: float | None, unknown: str = "report") -> str:
    """Write COCO-format detections of ``images`` to ``out_file``; returns a one-line summary.

    ``unknown``: ``report`` writes a detection the model's fitted unknown-object rule calls
    unknown (``ml.openset.rejection``) as category ``unknown``, ``drop`` leaves it out, ``off``
    ignores the rule."""
    files = collect_images(images)
    model = _model(ws, params, ref)
    threshold = params.evaluate.score_threshold if score_threshold is None else score_threshold
    predictions = predict(model, files, threshold, batch_size=params.evaluate.batch_size)
    return _finish(predictions, files, model.classes, out_file, model.unknown_rejection, unknown,
                   threshold, "")


def detect_bundle(params: Params, bundle: Path, precision: str, images: list[Path], out_file: Path,
                  score_threshold: float | None, unknown: str = "report") -> str:
    """:func:`detect` with an FPGA export bundle run by the edge runtime (onnxruntime + numpy);
    the unknown-object rule comes from the bundle's manifest."""
    from ml.edge import EdgeDetector, read_rgb

    files = collect_images(images)
    edge = EdgeDetector(bundle, precision)
    threshold = params.evaluate.score_threshold if score_threshold is None else score_threshold
    predictions = [edge_prediction(edge.detect(read_rgb(f)), threshold) for f in files]
    return _finish(predictions, files, edge.classes, out_file, edge.unknown_rejection, unknown,
                   threshold, f", bundle {precision}", edge.unknown_note)


def evaluate_model(ws: Workspace, params: Params, ref: str, data: str) -> str:
    """The per-class table for a split of the workspace data, or a folder with ground_truth.csv."""
    model = _model(ws, params, ref)
    if data in ("train", "val", "test"):
        manifest, root, split = DataRepo(ws, params.workspace).manifest(), ws.data_dir, data
    else:
        folder = Path(data).expanduser().resolve()
        csv = folder if folder.suffix == ".csv" else folder / "ground_truth.csv"
        manifest, root, split = read_ground_truth(csv), csv.parent, "test"
    report = evaluate(model, manifest, root, params.evaluate, split=split)
    s = report.summary
    head = (f"mAP50 {s['map50']:.3f}  mAP50:95 {s['map50_95']:.3f}  "
            f"{s.get('ms_per_image', float('nan')):.0f} ms/image  ({int(s.get('n_images', 0))} images)")
    return head + "\n" + report.per_class.round(3).to_string(index=False)
