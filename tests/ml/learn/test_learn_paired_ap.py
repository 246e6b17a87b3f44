"""The gate's spread: AP50 re-weighted over draws of the gate images is COCO's reference
evaluator's (pycocotools) AP50 at unit weights, and an image drawn twice counts twice."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
import torch

from ml.learn.paired_ap import bootstrap_ap, match_class, resample_weights, weighted_ap


def _scene(rng: np.random.Generator, classes: int = 3):
    """A gate image: 0-3 boxes, and detections near some of them, plus strays, random scores."""
    n = int(rng.integers(0, 4))
    xy = rng.uniform(0, 150, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(20, 60, (n, 2))], axis=1)
    labels = rng.integers(1, classes + 1, n)
    det_boxes, det_labels = [], []
    for box, label in zip(boxes, labels, strict=True):
        for _ in range(int(rng.integers(0, 3))):  # duplicates, some off by a lot
            det_boxes.append(box + rng.normal(0, 8, 4))
            det_labels.append(label if rng.random() < 0.8 else rng.integers(1, classes + 1))
    for _ in range(int(rng.integers(0, 3))):
        xy = rng.uniform(0, 150, 2)
        det_boxes.append(np.concatenate([xy, xy + 30]))
        det_labels.append(rng.integers(1, classes + 1))
    det = np.asarray(det_boxes, np.float32).reshape(-1, 4)
    det[:, 2:] = np.maximum(det[:, 2:], det[:, :2] + 1)
    target = {"boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
              "labels": torch.as_tensor(labels, dtype=torch.long)}
    prediction = {"boxes": torch.as_tensor(det), "labels": torch.as_tensor(det_labels, dtype=torch.long),
                  "scores": torch.as_tensor(rng.uniform(0.05, 1.0, len(det)), dtype=torch.float32)}
    return prediction, target


def coco_ap50(predictions, targets, n_classes: int) -> dict[int, float]:
    """Per-class AP at IoU 0.5 from pycocotools' COCOeval, fed directly (-1: no box)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gt = {"images": [{"id": i} for i in range(len(targets))], "annotations": [],
          "categories": [{"id": c} for c in range(1, n_classes + 1)]}
    dt = []
    for i, (p, t) in enumerate(zip(predictions, targets, strict=True)):
        for (x1, y1, x2, y2), label in zip(t["boxes"].tolist(), t["labels"].tolist(), strict=True):
            gt["annotations"].append({"id": len(gt["annotations"]) + 1, "image_id": i, "iscrowd": 0,
                                      "category_id": label, "bbox": [x1, y1, x2 - x1, y2 - y1],
                                      "area": (x2 - x1) * (y2 - y1)})
        for (x1, y1, x2, y2), label, score in zip(p["boxes"].tolist(), p["labels"].tolist(),
                                                 p["scores"].tolist(), strict=True):
            dt.append({"image_id": i, "category_id": label, "bbox": [x1, y1, x2 - x1, y2 - y1],
                       "score": score})
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO()
        coco.dataset = gt
        coco.createIndex()
        evaluator = COCOeval(coco, coco.loadRes(dt), "bbox")
        evaluator.params.iouThrs = np.array([0.5])
        evaluator.evaluate()
        evaluator.accumulate()
    precision = evaluator.eval["precision"][0, :, :, 0, 2]  # [recall, class] at area all, 100 dets
    return {c + 1: float(precision[:, c].mean()) if (precision[:, c] > -1).all() else -1.0
            for c in range(n_classes)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unit_weights_give_cocos_ap50(seed):
    rng = np.random.default_rng(seed)
    predictions, targets = zip(*(_scene(rng) for _ in range(60)), strict=True)
    reference = coco_ap50(predictions, targets, 3)
    ours = bootstrap_ap(predictions, targets, ["a", "b", "c"], np.ones((1, 60)))
    for label, name in enumerate(["a", "b", "c"], start=1):
        assert ours[name][0] == pytest.approx(reference[label], abs=1e-9), name


def test_an_image_drawn_twice_counts_as_two_copies_of_it():
    rng = np.random.default_rng(5)
    predictions, targets = zip(*(_scene(rng) for _ in range(30)), strict=True)
    weights = np.zeros((1, 30))
    weights[0, [0, *range(10, 30)]] = 1
    weights[0, 3], weights[0, 7] = 2, 3
    drawn = [i for i in range(30) for _ in range(int(weights[0, i]))]
    reference = coco_ap50([predictions[i] for i in drawn], [targets[i] for i in drawn], 3)
    ours = bootstrap_ap(predictions, targets, ["a", "b", "c"], weights)
    for label, name in enumerate(["a", "b", "c"], start=1):
        assert ours[name][0] == pytest.approx(reference[label], abs=1e-9), name


def test_a_class_without_boxes_in_a_draw_is_not_measured_and_draws_are_seeded():
    box = torch.tensor([[10.0, 10.0, 50.0, 50.0]])
    predictions = [{"boxes": box, "labels": torch.tensor([1]), "scores": torch.tensor([0.9])},
                   {"boxes": box, "labels": torch.tensor([1]), "scores": torch.tensor([0.8])}]
    targets = [{"boxes": box, "labels": torch.tensor([1])},
               {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}]
    matches = match_class(predictions, targets, 1, 2)
    ap = weighted_ap(matches, np.array([[1, 1], [0, 2], [2, 0]]))
    assert ap[0] == pytest.approx(1.0) and np.isnan(ap[1]) and ap[2] == pytest.approx(1.0)
    assert (resample_weights(40, 5, seed=3) == resample_weights(40, 5, seed=3)).all()
    assert (resample_weights(40, 5, seed=3).sum(axis=1) == 40).all()
