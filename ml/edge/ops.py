"""The CPU part of the split detector, in numpy: what the board's ARM core runs around the DPU.

Each function re-states one torchvision operation (named in its docstring) with the same
arithmetic, so the edge runtime reproduces the torch model; ``tests/ml/edge`` checks each one
against torchvision. Boxes are float32 ``[n, 4]`` ``(x1, y1, x2, y2)`` pixels throughout.
"""

from __future__ import annotations

import math

import numpy as np

BBOX_XFORM_CLIP = math.log(1000.0 / 16)  # torchvision BoxCoder's clamp on dw, dh


def resize_bilinear(image: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """``F.interpolate(mode="bilinear", align_corners=False)`` of a ``[C, H, W]`` float32 image."""
    def axis(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src = (np.arange(n_out, dtype=np.float32) + 0.5) * np.float32(n_in / n_out) - 0.5
        src = np.maximum(src, 0.0)
        low = src.astype(np.int64)
        high = np.minimum(low + 1, n_in - 1)
        return low, high, (src - low).astype(np.float32)

    y0, y1, ly = axis(image.shape[1], out_h)
    x0, x1, lx = axis(image.shape[2], out_w)
    rows = image[:, y0, :] * (1 - ly)[None, :, None] + image[:, y1, :] * ly[None, :, None]
    return rows[:, :, x0] * (1 - lx) + rows[:, :, x1] * lx


def grid_anchors(cell_anchors: np.ndarray, grid: tuple[int, int], stride: tuple[int, int]) -> np.ndarray:
    """``AnchorGenerator.grid_anchors`` for one map: ``[H * W * A, 4]``, order (y, x, anchor)."""
    ys = np.arange(grid[0], dtype=np.float32) * stride[0]
    xs = np.arange(grid[1], dtype=np.float32) * stride[1]
    sy, sx = np.meshgrid(ys, xs, indexing="ij")
    shifts = np.stack([sx.ravel(), sy.ravel(), sx.ravel(), sy.ravel()], axis=1)
    return (shifts[:, None, :] + cell_anchors[None, :, :].astype(np.float32)).reshape(-1, 4)


def decode_boxes(deltas: np.ndarray, boxes: np.ndarray, weights: tuple[float, ...]) -> np.ndarray:
    """``BoxCoder.decode_single``: deltas ``[n, 4k]`` on boxes ``[n, 4]`` -> ``[n, k, 4]``."""
    widths = boxes[:, 2] - boxes[:, 0]
    heights = boxes[:, 3] - boxes[:, 1]
    ctr_x = boxes[:, 0] + 0.5 * widths
    ctr_y = boxes[:, 1] + 0.5 * heights
    wx, wy, ww, wh = (np.float32(w) for w in weights)
    d = deltas.reshape(deltas.shape[0], -1, 4)
    dx, dy = d[..., 0] / wx, d[..., 1] / wy
    dw = np.minimum(d[..., 2] / ww, np.float32(BBOX_XFORM_CLIP))
    dh = np.minimum(d[..., 3] / wh, np.float32(BBOX_XFORM_CLIP))
    pcx = dx * widths[:, None] + ctr_x[:, None]
    pcy = dy * heights[:, None] + ctr_y[:, None]
    half_w = np.float32(0.5) * (np.exp(dw) * widths[:, None])
    half_h = np.float32(0.5) * (np.exp(dh) * heights[:, None])
    return np.stack([pcx - half_w, pcy - half_h, pcx + half_w, pcy + half_h], axis=-1).astype(np.float32)


def clip_boxes(boxes: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """``box_ops.clip_boxes_to_image``."""
    h, w = image_hw
    out = boxes.copy()
    out[..., 0::2] = np.clip(out[..., 0::2], 0, w)
    out[..., 1::2] = np.clip(out[..., 1::2], 0, h)
    return out


def remove_small(boxes: np.ndarray, min_size: float) -> np.ndarray:
    """``box_ops.remove_small_boxes``: indices of boxes at least ``min_size`` wide and high."""
    wide = (boxes[:, 2] - boxes[:, 0]) >= min_size
    return np.nonzero(wide & ((boxes[:, 3] - boxes[:, 1]) >= min_size))[0]


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """``torchvision.ops.nms``: kept indices by decreasing score (greedy, IoU > threshold drops)."""
    order = np.argsort(-scores, kind="stable")
    x1, y1, x2, y2 = (boxes[:, i] for i in range(4))
    areas = (x2 - x1) * (y2 - y1)
    keep = []
    while order.size:
        i, rest = order[0], order[1:]
        keep.append(i)
        w = np.maximum(0.0, np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]))
        h = np.maximum(0.0, np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]))
        inter = w * h
        iou = inter / (areas[i] + areas[rest] - inter)
        order = rest[~(iou > iou_threshold)]
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, groups: np.ndarray,
                iou_threshold: float) -> np.ndarray:
    """``torchvision.ops.batched_nms``: NMS within each group, kept indices by decreasing score."""
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    # torchvision's coordinate trick: boxes of different groups can never overlap
    offsets = groups.astype(np.float32) * (boxes.max() + 1)
    return nms(boxes + offsets[:, None], scores, iou_threshold)


def roi_levels(rois: np.ndarray, k_min: int, k_max: int) -> np.ndarray:
    """``poolers.LevelMapper`` (canonical 224 px at level 4): the map index of each RoI."""
    area = (rois[:, 2] - rois[:, 0]) * (rois[:, 3] - rois[:, 1])
    target = np.floor(4 + np.log2(np.sqrt(area) / 224.0) + np.float32(1e-6))
    return (np.clip(target, k_min, k_max) - k_min).astype(np.int64)


def _sample_axis(start: np.ndarray, size: np.ndarray, bins: int, grid: int, limit: int):
    """Sample positions along one axis for every RoI and their two taps + weights (torchvision)."""
    step = (size / bins)[:, None]
    idx = np.arange(bins * grid, dtype=np.float32)
    pos = start[:, None] + (idx // grid) * step + ((idx % grid) + 0.5) * step / grid  # [R, bins*grid]
    valid = (pos >= -1.0) & (pos <= limit)
    pos = np.maximum(pos, 0.0)
    low = pos.astype(np.int64)
    at_edge = low >= limit - 1
    low = np.where(at_edge, limit - 1, low)
    high = np.where(at_edge, limit - 1, low + 1)
    pos = np.where(at_edge, low.astype(np.float32), pos)
    frac = pos - low
    return low, high, ((1 - frac) * valid).astype(np.float32), (frac * valid).astype(np.float32)


def roi_align(feature_hwc: np.ndarray, rois: np.ndarray, output_size: int, spatial_scale: float,
              sampling_ratio: int, aligned: bool = False) -> np.ndarray:
    """``torchvision.ops.roi_align`` of one map ``[H, W, C]`` -> ``[R, C, k, k]`` (``aligned``:
    pixel centres at half-integers, as torchvision's ``aligned=True``).

    ``sampling_ratio`` must be > 0 (the detector uses 2): a fixed grid per bin keeps this a few
    vectorised gathers instead of a loop over RoIs.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"roi_align: sampling_ratio must be > 0, got {sampling_ratio}")
    h, w, c = feature_hwc.shape
    r = rois.shape[0]
    scaled = rois.astype(np.float32) * np.float32(spatial_scale) - np.float32(0.5 if aligned else 0.0)
    smallest = 0.0 if aligned else 1.0
    roi_w = np.maximum(scaled[:, 2] - scaled[:, 0], smallest)
    roi_h = np.maximum(scaled[:, 3] - scaled[:, 1], smallest)
    yl, yh, wyl, wyh = _sample_axis(scaled[:, 1], roi_h, output_size, sampling_ratio, h)
    xl, xh, wxl, wxh = _sample_axis(scaled[:, 0], roi_w, output_size, sampling_ratio, w)
    out = np.zeros((r, yl.shape[1], xl.shape[1], c), dtype=np.float32)
    for ys, wy in ((yl, wyl), (yh, wyh)):
        for xs, wx in ((xl, wxl), (xh, wxh)):
            taps = feature_hwc[ys[:, :, None], xs[:, None, :]]  # [R, Sy, Sx, C]
            out += taps * (wy[:, :, None] * wx[:, None, :])[..., None]
    g = sampling_ratio
    out = out.reshape(r, output_size, g, output_size, g, c).mean(axis=(2, 4))
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def roi_align_model(output_size: int, spatial_scale: float, sampling_ratio: int) -> bytes:
    """A one-node ONNX graph: ``RoiAlign(x [1, C, H, W], rois [n, 4], batch [n]) -> [n, C, k, k]``
    with torchvision's ``aligned=False`` rule (``output_half_pixel``), serialised."""
    from onnx import TensorProto, helper  # only the graph builder; no torch anywhere

    node = helper.make_node("RoiAlign", ["x", "rois", "batch"], ["y"], mode="avg",
                            output_height=output_size, output_width=output_size,
                            sampling_ratio=sampling_ratio, spatial_scale=float(spatial_scale),
                            coordinate_transformation_mode="output_half_pixel")
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, None, None, None]),
              helper.make_tensor_value_info("rois", TensorProto.FLOAT, [None, 4]),
              helper.make_tensor_value_info("batch", TensorProto.INT64, [None])]
    output = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    graph = helper.make_graph([node], "roi_align", inputs, [output])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 16)]).SerializeToString()


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax of ``[n, k]`` logits."""
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))
