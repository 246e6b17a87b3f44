"""The export bundle: both DPU parts in FP32 and INT8 ONNX, a manifest, the DPU checker report.

Folder layout (``out_dir``)::

    manifest.json            everything the edge runtime needs (see below)
    backbone_rpn.fp32.onnx   DPU part 1, image [1, 3, H, W] -> feature maps, RPN maps
    backbone_rpn.int8.onnx   the same, QDQ int8 with power-of-two scales
    box_head.fp32.onnx       DPU part 2, pooled RoIs [R, C, k, k] -> logits, box deltas
    box_head.int8.onnx
    dpu_report.json          ml.export.dpu_check report per ONNX file + "passed"

The manifest holds the class map, the fixed input size and normalisation, the anchors (cell
anchors, strides and grid per RPN level), RPN and detection thresholds, RoIAlign settings, the
INT8 fix positions per tensor, the data version and the model version it came from, and
``sha256``: ``{file name: hex digest}`` of every ONNX part file, which the edge runtime checks
before loading a part.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ml.config import ExportParams
from ml.detector.features import BODY_POOL, BODY_REDUCE, supports_features
from ml.detector.model import Detector
from ml.edge.runtime import FORMAT, MANIFEST, PRECISIONS, EdgeDetector, file_sha256
from ml.export import dpu_check
from ml.export.parts import (
    BOX_HEAD_OUTPUTS,
    BackboneRPNPart,
    BoxHeadPart,
    backbone_output_names,
    export_onnx,
    feature_names,
)
from ml.export.qat import fine_tune_for_int8
from ml.export.quantize import check_pow2, quantize_pow2, scales_of
from ml.progress import ProgressFn

FORMAT_VERSION = 1
FILES = {"backbone": "backbone_rpn.{}.onnx", "box_head": "box_head.{}.onnx"}
REPORT = "dpu_report.json"


class ExportError(ValueError):
    """The model or the calibration images cannot be exported as asked."""


def input_size(image_hw: tuple[int, int], min_size: int, max_size: int, divisible: int) -> tuple[int, int]:
    """The fixed DPU input (H, W): the camera image resized as torchvision does, padded up to
    ``divisible`` (what torch's batching pads to, so the features are the same)."""
    h, w = image_hw
    scale = min(min_size / min(h, w), max_size / max(h, w))
    return tuple(int(math.ceil(math.floor(s * scale) / divisible) * divisible) for s in (h, w))


def _manifest(model: Detector, hw: tuple[int, int], names: list[str], objectness_shapes: list,
              num_rois: int, image_hw: tuple[int, int]) -> dict:
    t, rpn, heads = model.transform, model.rpn, model.roi_heads
    grids = [list(s[-2:]) for s in objectness_shapes]
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "classes": list(model.classes),
        "class_map": {str(i + 1): name for i, name in enumerate(model.classes)},
        "input": {"height": hw[0], "width": hw[1], "camera_height": image_hw[0],
                  "camera_width": image_hw[1], "layout": "NCHW", "color": "RGB",
                  "pixel_scale": 1 / 255, "mean": list(t.image_mean), "std": list(t.image_std),
                  "min_size": int(t.min_size[-1]), "max_size": int(t.max_size)},
        "backbone": {"files": {p: FILES["backbone"].format(p) for p in ("fp32", "int8")},
                     "input": "image", "outputs": backbone_output_names(names, supports_features(model)),
                     "feature_names": names},
        # the unknown-object rule's body features: RoIAlign of each detection on body_top, then
        # each reduction over the cells, concatenated in this order
        "body_pool": {**dict(zip(("output_size", "sampling_ratio", "aligned"), BODY_POOL, strict=True)),
                      "reduce": list(BODY_REDUCE)},
        "anchors": {"cell_anchors": [a.tolist() for a in rpn.anchor_generator.cell_anchors],
                    "grid_sizes": grids, "strides": [[hw[0] // g[0], hw[1] // g[1]] for g in grids]},
        "rpn": {"pre_nms_top_n": int(rpn._pre_nms_top_n["testing"]),
                "post_nms_top_n": int(rpn._post_nms_top_n["testing"]), "nms_thresh": float(rpn.nms_thresh),
                "score_thresh": float(rpn.score_thresh), "min_size": float(rpn.min_size),
                "box_coder_weights": list(rpn.box_coder.weights)},
        "roi_align": {"featmap_names": list(heads.box_roi_pool.featmap_names),
                      "output_size": int(heads.box_roi_pool.output_size[0]),
                      "sampling_ratio": int(heads.box_roi_pool.sampling_ratio)},
        "box_head": {"files": {p: FILES["box_head"].format(p) for p in ("fp32", "int8")},
                     "input": "pooled", "outputs": BOX_HEAD_OUTPUTS, "num_rois": num_rois},
        "detections": {"score_thresh": float(heads.score_thresh), "nms_thresh": float(heads.nms_thresh),
                       "one_name_iou": heads.one_name_iou,
                       "detections_per_img": int(heads.detections_per_img), "min_size": 1e-2,
                       "box_coder_weights": list(heads.box_coder.weights)},
        # The unknown-object rule (ml.openset.rejection: ||box_features|| or the body distance);
        # null: the model has no fitted rule.
        "unknown_rejection": dict(model.unknown_rejection) if model.unknown_rejection else None,
    }


def _export_fp32(model: Detector, out: Path, hw: tuple[int, int], params: ExportParams,
                 image_hw: tuple[int, int]) -> dict:
    part1 = BackboneRPNPart(model).eval()
    example = torch.zeros(1, 3, *hw)
    names = feature_names(model, example)
    with torch.no_grad():
        outputs = part1(example)
    objectness_shapes = [tuple(o.shape) for o in outputs[len(names):2 * len(names)]]
    export_onnx(part1, example, out / FILES["backbone"].format("fp32"), opset=params.opset,
                input_name="image", output_names=backbone_output_names(names, supports_features(model)))
    pool = model.roi_heads.box_roi_pool
    channels = outputs[0].shape[1]
    pooled = torch.zeros(params.num_rois, channels, *pool.output_size)
    export_onnx(BoxHeadPart(model).eval(), pooled, out / FILES["box_head"].format("fp32"),
                opset=params.opset, input_name="pooled", output_names=BOX_HEAD_OUTPUTS)
    return _manifest(model, hw, names, objectness_shapes, params.num_rois, image_hw)


def _part_hashes(out: Path, manifest: dict, precisions: Sequence[str]) -> dict[str, str]:
    """``{file name: sha256 hex}`` of the manifest's part files in ``precisions``."""
    names = [manifest[part]["files"][p] for part in ("backbone", "box_head") for p in precisions]
    return {name: file_sha256(out / name) for name in names}


def _write_manifest(out: Path, manifest: dict) -> None:
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")


def _box_head_batches(edge: EdgeDetector, images: Sequence[np.ndarray], num_rois: int):
    """Pooled RoIs of the calibration images, in the box head's fixed batches."""
    pooled = np.concatenate([edge.pooled_rois(im) for im in images])
    for start in range(0, pooled.shape[0], num_rois):
        batch = np.zeros((num_rois, *pooled.shape[1:]), dtype=np.float32)
        chunk = pooled[start:start + num_rois]
        batch[: chunk.shape[0]] = chunk
        yield batch


def _quantize(source: Path, out: Path, manifest: dict, images: Sequence[np.ndarray],
              params: ExportParams) -> dict:
    """Calibrate and quantize the FP32 parts in ``source`` (a folder with a manifest, run by the
    edge runtime) into ``out``'s INT8 part files."""
    edge = EdgeDetector(source, "fp32")
    files = {part: manifest[part]["files"] for part in ("backbone", "box_head")}
    inputs = {"backbone": ("image", (edge.preprocess(im)[0] for im in images)),
              "box_head": ("pooled", _box_head_batches(edge, images, params.num_rois))}
    methods = {part: quantize_pow2(source / files[part]["fp32"], out / files[part]["int8"], name, batches,
                                   method=params.calibration_method)
               for part, (name, batches) in inputs.items()}
    problems = [p for part in files.values() for p in check_pow2(out / part["int8"])]
    if problems:
        raise ExportError(f"INT8 scales are not power-of-two symmetric: {problems[0]}")
    return {"format": "QDQ", "dtype": "int8", "symmetric": True, "per_tensor": True,
            "scale": "2 ** -fix_pos (from onnxruntime's calibration: activations the nearest power of "
                     "two, weights the least squared error; no fix point before a Relu/Clip)",
            "calibration_method": methods, "calibration_images": len(images),
            "fix_pos": {part: scales_of(out / f["int8"]) for part, f in files.items()}}


def _quantize_fine_tuned(model: Detector, out: Path, hw: tuple[int, int], image_hw: tuple[int, int],
                         images: Sequence[np.ndarray], params: ExportParams,
                         progress: ProgressFn | None) -> dict:
    """INT8 parts from a copy of ``model`` fine-tuned onto the int8 grid (:mod:`ml.export.qat`);
    its FP32 parts live only in a temporary folder."""
    tuned, facts = fine_tune_for_int8(model, images, steps=params.int8_fine_tune_steps,
                                      lr=params.int8_fine_tune_lr, progress=progress)
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp)
        manifest = _export_fp32(tuned, source, hw, params, image_hw)
        manifest["sha256"] = _part_hashes(source, manifest, ["fp32"])
        _write_manifest(source, manifest)
        quantization = _quantize(source, out, manifest, images, params)
    return {**quantization, "fine_tune": facts}


def export_bundle(model: Detector, out_dir: str | Path, params: ExportParams,
                  calibration_images: Sequence[np.ndarray], *, data_version: str | None,
                  model_info: dict | None, progress: ProgressFn | None = None) -> dict:
    """Write the bundle for ``model`` into ``out_dir``; returns the manifest. ``progress(done,
    total)`` as it goes: FP32 parts (1), the INT8 fine-tune's steps (``int8_fine_tune_steps``),
    INT8 calibration (1), DPU check (1).

    The FP32 parts are ``model``'s own. With ``params.int8_fine_tune_steps`` > 0 the INT8 parts
    come from a copy fine-tuned so that its backbone weights lie on the DPU's int8 grid
    (:func:`ml.export.qat.fine_tune_for_int8`; the manifest's ``quantization.fine_tune`` says
    how it went); with 0, from ``model`` itself.

    Args:
        model: the detector (eval mode is set).
        params: the ``export`` section (opset, num_rois, calibration method, INT8 fine-tune).
        calibration_images: RGB ``uint8 [H, W, 3]`` training images, all of the camera's size
            (which fixes the DPU input size); at least one.
        data_version: the data version the calibration images came from.
        model_info: where the model came from (registry name, version, run id, checkpoint sha256).
    """
    if not calibration_images:
        raise ExportError("INT8 calibration needs at least one image")
    shapes = {im.shape for im in calibration_images}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
        raise ExportError(f"calibration images must be RGB [H, W, 3] of one size, got {sorted(shapes)}")
    image_hw = calibration_images[0].shape[:2]
    model.eval()
    hw = input_size(image_hw, int(model.transform.min_size[-1]), int(model.transform.max_size),
                    int(model.transform.size_divisible))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tune_steps = params.int8_fine_tune_steps
    total = 3 + tune_steps
    step = progress or (lambda done, total: None)
    step(0, total)
    manifest = _export_fp32(model, out, hw, params, image_hw)
    step(1, total)
    # the FP32 parts are hashed now: calibration runs them through the (checking) edge runtime
    manifest.update(data_version=data_version, model=model_info or {},
                    sha256=_part_hashes(out, manifest, ["fp32"]))
    _write_manifest(out, manifest)
    if tune_steps:
        manifest["quantization"] = _quantize_fine_tuned(
            model, out, hw, image_hw, calibration_images, params,
            progress=lambda done, _: step(1 + done, total))
    else:
        manifest["quantization"] = {**_quantize(out, out, manifest, calibration_images, params),
                                    "fine_tune": None}
    step(2 + tune_steps, total)
    reports = [dpu_check.check_model(out / f) for part in ("backbone", "box_head")
               for f in manifest[part]["files"].values()]
    report = {"target": dpu_check.TARGET, "passed": all(r["passed"] for r in reports), "parts": reports}
    (out / REPORT).write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    manifest["dpu_report"] = {"file": REPORT, "passed": report["passed"],
                              "violations": sum(len(r["violations"]) for r in reports)}
    manifest["sha256"] = _part_hashes(out, manifest, PRECISIONS)
    _write_manifest(out, manifest)
    step(total, total)
    return manifest
