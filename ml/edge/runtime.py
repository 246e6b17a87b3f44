"""The edge runtime: run an export bundle with onnxruntime + numpy (no torch).

RoIAlign runs as onnxruntime's ``RoiAlign`` op by default (``roi_backend="numpy"``: the numpy
one in :mod:`ml.edge.ops`); both give torchvision's numbers.

A bundle (written by :func:`ml.export.bundle.export_bundle`) is a folder holding
``manifest.json``, the two DPU parts as ONNX (FP32 and INT8) and the DPU checker report. On the
board the ONNX parts would be compiled for the DPU; here onnxruntime's CPU provider runs them and
:mod:`ml.edge.ops` is the ARM core's share. The manifest's ``sha256`` section
(``{file name: hex digest}``) records every part file; a part whose bytes hash otherwise is
refused before onnxruntime sees it.

Per image: RGB ``uint8 [H, W, 3]`` -> normalise, resize (torchvision's rule: short side to
``min_size``, long side at most ``max_size``), zero-pad to the fixed input -> **DPU part 1**
(backbone + FPN + RPN head) -> anchors, decoding, top-n, NMS (RPN proposals) -> RoIAlign per
FPN level -> **DPU part 2** (the box head, ``num_rois`` RoIs a call) -> softmax, decoding,
per-class NMS -> boxes in the input image's pixels, each with ||F(x)|| of its RoI (the box
head's ``box_features`` output) for the manifest's unknown-object rule.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ml.edge import ops

BODY_TOP = "body_top"  # the backbone part's output of the body's coarsest map (ml.export.parts)

MANIFEST = "manifest.json"
FORMAT = "objreg-edge-bundle"
PRECISIONS = ("fp32", "int8")


_REDUCERS = {"mean": np.mean, "max": np.max}  # the manifest's body_pool.reduce, by name


class BundleError(ValueError):
    """A bundle folder that is missing, incomplete or of another format."""


@dataclass
class Detections:
    """One image's detections: ``boxes`` float32 ``[n, 4]`` (x1, y1, x2, y2 input pixels),
    ``labels`` int64 ``[n]`` (1-based into the manifest's classes), ``scores`` float32 ``[n]``,
    ``feature_norms`` float32 ``[n]`` (||F(x)|| of the detection's RoI; NaN for a bundle exported
    before the box head gave F), ``roi_index`` int64 ``[n]`` (its RoI), ``body_features``
    float32 ``[n, C]`` (the body's coarsest map under each box, RoI-aligned and averaged, as
    ``ml.detector.features.pool_body`` does; None for a bundle without ``body_top``), and seconds
    spent in the DPU parts and on the CPU part."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    feature_norms: np.ndarray
    roi_index: np.ndarray
    body_features: np.ndarray | None = None  # [n, C] (the body's map under each box), or None
    dpu_s: float = 0.0
    cpu_s: float = 0.0
    class_names: list[str] = field(default_factory=list)


def read_manifest(bundle: str | Path) -> dict:
    """The bundle's manifest, after checking its format."""
    path = Path(bundle) / MANIFEST
    if not path.is_file():
        raise BundleError(f"{bundle}: not an export bundle (no {MANIFEST})")
    manifest = json.loads(path.read_text(encoding="utf-8"))
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{path}: format is {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def file_sha256(path: str | Path) -> str:
    """The hex sha256 of a file's bytes (hashlib only: the edge has no torch)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_part(bundle: str | Path, manifest: dict, name: str) -> bytes:
    """The bytes of part file ``name`` once they hash to the manifest's ``sha256[name]``.

    The checked bytes are the ones returned (and given to onnxruntime), so a file swapped after
    the check is never run.
    """
    path = Path(bundle) / name
    if "sha256" not in manifest:
        raise BundleError(f"{Path(bundle) / MANIFEST}: no sha256 section (exported before part files "
                          "were hashed): re-export the bundle")
    want = manifest["sha256"].get(name)
    if not want:
        raise BundleError(f"{path}: the manifest records no sha256 for {name} (re-export the bundle)")
    data = path.read_bytes()
    got = hashlib.sha256(data).hexdigest()
    if got != want:
        raise BundleError(f"{path}: sha256 {got[:12]}... differs from the manifest's {want[:12]}... "
                          "(the file was tampered with or comes from another export)")
    return data


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as RGB ``uint8 [H, W, 3]`` (OpenCV decodes, as on the board)."""
    import cv2  # the board has OpenCV; importing it lazily keeps ml.edge.ops light

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class EdgeDetector:
    """The bundle at ``bundle`` in ``precision`` ``fp32`` or ``int8``; call :meth:`detect`."""

    def __init__(self, bundle: str | Path, precision: str = "fp32", *, threads: int = 0,
                 roi_backend: str = "onnxruntime") -> None:
        if precision not in PRECISIONS:
            raise BundleError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if roi_backend not in ("onnxruntime", "numpy"):
            raise ValueError(f"roi_backend must be onnxruntime or numpy, got {roi_backend!r}")
        self.roi_backend = roi_backend
        self.root = Path(bundle)
        self.manifest = read_manifest(self.root)
        self.precision = precision
        self.classes: list[str] = list(self.manifest["classes"])
        # The unknown-object rule was fitted on FP32 features. Plain INT8's differ too much for
        # it (the body features by 37-39 % of their size: the body rule took torch's decision on
        # 35 % and 91 % of the detections, sim and ETH-80, benchmarks.export_speed 2026-12-19).
        # INT8 parts fine-tuned onto the int8 grid (ml.export.qat) reproduce the FP32 body maps,
        # and INT8 then takes torch's decision on 99 % and more of the detections it shares.
        rule = self.manifest.get("unknown_rejection")
        fine_tuned = bool((self.manifest.get("quantization") or {}).get("fine_tune"))
        self.unknown_rejection: dict | None = rule if precision == "fp32" or fine_tuned else None
        self.unknown_note = ("not checked at INT8 (the bundle's INT8 parts were not fine-tuned; "
                             "the model's rule was fitted on FP32 features)"
                             if rule and self.unknown_rejection is None else None)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        if precision == "int8":
            # Run the QDQ graph as written, as the DPU computes it. onnxruntime's fused x86 int8
            # kernels (ORT_ENABLE_EXTENDED and up) saturate 16-bit partial sums when weights use
            # the full int8 range: 10x the output error on tests/ml/export's small conv net.
            options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        self._options = options
        self._roi_sessions: dict[float, ort.InferenceSession] = {}
        self.backbone = self._session("backbone", options)
        self.box_head = self._session("box_head", options)
        self._anchors: list[np.ndarray] | None = None

    def _session(self, part: str, options: ort.SessionOptions) -> ort.InferenceSession:
        name = self.manifest[part]["files"].get(self.precision)
        if not name or not (self.root / name).is_file():
            raise BundleError(f"{self.root}: the {self.precision} {part} part is missing")
        model = read_part(self.root, self.manifest, name)
        return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])

    # -- stages ---------------------------------------------------------------------------
    def preprocess(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """``uint8 [H, W, 3]`` -> the padded input ``[1, 3, IH, IW]`` and the resized (h, w)."""
        spec = self.manifest["input"]
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 [H, W, 3] image, got {rgb.dtype} {rgb.shape}")
        h, w = rgb.shape[:2]
        scale = min(spec["min_size"] / min(h, w), spec["max_size"] / max(h, w))
        out_h, out_w = int(np.floor(h * scale)), int(np.floor(w * scale))
        if out_h > spec["height"] or out_w > spec["width"]:
            raise ValueError(f"a {w}x{h} image resizes to {out_w}x{out_h}, larger than the bundle's "
                             f"fixed input {spec['width']}x{spec['height']}")
        image = rgb.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)
        mean = np.asarray(spec["mean"], dtype=np.float32)[:, None, None]
        std = np.asarray(spec["std"], dtype=np.float32)[:, None, None]
        image = ops.resize_bilinear((image - mean) / std, out_h, out_w)
        padded = np.zeros((1, 3, spec["height"], spec["width"]), dtype=np.float32)
        padded[0, :, :out_h, :out_w] = image
        return padded, (out_h, out_w)

    def anchors(self) -> list[np.ndarray]:
        """Anchors per RPN level, ``[h * w * A, 4]`` each (the input size is fixed: computed once)."""
        if self._anchors is None:
            spec = self.manifest["anchors"]
            self._anchors = [
                ops.grid_anchors(np.asarray(cell, dtype=np.float32), tuple(grid), tuple(stride))
                for cell, grid, stride in zip(spec["cell_anchors"], spec["grid_sizes"], spec["strides"],
                                              strict=True)
            ]
        return self._anchors

    def proposals(self, objectness: list[np.ndarray], deltas: list[np.ndarray],
                  image_hw: tuple[int, int]) -> np.ndarray:
        """``RegionProposalNetwork.filter_proposals`` for one image: ``[n, 4]`` proposals."""
        rpn = self.manifest["rpn"]
        boxes, scores, levels = [], [], []
        per_level = zip(objectness, deltas, self.anchors(), strict=True)
        for level, (obj, delta, anchors) in enumerate(per_level):
            a = obj.shape[1]
            logits = obj[0].transpose(1, 2, 0).reshape(-1)  # (h, w, A) order, like the anchors
            d = delta[0].reshape(a, 4, *delta.shape[2:]).transpose(2, 3, 0, 1).reshape(-1, 4)
            top = np.argsort(-logits, kind="stable")[: min(rpn["pre_nms_top_n"], logits.size)]
            boxes.append(ops.decode_boxes(d[top], anchors[top], tuple(rpn["box_coder_weights"]))[:, 0])
            scores.append(ops.sigmoid(logits[top]))
            levels.append(np.full(top.size, level))
        boxes_all = ops.clip_boxes(np.concatenate(boxes), image_hw)
        scores_all, levels_all = np.concatenate(scores), np.concatenate(levels)
        keep = ops.remove_small(boxes_all, rpn["min_size"])
        keep = keep[scores_all[keep] >= rpn["score_thresh"]]
        kept = ops.batched_nms(boxes_all[keep], scores_all[keep], levels_all[keep], rpn["nms_thresh"])
        return boxes_all[keep][kept[: rpn["post_nms_top_n"]]]

    def pool(self, features: dict[str, np.ndarray], rois: np.ndarray,
             image_hw: tuple[int, int]) -> np.ndarray:
        """``MultiScaleRoIAlign`` for one image: ``[n, C, k, k]`` pooled features."""
        spec = self.manifest["roi_align"]
        maps = [features[name][0].transpose(1, 2, 0) for name in spec["featmap_names"]]  # HWC
        # torchvision infers each map's scale from its size over the resized image's size
        scales = [2.0 ** round(float(np.log2(m.shape[0] / image_hw[0]))) for m in maps]
        k_min, k_max = int(-np.log2(scales[0])), int(-np.log2(scales[-1]))
        levels = ops.roi_levels(rois, k_min, k_max)
        out = np.zeros((rois.shape[0], maps[0].shape[2], spec["output_size"], spec["output_size"]),
                       dtype=np.float32)
        for level, (name, fmap, scale) in enumerate(zip(spec["featmap_names"], maps, scales, strict=True)):
            idx = np.nonzero(levels == level)[0]
            if not idx.size:
                continue
            if self.roi_backend == "numpy":
                out[idx] = ops.roi_align(fmap, rois[idx], spec["output_size"], scale, spec["sampling_ratio"])
            else:
                session = self._roi_session(scale)
                out[idx] = session.run(None, {"x": features[name], "rois": rois[idx],
                                              "batch": np.zeros(idx.size, np.int64)})[0]
        return out

    def _roi_session(self, scale: float) -> ort.InferenceSession:
        """onnxruntime's RoiAlign (``output_half_pixel`` = torchvision's ``aligned=False``) for one
        map scale: the same numbers as :func:`ops.roi_align`, about 3x faster on this CPU."""
        if scale not in self._roi_sessions:
            spec = self.manifest["roi_align"]
            model = ops.roi_align_model(spec["output_size"], scale, spec["sampling_ratio"])
            self._roi_sessions[scale] = ort.InferenceSession(model, self._options,
                                                             providers=["CPUExecutionProvider"])
        return self._roi_sessions[scale]

    def run_box_head(self, pooled: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DPU part 2 in fixed batches of ``num_rois`` (the last one zero-padded): class logits,
        box deltas and ||F(x)|| per RoI (NaN when the part has no ``box_features`` output)."""
        n, r = pooled.shape[0], self.manifest["box_head"]["num_rois"]
        logits, deltas, norms = [], [], []
        for start in range(0, max(n, 1), r):
            chunk = pooled[start:start + r]
            batch = np.zeros((r, *pooled.shape[1:]), dtype=np.float32)
            batch[: chunk.shape[0]] = chunk
            cls, box, *features = self.box_head.run(None, {self.manifest["box_head"]["input"]: batch})
            logits.append(cls.reshape(r, -1)[: chunk.shape[0]])
            deltas.append(box.reshape(r, -1)[: chunk.shape[0]])
            norm = (np.linalg.norm(features[0].reshape(r, -1), axis=1) if features
                    else np.full(r, np.nan, dtype=np.float32))
            norms.append(norm[: chunk.shape[0]].astype(np.float32))
        return np.concatenate(logits), np.concatenate(deltas), np.concatenate(norms)

    def postprocess(self, logits: np.ndarray, deltas: np.ndarray, rois: np.ndarray,
                    image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``RoIHeads.postprocess_detections`` for one image, in resized-image pixels: boxes,
        scores, labels and each detection's RoI index."""
        spec = self.manifest["detections"]
        k = logits.shape[1]
        boxes = ops.clip_boxes(ops.decode_boxes(deltas, rois, tuple(spec["box_coder_weights"])), image_hw)
        scores = ops.softmax(logits)
        labels = np.broadcast_to(np.arange(k), scores.shape)
        boxes, scores = boxes[:, 1:].reshape(-1, 4), scores[:, 1:].reshape(-1)
        labels = labels[:, 1:].reshape(-1)
        keep = np.nonzero(scores > spec["score_thresh"])[0]
        keep = keep[ops.remove_small(boxes[keep], spec["min_size"])]
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        kept = ops.batched_nms(boxes, scores, labels, spec["nms_thresh"])
        if spec.get("one_name_iou") is not None:  # bundles before the key: off
            kept = kept[ops.nms(boxes[kept], scores[kept], spec["one_name_iou"])]
        kept = kept[: spec["detections_per_img"]]
        roi = (keep[kept] // (k - 1)).astype(np.int64)  # rows were [RoI, class 1..K-1] flattened
        return boxes[kept], scores[kept].astype(np.float32), labels[kept].astype(np.int64), roi

    # -- the whole pipeline ---------------------------------------------------------------
    def run_backbone(self, padded: np.ndarray) -> tuple[dict[str, np.ndarray], list, list]:
        """DPU part 1: feature maps by name (with ``body_top`` when the part gives it),
        objectness and deltas per RPN level."""
        spec = self.manifest["backbone"]
        outputs = dict(zip(spec["outputs"], self.backbone.run(None, {spec["input"]: padded}), strict=True))
        levels = range(len(spec["feature_names"]))
        maps = {n: outputs[f"feat_{n}"] for n in spec["feature_names"]}
        if BODY_TOP in outputs:
            maps[BODY_TOP] = outputs[BODY_TOP]
        return (maps, [outputs[f"objectness_{i}"] for i in levels],
                [outputs[f"rpn_deltas_{i}"] for i in levels])

    def body_features(self, features: dict[str, np.ndarray], boxes: np.ndarray,
                      padded_width: int) -> np.ndarray | None:
        """``[n, kC]``: ``body_top`` under each box (resized-image pixels), RoI-aligned, then
        each of the manifest's reductions (``mean``, ``max``) over the cells, concatenated; None
        when the bundle has no ``body_top``. A bundle without ``reduce`` averaged only."""
        top = features.get(BODY_TOP)
        if top is None:
            return None
        spec = self.manifest["body_pool"]
        reduce = spec.get("reduce", ["mean"])
        if not len(boxes):
            return np.zeros((0, top.shape[1] * len(reduce)), dtype=np.float32)
        pooled = ops.roi_align(top[0].transpose(1, 2, 0), boxes, spec["output_size"],
                               top.shape[-1] / padded_width, spec["sampling_ratio"], spec["aligned"])
        return np.concatenate([_REDUCERS[r](pooled, axis=(2, 3)) for r in reduce], axis=1).astype(np.float32)

    def pooled_rois(self, rgb: np.ndarray) -> np.ndarray:
        """Up to the box head's input (what INT8 calibration of part 2 needs): ``[n, C, k, k]``."""
        padded, hw = self.preprocess(rgb)
        features, objectness, deltas = self.run_backbone(padded)
        return self.pool(features, self.proposals(objectness, deltas, hw), hw)

    def detect(self, rgb: np.ndarray) -> Detections:
        """Detections of one RGB ``uint8 [H, W, 3]`` image, boxes in its pixels."""
        t0 = time.perf_counter()
        padded, hw = self.preprocess(rgb)
        t1 = time.perf_counter()
        features, objectness, deltas = self.run_backbone(padded)
        t2 = time.perf_counter()
        rois = self.proposals(objectness, deltas, hw)
        pooled = self.pool(features, rois, hw)
        t3 = time.perf_counter()
        logits, box_deltas, norms = self.run_box_head(pooled)
        t4 = time.perf_counter()
        boxes, scores, labels, roi = self.postprocess(logits, box_deltas, rois, hw)
        body = self.body_features(features, boxes, padded.shape[-1])
        ratio = np.asarray([rgb.shape[1] / hw[1], rgb.shape[0] / hw[0]] * 2, dtype=np.float32)
        boxes = (boxes * ratio).astype(np.float32)
        t5 = time.perf_counter()
        return Detections(boxes, labels, scores, norms[roi], roi, body, dpu_s=(t2 - t1) + (t4 - t3),
                          cpu_s=(t1 - t0) + (t3 - t2) + (t5 - t4),
                          class_names=[self.classes[i - 1] for i in labels.tolist()])
