"""``objreg label DIR --out boxes.csv [--labeler NAME]``: label a folder of pictures of one
object on its own, and the operator review of flagged labels for the learn flow.

:func:`label_folder` is a plain function, not a flow: it only reads the folder and writes
``boxes.csv`` and a contact sheet where the user says (nothing in the workspace changes).
:func:`review_flagged` runs inside a flow: it pauses the run until a person decides in the
Prefect UI (or the wait times out and the headless default applies).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from ml.config import LabelParams
from ml.labeling import (
    LABELERS,
    LabelResult,
    contact_sheet,
    find_images,
    make_labeler,
    split_flagged,
    write_boxes_csv,
)
from ml.progress import progress_bar

REFERENCE_NAME = "empty.png"


def _label_params(root: str | None) -> tuple[LabelParams, object | None]:
    """The workspace's ``label`` section (defaults without a workspace) and the workspace."""
    if root is None:
        return LabelParams(), None
    from ml.workspace import find_workspace

    ws = find_workspace(root)
    return ws.load_params().label, ws


def learned_checkpoint(params: LabelParams, ws) -> str:
    """``label.learned_checkpoint``, else the registry's ``champion`` labeler."""
    if params.learned_checkpoint:
        return params.learned_checkpoint
    if ws is None:
        raise ValueError("the learned labeler needs a checkpoint: set label.learned_checkpoint "
                         "or run inside a workspace whose base training registered one")
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect

    full = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(full))
    path, _ = resolve_checkpoint("champion", ws, client, full.registry.labeler_model_name)
    return str(path)


def label_folder(
    root: str | None,
    folder: str,
    out_csv: str,
    labeler: str | None = None,
    sheet: str | None = None,
) -> str:
    """Label every image under ``folder`` (one object per picture) and write ``out_csv``
    (file, x1, y1, x2, y2, confidence, flags) plus a contact sheet (default: beside it, named
    ``<out stem>_contact_sheet.jpg``). ``folder/empty.png``, when present, is the empty work
    area the background labeler compares with. ``root``: the workspace (its ``label`` params;
    None: the defaults). Returns a one-line summary.

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        ValueError: no images in it, or an unknown labeler.
    """
    src = Path(folder).expanduser()
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such folder")
    if labeler is not None and labeler not in LABELERS:
        raise ValueError(f"unknown labeler {labeler!r}; choose from {', '.join(LABELERS)}")
    images = find_images(src)
    if not images:
        raise ValueError(f"{src}: no images (.jpg, .png, ...) in this folder")
    params, ws = _label_params(root)
    name = labeler or params.labeler
    checkpoint = learned_checkpoint(params, ws) if name == "learned" else None
    reference = src / REFERENCE_NAME
    with progress_bar(f"label ({name})") as progress:
        results = make_labeler(params, name, checkpoint).label(
            images, reference if reference.is_file() else None, progress=progress
        )
    out = write_boxes_csv(results, Path(out_csv).expanduser(), root=src)
    sheet_path = Path(sheet).expanduser() if sheet else out.with_name(
        f"{out.stem}_contact_sheet.jpg")
    contact_sheet(results, sheet_path, title=f"{src.name}: {name}")
    return summary(results, name, out, sheet_path, reference.is_file())


def summary(results: list[LabelResult], name: str, out: Path, sheet: Path,
            with_reference: bool) -> str:
    """One line: how many images, accepted, flagged (by flag), where the outputs are."""
    accepted, flagged = split_flagged(results)
    counts = Counter(f for r in flagged for f in r.flags)
    detail = f" ({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})" if counts else ""
    ref = " against empty.png" if with_reference else ""
    return (f"labelled {len(results)} images with {name}{ref}: {len(accepted)} accepted, "
            f"{len(flagged)} flagged{detail}; boxes: {out}; contact sheet: {sheet}")


def review_flagged(
    flagged: list[LabelResult],
    timeout_s: int = 600,
    accept_on_timeout: bool = False,
) -> list[LabelResult]:
    """Inside a flow run: pause until the operator accepts flagged images in the Prefect UI
    (a typed input: ``accept_all`` or the file names in ``accept``); returns those accepted.
    When nobody answers within ``timeout_s`` (a headless run) the default decides:
    ``accept_on_timeout`` True accepts every flagged image, False (the default) none."""
    if not flagged:
        return []
    from prefect.exceptions import FlowPauseTimeout
    from prefect.flow_runs import pause_flow_run
    from prefect.input import RunInput

    class LabelReview(RunInput):
        accept_all: bool = False
        accept: list[str] = []  # file names of flagged images to accept

    try:
        answer = pause_flow_run(wait_for_input=LabelReview, timeout=timeout_s)
    except FlowPauseTimeout:
        return list(flagged) if accept_on_timeout else []
    if answer is None:
        return list(flagged) if accept_on_timeout else []
    if answer.accept_all:
        return list(flagged)
    chosen = set(answer.accept)
    return [r for r in flagged if r.image.name in chosen or str(r.image) in chosen]
