"""``objreg demo``: everything that exists, end to end, on the simulated cell.

init (git, DVC, MLflow, seed dataset) -> base training under ``demo.base_time_budget_s`` ->
a capture session of ``demo.new_object`` (a kind the base model never saw), learned through
the learn-object flow -> fresh simulated scenes with old and new objects -> detections + the
per-class table, and a picture of the detections to look at.
"""

from __future__ import annotations

import io
from pathlib import Path

from prefect import flow, get_run_logger

from flows.base_training import base_training
from flows.init_workspace import init_workspace
from ml.dataset.ground_truth import read_ground_truth
from ml.evaluation import detections_sheet, evaluate, predict
from ml.progress import progress_bar
from ml.redact import redact
from ml.registry import load_model
from ml.sim import capture_session, render_base_scenes
from ml.tracking import CHAMPION, connect
from ml.workspace import Workspace

PICTURE_TILES = 6


def _aliases(client, name: str, version: str) -> str:
    aliases = client.get_model_version(name, version).aliases
    return ", ".join(aliases) if aliases else "no alias"


def _learn_new_object(ws: Workspace, params, base: dict) -> tuple[str, str | None]:
    """Capture ``demo.new_object`` in the simulated cell and learn it: a report (or why not)
    and the version the registration made (None when skipped)."""
    if base["registered"]["alias"] != CHAMPION:
        return (f"learn {params.demo.new_object}: skipped, the base model did not pass its gate "
                f"({base['gate']}); train longer: objreg train-base --time-budget 900"), None
    from rich.console import Console

    from flows.learn_object import learn_object
    from flows.reports import result_table

    captures = ws.state_dir / "demo" / f"captures-{params.demo.new_object}"
    if not (captures / "front").is_dir():
        capture_session(captures, params.demo.new_object, params.sim, params.demo.seed)
    info = learn_object(workspace=str(ws.root), label=params.demo.new_object,
                        captures=str(captures / "front"), captures_back=str(captures / "back"))
    console = Console(width=110, record=True, file=io.StringIO())
    console.print(result_table(info))
    return console.export_text(), str(info["registered"]["version"])


@flow(name="demo")  # no log_prints: pycocotools' summary tables would flood the log
def demo(root: str) -> str:
    """Run the demo in workspace ``root``; returns the report for the CLI to print."""
    ws = Workspace(Path(root))
    get_run_logger().info(init_workspace(root))
    params = ws.load_params()
    info = base_training(root, time_budget_s=params.demo.base_time_budget_s,
                         min_map50=params.demo.base_min_map50)
    learned, version = _learn_new_object(ws, params, info)
    client = connect(ws.mlflow_tracking_uri(params))
    name = params.detector_model
    # the model that knows the new object, promoted or not: what the operator wants to see
    ref = version or CHAMPION
    model = load_model(ref, ws, client, name)
    which = f"v{ref} ({_aliases(client, name, ref)})" if version else CHAMPION
    scenes = ws.state_dir / "demo" / f"scenes-{params.demo.seed}-{'-'.join(model.classes)}"
    with progress_bar("render new scenes") as progress:
        truth = render_base_scenes(scenes, model.classes, params.demo.scenes_per_class, params.sim,
                                   params.demo.seed, progress=progress)
    with progress_bar("detect on new scenes") as progress:
        report = evaluate(model, read_ground_truth(scenes / "ground_truth.csv"), scenes,
                          params.evaluate, split="test", progress=progress)
    files = [scenes / f for f in list(dict.fromkeys(truth["file"]))[:PICTURE_TILES]]
    threshold = params.evaluate.score_threshold
    picture = detections_sheet(files, predict(model, files, threshold), model.classes,
                               ws.state_dir / "demo" / "detections.jpg", threshold, columns=3,
                               tile_width=480)
    s = report.summary
    text = "\n".join([
        f"base training: {info['training']['steps']} steps in {info['training']['seconds']} s, "
        f"registered v{info['registered']['version']} as {info['registered']['alias']}",
        learned,
        f"{which} on {truth['file'].nunique()} new simulated scenes: mAP50 {s['map50']:.3f}, "
        f"mAP50:95 {s['map50_95']:.3f}, {s['ms_per_image']:.0f} ms/image",
        report.per_class.round(3).to_string(index=False),
        f"detections drawn: {picture}",
        f"MLflow UI: mlflow ui --backend-store-uri {redact(ws.mlflow_tracking_uri(params))}",
    ])
    return text
