"""The ``experiment-open-set`` flow: the paper's Sect. 6 experiment, rerunnable.

For one dataset (``sim``: apple, tomato, lime + 20 unknown kinds x 2 images as background, test
with kiwi and ficus never seen; ``eth80``: apple, cup, car + cow as background, pear never
seen), one parent MLflow run in experiment ``open-set`` and one child run per loss (standard,
objectosphere, intraspread-objectosphere), each trained with the same model params, budget and
seed, then evaluated with the open-set metrics, with and without feature-magnitude rejection,
and plotted with t-SNE. The comparison table goes to the parent run (``comparison.md``), to a
Prefect markdown artifact and, with ``figures_dir``, next to the t-SNE PNGs.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from ml.config import LossParams, Params, with_overrides
from ml.openset.data import ETH80_KNOWN, SIM_KNOWN
from ml.openset.experiment import LOSSES, comparison_markdown
from ml.openset.folders import OpenSetFolders
from ml.workspace import Workspace
from tasks.openset import (
    evaluate_open_set_model,
    log_comparison,
    prepare_open_set_data,
    train_open_set_model,
)
from tasks.tracking import tracked_run

EXPERIMENT = "open-set"


@flow(name="experiment-open-set", flow_run_name="open-set-{data}", log_prints=True)
def experiment_open_set(
    workspace: str,
    data: str = "sim",
    time_budget_s: float = 150.0,
    seed: int = 0,
    max_steps: int | None = None,
    min_size: int | None = None,
    max_size: int | None = None,
    warmup_steps: int = 10,
    image_width: int = 320,
    image_height: int = 240,
    eth80_root: str | None = None,
    figures_dir: str | None = None,
    losses: tuple[str, ...] = LOSSES,
    train_instances: int = 60,
    test_instances: int = 30,
    real_unknowns: str | None = None,
    background_photos: int = 0,
) -> dict[str, Any]:
    """Train and compare ``losses`` on ``data`` (``sim`` or ``eth80``).

    Args:
        workspace: the workspace root (params.yaml's ``model``/``train``/``loss``/``evaluate``
            sections apply, with the overrides below).
        time_budget_s: the training budget of *each* loss (same for all).
        max_steps: also stop each training after this many steps (on a machine whose load
            changes, a step budget keeps the losses' comparison fair; the time budget then only
            caps it).
        seed: training seed (and the simulator's).
        min_size / max_size: the detector's input resize (small: this runs on a CPU; default
            sim 240 / 320 for its 320 x 240 photos, eth80 160 / 160 for its 256 x 256 images).
        warmup_steps: LR warm-up (short: the runs are a few hundred steps at most).
        image_width / image_height: the simulated photos' size.
        eth80_root: the ETH-80 folder (``eth80`` only).
        figures_dir: also write ``tsne_<data>_<loss>.png`` and ``comparison_<data>.md`` here.
        losses: the loss kinds to compare.
        train_instances / test_instances: sim only, boxes per known class.
        real_unknowns: the fruit-detection folder: its test photos that show no known kind
            (banana, orange) join the test as a third unknown set, real photos from elsewhere.
        background_photos: with ``real_unknowns``, also train on this many of its train photos
            without a known kind as background (more unknown kinds; 0: none). The fruit-photos
            set is then of kinds seen as background; the other unknown sets stay unseen.
    Returns:
        ``{"parent_run_id", "rows", "markdown"}``.
    """
    _check_losses(losses)
    ws = Workspace(Path(workspace))
    params = with_overrides(ws.load_params(), {
        "train": {"time_budget_s": float(time_budget_s), "seed": seed, "val_fraction": 0.0,
                  "warmup_steps": warmup_steps, "max_steps": max_steps},
        "model": {"min_size": min_size or (240 if data == "sim" else 160),
                  "max_size": max_size or (320 if data == "sim" else 160)},
        "sim": {"image_width": image_width, "image_height": image_height}})
    root = ws.runs_dir / "open-set" / data
    manifest, data_root = prepare_open_set_data(
        data, root / f"data-seed{seed}", params.sim, seed, Path(eth80_root) if eth80_root else None,
        train_instances, test_instances, Path(real_unknowns) if real_unknowns else None,
        background_photos)
    models_dir = root / _models_folder(seed, max_steps, time_budget_s, background_photos)
    classes = list(SIM_KNOWN if data == "sim" else ETH80_KNOWN)
    figures = Path(figures_dir) if figures_dir else None
    parent, rows, markdown = _compare_losses(ws, params, data, classes, losses, manifest, data_root,
                                             models_dir, figures, seed,
                                             _title(data, classes, params, background_photos))
    _publish_comparison(data, markdown, figures)
    return {"parent_run_id": parent, "rows": rows, "markdown": markdown}


def _models_folder(seed: int, max_steps: int | None, time_budget_s: float, background_photos: int) -> str:
    """One folder per seed, budget and background: a rerun with other settings trains anew."""
    budget = f"{max_steps}steps" if max_steps else f"{time_budget_s:g}s"
    return f"seed{seed}-{budget}{f'-bg{background_photos}' if background_photos else ''}"


def _check_losses(losses: tuple[str, ...]) -> None:
    unknown = sorted(set(losses) - set(get_args(LossParams.model_fields["kind"].annotation)))
    if unknown:
        raise ValueError(f"unknown loss kind(s): {', '.join(unknown)}")


def _title(data: str, classes: list[str], params: Params, background_photos: int) -> str:
    """The comparison's heading: data, classes, the budget per loss, seed and input size."""
    t, m = params.train, params.model
    budget = f"{t.time_budget_s:.0f} s"
    if t.max_steps:
        budget = f"{t.max_steps} steps (cap {budget})"
    extra = f", + {background_photos} fruit photos as background" if background_photos else ""
    return (f"{data}: {', '.join(classes)}; {budget} per loss, seed {t.seed}, "
            f"input {m.min_size}-{m.max_size} px{extra}")


def _compare_losses(ws: Workspace, params: Params, data: str, classes: list[str],
                    losses: tuple[str, ...], manifest, data_root: Path, models_dir: Path,
                    figures: Path | None, seed: int, title: str) -> tuple[str, list[dict[str, Any]], str]:
    """One parent MLflow run, a child run per loss (trained and evaluated alike); returns the
    parent's id, the comparison rows and their markdown table (logged to the parent)."""
    uri = ws.mlflow_tracking_uri(params)
    rows: list[dict[str, Any]] = []
    tags = {"objreg.flow": EXPERIMENT}
    with tracked_run(ws, params, EXPERIMENT, f"open-set-{data}", tags) as parent:
        for kind in losses:
            loss = params.loss.model_copy(update={"kind": kind})
            with tracked_run(ws, params, EXPERIMENT, f"{data}-{kind}",
                             {**tags, "mlflow.parentRunId": parent, "loss": kind}) as child:
                training = train_open_set_model(classes, manifest, data_root, params.model, params.train,
                                                loss, models_dir / kind, uri, child)
                rows.append(evaluate_open_set_model(
                    kind, training, manifest, data_root, params.evaluate, uri, child,
                    f"{data}: {kind} ({training['steps']} steps)",
                    figures / f"tsne_{data}_{kind}.png" if figures else None, seed))
            print(f"{kind}: {rows[-1]}")
        markdown = comparison_markdown(title, rows)
        log_comparison(uri, parent, rows, markdown, {
            "data": data, "time_budget_s": params.train.time_budget_s, "seed": seed,
            "losses": ",".join(losses), "model": params.model.model_dump(),
            "loss": params.loss.model_dump()})
    return parent, rows, markdown


def _publish_comparison(data: str, markdown: str, figures: Path | None) -> None:
    if figures is not None:
        figures.mkdir(parents=True, exist_ok=True)
        (figures / f"comparison_{data}.md").write_text(markdown, encoding="utf-8")
    create_markdown_artifact(key=f"open-set-{data}", markdown=markdown,
                             description="Open-set loss comparison")
    print(markdown)


def open_set_experiments(ws: Workspace, datasets: tuple[str, ...], time_budget_s: float, seed: int,
                         max_steps: int | None, min_size: int | None, folders: OpenSetFolders,
                         figures: Path | None, background_photos: int) -> Iterator[str]:
    """``objreg experiment open-set``: the flow on each of ``datasets`` (sim, eth80) in turn,
    yielding each comparison's markdown; ``folders`` from :func:`ml.openset.folders.open_set_folders`."""
    for name in datasets:
        yield experiment_open_set(str(ws.root), data=name, time_budget_s=time_budget_s, seed=seed,
                                  max_steps=max_steps, min_size=min_size,
                                  # sim photos are 4:3, ETH-80's square
                                  max_size=min_size and (min_size * 4 // 3 if name == "sim" else min_size),
                                  eth80_root=str(folders.eth80) if name == "eth80" else None,
                                  figures_dir=str(figures.resolve()) if figures else None,
                                  real_unknowns=folders.real_unknowns and str(folders.real_unknowns),
                                  background_photos=background_photos)["markdown"]
