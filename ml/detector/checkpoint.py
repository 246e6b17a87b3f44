"""Detector checkpoints: a plain state dict plus a JSON sidecar. Nothing is ever unpickled.

``save_checkpoint(model, "ckpt/model.pt")`` writes two files:

* ``ckpt/model.pt``: ``torch.save`` of ``model.state_dict()`` (CPU tensors only);
* ``ckpt/model.json``: the sidecar::

    {"format": "objreg-detector", "format_version": 1,
     "weights": "model.pt", "sha256": "<hex digest of model.pt>",
     "classes": ["apple", ...], "class_groups": [6, 1],
     "model": {<ModelParams>}, "versions": {"torch": ..., "torchvision": ..., "objreg": ...},
     "created_at": "<ISO-8601 UTC>", "extra": {<caller's JSON>},
     "loss": {<LossParams>},   # only for open-set heads (ml.openset); absent = standard loss
     "unknown_rejection": {"threshold": ..., ...}}  # only once fitted (ml.openset.rejection)

:func:`load_checkpoint` reads the sidecar, refuses weights whose sha256 differs from the
sidecar's, rebuilds the architecture from ``model`` + ``classes`` + ``class_groups`` and loads
the weights with ``torch.load(weights_only=True)``, which refuses any pickle that would build an
arbitrary object (a crafted file raises :class:`CheckpointError`, and its payload never runs).
"""

from __future__ import annotations

import io
import json
import platform
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
import torchvision
from pydantic import ValidationError

from ml.config import LossParams, ModelParams
from ml.dataset.fsutil import atomic_write_bytes, atomic_write_text, sha256_file
from ml.detector.heads import ObjregRoIHeads
from ml.detector.model import Detector, build_detector

FORMAT = "objreg-detector"
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, tampered with, not a plain state dict, or does not fit."""


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar beside weights file ``path`` (``model.pt`` -> ``model.json``)."""
    return Path(path).with_suffix(".json")


def _versions() -> dict[str, str]:
    try:
        objreg = metadata.version("objreg")
    except metadata.PackageNotFoundError:
        objreg = "unknown"
    return {
        "objreg": objreg,
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "python": platform.python_version(),
    }


def save_checkpoint(model: Detector, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model``'s weights to ``path`` and its sidecar beside it; returns the sidecar path.

    Args:
        model: the detector.
        path: the weights file, e.g. ``ckpt/model.pt``; the sidecar is ``ckpt/model.json``.
        extra: JSON-serialisable facts to keep with the model (data version, metrics, run id).
    """
    path = Path(path)
    if path.suffix == ".json":
        raise CheckpointError(f"{path}: the weights file cannot be the .json sidecar")
    extra = dict(extra or {})
    try:
        json.dumps(extra)
    except TypeError as err:
        raise CheckpointError(f"checkpoint extra is not JSON-serialisable: {err}") from None
    state = {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getvalue())  # fsynced: a crash leaves the old file or the new
    sidecar = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "weights": path.name,
        "sha256": sha256_file(path),
        "classes": list(model.classes),
        "class_groups": model.class_groups,
        "model": model.params.model_dump(mode="json"),
        "versions": _versions(),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "extra": extra,
    }
    loss = getattr(model.roi_heads, "loss_params", None)  # open-set heads (ml.openset.heads)
    if loss is not None:
        sidecar["loss"] = loss.model_dump(mode="json")
    if getattr(model, "unknown_rejection", None):
        sidecar["unknown_rejection"] = dict(model.unknown_rejection)
    side = sidecar_path(path)
    atomic_write_text(side, json.dumps(sidecar, indent=2) + "\n")
    return side


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """The sidecar of weights file ``path`` (validated for format; weights not read)."""
    side = sidecar_path(path)
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(
            f"{path}: no sidecar {side.name}; refusing weights of unknown origin"
        ) from None
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{side}: unreadable sidecar ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{side}: not an {FORMAT} sidecar")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{side}: format_version {meta.get('format_version')} is not {FORMAT_VERSION}"
        )
    for key in ("sha256", "classes", "class_groups", "model"):
        if key not in meta:
            raise CheckpointError(f"{side}: sidecar lacks '{key}'")
    return meta


def load_state_dict_file(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """``torch.load(path, weights_only=True)`` that must yield ``dict[str, Tensor]``."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - UnpicklingError, RuntimeError, EOFError, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path}: refused: not a plain tensor state dict (weights-only load failed: {first})"
        ) from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise CheckpointError(f"{path}: refused: not a dict of tensors")
    return state


def _sidecar_loss(meta: dict[str, Any], path: Path) -> LossParams | None:
    """The sidecar's ``loss`` section (None: a checkpoint from before open-set losses, standard)."""
    if "loss" not in meta:
        return None
    try:
        return LossParams.model_validate(meta["loss"])
    except ValidationError as err:
        raise CheckpointError(f"{sidecar_path(path)}: bad loss params: {err}") from None


def load_checkpoint(
    path: str | Path,
    *,
    map_location: str | torch.device = "cpu",
    roi_heads_cls: type[ObjregRoIHeads] = ObjregRoIHeads,
) -> Detector:
    """The detector saved at ``path`` (weights file; its sidecar beside it), in eval mode, on
    the CPU (``map_location`` only says where the file's tensors are read to); the sidecar is
    kept as ``model.checkpoint_meta``.

    Raises:
        CheckpointError: missing/invalid sidecar, sha256 mismatch (tampered), a file that is not
            a plain state dict (e.g. a malicious pickle), or weights that do not fit.
    """
    path = Path(path)
    meta = read_sidecar(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file missing")
    digest = sha256_file(path)
    if digest != meta["sha256"]:
        raise CheckpointError(
            f"{path}: sha256 {digest[:12]}... differs from the sidecar's {str(meta['sha256'])[:12]}"
            "...: the weights were modified after saving; refusing them"
        )
    state = load_state_dict_file(path, map_location=map_location)
    try:
        params = ModelParams.model_validate(meta["model"])
    except ValidationError as err:
        raise CheckpointError(f"{sidecar_path(path)}: bad model params: {err}") from None
    loss = _sidecar_loss(meta, path)
    if loss is not None and roi_heads_cls is ObjregRoIHeads:
        from ml.openset.heads import OpenSetRoIHeads  # lazy: ml.openset builds on this package

        roi_heads_cls = OpenSetRoIHeads
    model = build_detector(
        meta["classes"], params, pretrained_backbone=False, roi_heads_cls=roi_heads_cls
    )
    if loss is not None and hasattr(model.roi_heads, "set_loss"):
        model.roi_heads.set_loss(loss)
    model.set_class_groups(meta["class_groups"])
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the sidecar's model: {err}") from None
    model.checkpoint_meta = meta
    model.unknown_rejection = _sidecar_rejection(meta, path)
    return model.eval()


def _sidecar_rejection(meta: dict[str, Any], path: Path) -> dict[str, Any] | None:
    """The sidecar's unknown-object rule (None: never fitted)."""
    rule = meta.get("unknown_rejection")
    if rule is None:
        return None
    try:
        threshold = float(rule["threshold"])
    except (TypeError, KeyError, ValueError):
        raise CheckpointError(f"{sidecar_path(path)}: unknown_rejection lacks a numeric threshold") from None
    if rule.get("kind") == "body_mahalanobis":
        from ml.openset.rejection import BodyRule  # the rule's own decoding

        try:
            BodyRule.from_json(rule)
        except (TypeError, KeyError, ValueError) as err:
            raise CheckpointError(f"{sidecar_path(path)}: unknown_rejection's body arrays do not "
                                  f"decode ({err})") from None
    return {**rule, "threshold": threshold}
