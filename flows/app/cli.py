"""``objreg``: the command line. It only parses arguments and calls flows.

Errors reach the user as one line on stderr and a non-zero exit (set ``OBJREG_DEBUG=1`` for the
traceback). Flow modules are imported inside the commands, *after* :func:`flows.app.runtime.activate`
has pointed Prefect at the workspace: Prefect reads its settings (home, server start timeout)
once, when it is first imported.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from flows.app.runtime import activate, one_line, quiet_console_tracebacks, require_lasting_prefect_server

if TYPE_CHECKING:
    from ml.learn.request import LearnRequest

app = typer.Typer(
    name="objreg",
    help="Teach an object detector a new object in about a minute, inside a robot cell.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
sim_app = typer.Typer(help="The simulated robot cell: base scenes and capture sessions.")
data_app = typer.Typer(help="The versioned dataset: import, export, status, history, checkout.")
app.add_typer(sim_app, name="sim", no_args_is_help=True)
app.add_typer(data_app, name="data", no_args_is_help=True)

out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)


WorkspaceOpt = Annotated[
    Path | None,
    typer.Option("--workspace", "-w", help="Workspace folder (default: $OBJREG_WORKSPACE or the "
                 "nearest folder upwards holding params.yaml)."),
]


# ---------------------------------------------------------------------------- workspace
@app.command()
def init(
    path: Annotated[Path | None, typer.Argument(help="Folder to make a workspace (default: the "
                                                "current workspace, else the current folder).")] = None,
    no_seed: Annotated[bool, typer.Option("--no-seed", help="Leave data/ empty instead of "
                                          "rendering the simulated seed dataset (real data "
                                          "follows with objreg data import).")] = False,
) -> None:
    """Create whatever is missing: params.yaml, git + DVC, the remote, MLflow DB, seed dataset."""
    from flows.app.runtime import prepare_folder

    root = prepare_folder(path)
    activate(root)  # before Prefect is imported: it reads PREFECT_HOME & co. once
    from flows.init_workspace import init_workspace

    summary = init_workspace(str(root), seed=not no_seed)
    out.print(summary)


# ---------------------------------------------------------------------------- simulator
@sim_app.command("base")
def sim_base(
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder to write scenes into.")],
    classes: Annotated[str | None, typer.Option(
        help="Comma-separated kinds (default: seed.classes).")] = None,
    instances: Annotated[int | None, typer.Option(help="Instances per class (default: seed).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    workspace: WorkspaceOpt = None,
) -> None:
    """Render base scenes (1-4 objects each) with their true boxes."""
    _, params = activate(workspace)
    from flows.app.simulate import simulate_base

    names = classes.split(",") if classes else list(params.seed.classes)
    result = simulate_base(out_dir, names, instances or params.seed.instances_per_class,
                           params.sim, seed)
    out.print(result)


@sim_app.command("capture")
def sim_capture(
    object_kind: Annotated[str, typer.Option("--object", help="Kind to capture, e.g. kiwi.")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for the session.")],
    views: Annotated[int | None, typer.Option(help="Views per side (default: sim.views_per_side).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    beside: Annotated[str, typer.Option(help="Kinds beside it, e.g. apple,lime (a mixed session).")] = "",
    copies: Annotated[int, typer.Option(min=1, help="How many of the object stand in the views.")] = 1,
    workspace: WorkspaceOpt = None,
) -> None:
    """Render one capture session: front/, back/, empty.png, poses.csv, ground_truth.csv."""
    _, params = activate(workspace)
    from flows.app.simulate import simulate_capture

    kinds = [k.strip() for k in beside.split(",") if k.strip()]
    out.print(simulate_capture(out_dir, object_kind, params.sim, seed, views, kinds, copies))


# ---------------------------------------------------------------------------- dataset
@data_app.command("status")
def data_status(workspace: WorkspaceOpt = None) -> None:
    """The current data version, whether data/ matches it, and the class counts."""
    ws, params = activate(workspace, runs_flows=False)  # read-only: no flow, no Prefect import
    from ml.dataset.report import status_text
    from ml.dataset.versioning import DataRepo

    out.print(status_text(DataRepo(ws, params.workspace)))


@data_app.command("recover")
def data_recover(workspace: WorkspaceOpt = None) -> None:
    """Roll back a data change a killed process left half done (registrations do it first)."""
    ws, _ = activate(workspace)
    from flows.data import data_recover as run

    out.print(run(str(ws.root)))


@data_app.command("history")
def data_history(workspace: WorkspaceOpt = None) -> None:
    """Every data version recorded in git, newest first."""
    ws, params = activate(workspace, runs_flows=False)
    from ml.dataset.report import history_text
    from ml.dataset.versioning import DataRepo

    out.print(history_text(DataRepo(ws, params.workspace)))


@data_app.command("checkout")
def data_checkout(
    version: Annotated[str, typer.Argument(help="A data version id (the data.dvc md5).")],
    workspace: WorkspaceOpt = None,
) -> None:
    """Restore an older data version into data/ (recorded as a new git commit)."""
    from ml.dataset.versioning import normalize_version

    normalize_version(version)  # a malformed id fails here, before any flow run starts
    ws, _ = activate(workspace)
    from flows.data import data_checkout as run

    out.print(run(str(ws.root), version))


@data_app.command("import")
def data_import(
    source: Annotated[Path, typer.Argument(help="A COCO JSON file, a YOLO / VOC / labelme folder, "
                                           "or a folder of background pictures.")],
    fmt: Annotated[str | None, typer.Option(
        "--format", help="coco | yolo | voc | labelme | images (default with --role "
        "background: images)")] = None,
    split: Annotated[str | None, typer.Option(help="Split for all images (default: from the "
                                              "source's train/test folders, else train).")] = None,
    session: Annotated[str | None, typer.Option(help="Session name (default: the folder name).")] = None,
    role: Annotated[str, typer.Option(
        help="known | unknown (unknown objects train as background) | background (pictures "
        "with no object: training shows them as background and composes scenes on them).")] = "known",
    workspace: WorkspaceOpt = None,
) -> None:
    """Import hand-labelled images, or background pictures, as one new data version."""
    if fmt is None and role != "background":
        raise typer.BadParameter("--format is needed (coco | yolo | voc | labelme)", param_hint="--format")
    fmt = fmt or "images"
    ws, _ = activate(workspace)
    from flows.data import data_import as run

    out.print(run(str(ws.root), str(source), fmt, split, session, role))


@data_app.command("export")
def data_export(
    out_file: Annotated[Path, typer.Option("--out", "-o", help="COCO JSON file to write.")],
    split: Annotated[str | None, typer.Option(help="Only this split.")] = None,
    workspace: WorkspaceOpt = None,
) -> None:
    """Export the manifest as COCO JSON."""
    ws, _ = activate(workspace)
    from flows.data import data_export as run

    out.print(run(str(ws.root), str(out_file), split))


# ---------------------------------------------------------------------------- labelling
@app.command()
def label(
    folder: Annotated[Path, typer.Argument(help="Pictures of one object (empty.png beside them: "
                                           "the empty work area, for the background labeler).")],
    out_csv: Annotated[Path, typer.Option("--out", "-o", help="boxes.csv to write.")],
    labeler: Annotated[str | None, typer.Option(help="classical | background | learned "
                                                "(default: label.labeler).")] = None,
    sheet: Annotated[Path | None, typer.Option(help="Contact sheet image (default: beside "
                                               "--out).")] = None,
    workspace: WorkspaceOpt = None,
) -> None:
    """Box every picture in a folder automatically; writes boxes.csv and a contact sheet."""
    from flows.label import label_folder
    from ml.workspace import find_workspace_if_any

    ws = find_workspace_if_any(workspace)  # outside a workspace: the default label params
    out.print(label_folder(str(ws.root) if ws else None, str(folder), str(out_csv), labeler,
                           str(sheet) if sheet else None))


# ---------------------------------------------------------------------------- models
ModelOpt = Annotated[
    str, typer.Option("--model", "-m", help="A registry alias (champion), a version number or a "
                      "checkpoint path.")
]


@app.command("train-base")
def train_base(
    time_budget: Annotated[float | None, typer.Option("--time-budget", help="Seconds of training "
                                                      "(default: train.time_budget_s).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the last interrupted base training.")] = False,
    workspace: WorkspaceOpt = None,
) -> None:
    """Train the base detector on the current data version, evaluate, register, gate."""
    if time_budget is not None and time_budget <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--time-budget")
    ws, _ = activate(workspace)
    from flows.base_training import base_training

    info = base_training(str(ws.root), time_budget, resume)
    reg = info["registered"]
    out.print(f"{reg['model']} v{reg['version']} is {reg['alias']}: test mAP50 "
              f"{info['evaluation']['summary']['map50']:.3f} ({info['gate']})")


@app.command()
def learn(
    label: Annotated[str, typer.Option("--label", "-l", help="The new object's class name.")],
    captures: Annotated[Path | None, typer.Option(help="Folder of the views (front side).")] = None,
    captures_back: Annotated[Path | None, typer.Option(help="Folder of the views after the flip.")] = None,
    time_budget: Annotated[float | None, typer.Option(
        "--time-budget", help="Seconds for the whole registration (default: learn.time_budget_s; "
        "through objreg worker: learn.warm_time_budget_s).")] = None,
    update: Annotated[bool, typer.Option(help="Add views to an existing class.")] = False,
    review: Annotated[bool, typer.Option(help="Pause for the operator to accept flagged labels "
                                         "(Prefect UI).")] = False,
    camera: Annotated[str | None, typer.Option(help="Capture from this OpenCV camera index or "
                                               "video instead of --captures.")] = None,
    replay: Annotated[str | None, typer.Option(help="all, memory or none (default: learn.replay).")] = None,
    freeze: Annotated[str | None, typer.Option(help="none, backbone, backbone_fpn or "
                                               "backbone_fpn_rpn (default: learn.freeze).")] = None,
    export: Annotated[bool | None, typer.Option("--export/--no-export", help="Export for the FPGA "
                                                "after promotion (default: export.enabled).")] = None,
    resume: Annotated[bool, typer.Option(help="Rerun of an interrupted registration: continue its "
                                         "training from the last checkpoint.")] = False,
    workspace: WorkspaceOpt = None,
) -> None:
    """Learn a new object from its capture session and register the model, within
    learn.time_budget_s (through a running `objreg worker`: learn.warm_time_budget_s)."""
    if time_budget is not None and time_budget <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--time-budget")
    from flows.app.runtime import (
        exit_skipping_prefect_teardown,
        learn_cold,
        process_started_at,
    )
    from ml.learn.request import LearnRequest

    triggered_at = process_started_at()  # the budget covers the whole command
    ws, _ = activate(workspace, runs_flows=False)  # Prefect only when it runs cold (1.5 s)
    request = LearnRequest(
        workspace=str(ws.root), label=label, captures=str(captures) if captures else None,
        captures_back=str(captures_back) if captures_back else None, time_budget_s=time_budget,
        update=update, review=review, camera=camera, replay=replay, freeze=freeze, export=export,
        resume=resume, triggered_at=triggered_at)
    from flows.app.worker_client import WorkerUnreachable, read_record

    warm = read_record(ws)
    if warm is not None:
        try:
            _learn_warm(warm, request)
            return
        except WorkerUnreachable as gone:  # a record left by a worker that did not stop cleanly
            err.print(f"the warm worker's record is stale: {gone}; running cold", style="yellow",
                      markup=False, highlight=False)
    outcome = learn_cold(request)
    from flows.reports import result_table

    if outcome.unrecorded is not None:
        err.print(f"warning: the registration completed, but Prefect did not record its end "
                  f"({outcome.unrecorded})", style="bold yellow", markup=False, highlight=False)
        out.print(result_table(outcome.info))
        exit_skipping_prefect_teardown(0)
    out.print(result_table(outcome.info))
    out.print("ran cold (no warm worker for this workspace; `objreg worker` keeps one and saves "
              "the start-up)", style="dim", markup=False, highlight=False)


def _learn_warm(record: dict, request: LearnRequest) -> None:
    """``objreg learn`` through the workspace's warm worker: its stage lines as they come, and a
    spinner while it works."""
    from flows.app.worker_client import learn_warm
    from flows.reports import result_table
    from ml.learn.lock import describe_place

    what = f"registering {request.label} on the warm worker (pid {record['pid']})"

    def show(event: dict) -> None:  # lines that stay: the spinner's text does not
        if event.get("event") == "place":
            err.print(f"the warm worker is busy: {describe_place(int(event['place']))}",
                      style="yellow", markup=False, highlight=False)
        elif event.get("event") == "line":  # the flow's own warnings stand out as they do cold
            style = "yellow" if event.get("level") in ("WARNING", "ERROR", "CRITICAL") else "dim"
            err.print(str(event.get("text", "")), style=style, markup=False, highlight=False)

    with err.status(what) as status:
        info = learn_warm(record, request, on_event=show,
                          on_tick=lambda s: status.update(f"{what}: {s:.0f} s"))
    out.print(result_table(info))
    out.print(f"ran warm (worker pid {record['pid']})", style="dim", markup=False,
              highlight=False)


@app.command()
def worker(workspace: WorkspaceOpt = None) -> None:
    """Keep a warm registration worker for this workspace until Ctrl-C: `objreg learn` then
    runs in it, without the start-up (imports, temporary Prefect server)."""
    ws, _ = activate(workspace)
    from flows.app.worker import serve_worker

    serve_worker(ws, on_ready=lambda message: out.print(message, markup=False, highlight=False))


@app.command()
def detect(
    images: Annotated[list[Path], typer.Argument(help="Image files or folders.")],
    out_file: Annotated[Path, typer.Option("--out", "-o", help="COCO detections JSON to write.")],
    model: ModelOpt = "champion",
    score_threshold: Annotated[float | None, typer.Option(help="Default: evaluate.score_threshold.")] = None,
    bundle: Annotated[Path | None, typer.Option(help="Run this FPGA export bundle (onnxruntime + "
                                                "numpy, no torch) instead of --model.")] = None,
    precision: Annotated[str, typer.Option(help="With --bundle: int8 (what the DPU runs) or fp32.")] = "int8",
    unknown: Annotated[str, typer.Option(
        help="A detection whose feature norm is below the model's fitted threshold: report "
             "(written as category 'unknown', with its score and norm), drop, or off (named as "
             "its class).")] = "report",
    workspace: WorkspaceOpt = None,
) -> None:
    """Detect objects in images; writes COCO-format detections (file, class, bbox xywh, score)."""
    if unknown not in ("report", "drop", "off"):
        raise typer.BadParameter("must be report, drop or off", param_hint="--unknown")
    ws, params = activate(workspace, runs_flows=False)
    from flows.app.inference import detect as run
    from flows.app.inference import detect_bundle

    if bundle is not None:
        out.print(detect_bundle(params, bundle, precision, images, out_file, score_threshold, unknown))
        return
    out.print(run(ws, params, model, images, out_file, score_threshold, unknown))


# ---------------------------------------------------------------------------- FPGA export
@app.command("export")
def export_fpga(
    model: ModelOpt = "champion",
    out_dir: Annotated[Path | None, typer.Option("--out", "-o", help="Bundle folder (default: "
                                                 ".objreg/exports/<model>-v<version>).")] = None,
    workspace: WorkspaceOpt = None,
) -> None:
    """Export a model for the FPGA: DPU parts as ONNX (FP32 + INT8), manifest, DPU check report."""
    ws, _ = activate(workspace)
    from flows.export import export_fpga as run

    info = run(str(ws.root), model, str(out_dir) if out_dir else None)
    m = info["fp32_match"]
    out.print("\n".join(info["dpu_report"]))
    out.print(f"bundle {info['bundle']} (model v{info['model_version']}): DPU check "
              f"{'clean' if info['dpu_passed'] else 'NOT clean'}; FP32 edge runtime matches torch on "
              f"{m['matched']}/{m['n_reference']} detections"
              + (f"; attached at {info['artifact_uri']}" if info["artifact_uri"] else ""))


@app.command()
def evaluate(
    model: ModelOpt = "champion",
    data: Annotated[str, typer.Option(help="A split of the workspace data (train/val/test) or a "
                                      "folder holding ground_truth.csv.")] = "test",
    workspace: WorkspaceOpt = None,
) -> None:
    """Print the per-class evaluation table of a model."""
    ws, params = activate(workspace, runs_flows=False)
    from flows.app.inference import evaluate_model

    out.print(evaluate_model(ws, params, model, data))


@app.command()
def models(workspace: WorkspaceOpt = None) -> None:
    """The registered detector versions with their aliases and tags."""
    ws, params = activate(workspace, runs_flows=False)
    from flows.app.registry import list_models

    out.print(list_models(ws, params))


@app.command()
def rollback(
    to: Annotated[str | None, typer.Option(help="Version to make champion (default: the one "
                                           "promoted before the current champion).")] = None,
    workspace: WorkspaceOpt = None,
) -> None:
    """Move the champion alias back: to --to, or to the previously promoted version."""
    ws, params = activate(workspace, runs_flows=False)
    from flows.app.registry import rollback as run

    out.print(run(ws, params, to))


@app.command()
def promote(
    version: Annotated[str, typer.Argument(help="The version to put into service (`objreg models`).")],
    reason: Annotated[str, typer.Option(help="Why, in words: kept on the version in MLflow.")] = "",
    workspace: WorkspaceOpt = None,
) -> None:
    """Put a version the gate held back into service knowingly (the counterpart of rollback)."""
    ws, params = activate(workspace, runs_flows=False)
    from flows.app.registry import promote as run

    out.print(run(ws, params, version, reason))


@app.command()
def serve(workspace: WorkspaceOpt = None) -> None:
    """Serve the Prefect deployments (base-retrain on its cron schedule) until Ctrl-C."""
    ws, params = activate(workspace)
    from flows.app.deployments import serve_workspace

    serve_workspace(ws, params)


@app.command()
def deploy(
    pool: Annotated[str, typer.Option(help="Process work pool to put the deployments on (made when "
                                      "missing).")] = "objreg",
    queue: Annotated[str | None, typer.Option(help="Its work queue (default: the cell's name, or the "
                                              "trainer's).")] = None,
    trainer: Annotated[str | None, typer.Option(
        help="Make this workspace the trainer of this name: deploy train-registration/train-NAME "
             "instead (docs/cells.md).")] = None,
    workspace: WorkspaceOpt = None,
) -> None:
    """Put learn-object and base-retrain on a Prefect work pool: `prefect worker start` runs them."""
    ws, params = activate(workspace, runs_flows=False)
    require_lasting_prefect_server("deploying a trainer" if trainer is not None
                                   else "deploying to a work pool")
    quiet_console_tracebacks()  # what activate does for a command that runs flows
    if trainer is not None:
        from flows.app.deployments import deploy_trainer

        names = [deploy_trainer(ws, params, _trainer_name(trainer), pool, queue)]
        queue = queue or trainer
        where = f"on trainer {trainer}"
    else:
        from flows.app.deployments import deploy_to_pool

        names = deploy_to_pool(ws, params, pool, queue)
        queue = queue or params.workspace.cell
        where = "on this cell"
    out.print(f"deployed {', '.join(names)} to work pool {pool!r}; {where}, run:")
    out.print(f"  prefect worker start --pool {pool}" + (f" --work-queue {queue}" if queue else ""))


def _trainer_name(name: str) -> str:
    """``name`` when it is a valid ``workspace.trainer`` value, else a one-line error."""
    from ml.config import WorkspaceParams

    try:
        return WorkspaceParams(trainer=name).trainer
    except ValueError:
        raise typer.BadParameter(f"{name!r}: a trainer's name is letters, digits, - and _") from None


# ---------------------------------------------------------------------------- services
services_app = typer.Typer(help="PostgreSQL, an MLflow server and a Prefect server for many cells, "
                           "on loopback, their data in one folder (docs/cells.md).")
app.add_typer(services_app, name="services", no_args_is_help=True)

ServicesDirOpt = Annotated[Path, typer.Option("--dir", "-d", help="The services' folder (data, logs, "
                                              "credentials, services.json).")]
SERVICES_DIR = Path(".objreg-services")


@services_app.command("up")
def services_up(
    folder: ServicesDirOpt = SERVICES_DIR,
    host: Annotated[str, typer.Option(help="Address to listen on (loopback: this machine only).")
                    ] = "127.0.0.1",
) -> None:
    """Start whatever is not running; print the two URLs a workspace needs."""
    from flows.ops.services import status, up, urls

    record = up(folder, host, say=out.print)
    _print_services(status(folder))
    out.print("point a workspace at them (params.yaml workspace: mlflow_tracking_uri, prefect_api_url), "
              "or export:")
    out.print("  export " + " ".join(f"{k}={v}" for k, v in urls(record).items()))


@services_app.command("down")
def services_down(folder: ServicesDirOpt = SERVICES_DIR) -> None:
    """Stop the servers, then PostgreSQL; the data stays in the folder."""
    from flows.ops.services import down

    if not down(folder, say=out.print):
        out.print("nothing was running")


@services_app.command("status")
def services_status(folder: ServicesDirOpt = SERVICES_DIR) -> None:
    """Each service: up or down, its address and pid (exit 1 when any is down)."""
    from flows.ops.services import status

    rows = status(folder)
    _print_services(rows)
    if any(row["state"] != "up" for row in rows):
        raise typer.Exit(1)


def _print_services(rows: list[dict]) -> None:
    for row in rows:
        out.print(f"{row['service']:<9} {row['state']:<5} {row['address']}  pid {row['pid'] or '-'}")


# ---------------------------------------------------------------------------- demo
@app.command()
def demo(
    path: Annotated[Path | None, typer.Argument(help="The demo's own workspace folder, emptied "
                                                "first when an earlier demo made it (default: "
                                                ".objreg/demo/ under the current workspace).")] = None,
) -> None:
    """Run everything that exists, end to end, on the simulated cell, in a workspace of its own."""
    from flows.app.runtime import prepare_demo_folder

    root = prepare_demo_folder(path)
    out.print(f"demo workspace: {root}")
    activate(root)  # before Prefect is imported
    from flows.demo import demo as run

    out.print(run(str(root)))


# ---------------------------------------------------------------------------- experiments
experiment_app = typer.Typer(help="Reproducible experiments (the paper's Sect. 6 open-set study).")
app.add_typer(experiment_app, name="experiment", no_args_is_help=True)


@experiment_app.command("open-set")
def experiment_open_set_cmd(
    data: Annotated[str, typer.Option(help="sim, eth80 or both.")] = "sim",
    time_budget: Annotated[float, typer.Option("--time-budget", help="Training seconds per loss.")] = 150.0,
    seed: Annotated[int, typer.Option(help="Training and simulator seed.")] = 0,
    max_steps: Annotated[int | None, typer.Option("--max-steps", help="Also stop each training after "
                                                  "this many steps (fair under a varying load).")] = None,
    min_size: Annotated[int | None, typer.Option(help="Detector input short side (default: sim 240, "
                                                 "eth80 160).")] = None,
    eth80: Annotated[Path | None, typer.Option(help="ETH-80 folder (default: ../shared/data/eth80 "
                                               "beside the workspace).")] = None,
    figures: Annotated[Path | None, typer.Option(help="Write t-SNE PNGs and the table here.")] = None,
    real_unknowns: Annotated[Path | None, typer.Option(
        "--real-unknowns", help="fruit-detection folder whose banana/orange photos join the test as "
        "unknowns (default: ../shared/data/fruit-detection beside the workspace, when present).")] = None,
    background_photos: Annotated[int, typer.Option(
        "--background-photos", help="Also train on this many fruit-detection train photos "
        "without a known kind as background (more unknown kinds).")] = 0,
    workspace: WorkspaceOpt = None,
) -> None:
    """Standard vs objectosphere vs intraspread-objectosphere loss: one MLflow parent run, 3 children."""
    if data not in ("sim", "eth80", "both"):
        raise typer.BadParameter("must be sim, eth80 or both", param_hint="--data")
    if time_budget <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--time-budget")
    if max_steps is not None and max_steps < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--max-steps")
    if background_photos < 0:
        raise typer.BadParameter("must be >= 0", param_hint="--background-photos")
    from ml.openset.folders import open_set_folders

    ws, _ = activate(workspace, runs_flows=False)
    datasets = ("sim", "eth80") if data == "both" else (data,)
    folders = open_set_folders(ws.root, datasets, eth80, real_unknowns, background_photos)
    quiet_console_tracebacks()  # what activate does for a command that runs flows
    from flows.experiment_open_set import open_set_experiments

    for markdown in open_set_experiments(ws, datasets, time_budget, seed, max_steps, min_size, folders,
                                         figures, background_photos):
        out.print(markdown)


# ---------------------------------------------------------------------------- entry point
def main() -> None:
    """Console entry point: run the app, turn any failure into one line and exit code 1."""
    try:
        code = app(standalone_mode=False)  # a command's `raise typer.Exit(n)` comes back as n
    except typer.Exit as exit_:
        sys.exit(exit_.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err.print("interrupted")
        sys.exit(130)
    except Exception as error:  # noqa: BLE001 - the user gets one line, not a traceback
        if hasattr(error, "show") and hasattr(error, "exit_code"):  # a usage error: click's text
            error.show()
            sys.exit(error.exit_code)
        if os.environ.get("OBJREG_DEBUG"):
            raise
        err.print(f"error: {one_line(error)}", style="bold red", markup=False, highlight=False)
        sys.exit(1)
    if isinstance(code, int) and code:
        sys.exit(code)


if __name__ == "__main__":
    main()
