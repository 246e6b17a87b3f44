"""Evaluation on hand-made predictions, where every number can be worked out by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ml.evaluation import (
    coco_detections,
    draw_detections,
    evaluate_predictions,
    predict,
    write_coco_detections,
)

CLASSES = ["apple", "lime"]


def _t(boxes, labels, unknown=None):
    out = {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
           "labels": torch.tensor(labels, dtype=torch.int64)}
    if unknown is not None:
        out["unknown_boxes"] = torch.tensor(unknown, dtype=torch.float32).reshape(-1, 4)
    return out


def _p(boxes, labels, scores):
    return {**_t(boxes, labels), "scores": torch.tensor(scores, dtype=torch.float32)}


TARGETS = [
    _t([[10, 10, 50, 50], [60, 10, 100, 50]], [1, 2]),
    _t([[20, 20, 60, 60]], [1]),
]


def test_perfect_predictions_score_one():
    preds = [_p(t["boxes"].tolist(), t["labels"].tolist(), [0.9] * len(t["labels"])) for t in TARGETS]
    report = evaluate_predictions(preds, TARGETS, CLASSES, score_threshold=0.5)
    table = report.per_class.set_index("class")
    assert list(report.per_class.columns[:6]) == ["class", "ap50", "ap50_95", "precision", "recall", "n_gt"]
    assert table.loc["apple", "ap50"] == pytest.approx(1.0)
    assert table.loc["lime", "ap50_95"] == pytest.approx(1.0)
    assert (table["precision"] == 1.0).all() and (table["recall"] == 1.0).all()
    assert table["n_gt"].tolist() == [2, 1]
    assert report.summary["map50"] == pytest.approx(1.0)
    assert report.summary["map50_95"] == pytest.approx(1.0)
    assert report.confusion.loc["apple", "apple"] == 2 and report.confusion.loc["lime", "lime"] == 1
    assert report.confusion.to_numpy().sum() == 3


def test_a_missing_box_lowers_recall_as_by_hand():
    # the second apple is not found: apple recall 1/2; AP50 = COCO's 101-point interpolation of
    # precision 1 up to recall 0.5 and 0 beyond: 51 / 101
    preds = [_p([[10, 10, 50, 50], [60, 10, 100, 50]], [1, 2], [0.9, 0.8]), _p([], [], [])]
    report = evaluate_predictions(preds, TARGETS, CLASSES, score_threshold=0.5)
    apple = report.per_class.set_index("class").loc["apple"]
    assert apple["recall"] == pytest.approx(0.5) and apple["precision"] == pytest.approx(1.0)
    assert apple["ap50"] == pytest.approx(51 / 101, abs=1e-4)
    assert apple["fn"] == 1
    assert report.summary["recall"] == pytest.approx(2 / 3)
    assert report.confusion.loc["apple", "missed"] == 1
    assert report.per_image["fn"].tolist() == [0, 1]


def test_both_coco_backends_score_alike():
    """``backend: auto`` takes faster_coco_eval (a dependency): it must score as pycocotools does
    on many detections of several classes, misses, doubles and wrong labels among them."""
    g = torch.Generator().manual_seed(0)
    preds, targets = [], []
    for _ in range(40):
        n = int(torch.randint(1, 4, (1,), generator=g))
        corner = torch.rand(n, 2, generator=g) * 200
        boxes = torch.cat([corner, corner + 30 + torch.rand(n, 2, generator=g) * 60], 1)
        labels = torch.randint(1, 3, (n,), generator=g)
        targets.append({"boxes": boxes, "labels": labels})
        guesses = boxes.repeat(10, 1) + torch.randn(10 * n, 4, generator=g) * 8
        wrong = torch.rand(10 * n, generator=g) < 0.3
        preds.append({"boxes": guesses, "scores": torch.rand(10 * n, generator=g),
                      "labels": torch.where(wrong, 3 - labels.repeat(10), labels.repeat(10))})
    reports = [evaluate_predictions(preds, targets, CLASSES, backend=b).per_class
               for b in ("pycocotools", "faster_coco_eval")]
    assert 0.1 < reports[0]["ap50"].min() < reports[0]["ap50"].max() < 0.99  # not a trivial case
    for column in ("ap50", "ap50_95"):
        assert reports[1][column].tolist() == pytest.approx(reports[0][column].tolist(), abs=1e-6)


def _random_detections(seed: int, images: int, classes: int):
    """Boxes of ``classes`` labels and noisy guesses around them (doubles, misses, wrong labels,
    a label no box has, images with nothing)."""
    g = torch.Generator().manual_seed(seed)
    preds, targets = [], []
    for _ in range(images):
        n = int(torch.randint(0, 4, (1,), generator=g))
        corner = torch.rand(n, 2, generator=g) * 200
        boxes = torch.cat([corner, corner + 5 + torch.rand(n, 2, generator=g) * 90], 1)
        targets.append({"boxes": boxes, "labels": torch.randint(1, classes + 1, (n,), generator=g)})
        m = int(torch.randint(0, 12, (1,), generator=g))
        near = torch.randint(0, max(n, 1), (m,), generator=g)
        guess = boxes[near] if n else torch.rand(m, 4, generator=g) * 100
        guess = guess + torch.randn(m, 4, generator=g) * 8
        guess = torch.cat([guess[:, :2], torch.maximum(guess[:, 2:], guess[:, :2] + 1)], 1)
        wrong = torch.randint(1, classes + 2, (m,), generator=g)
        right = targets[-1]["labels"][near] if n else wrong
        preds.append({"boxes": guess, "scores": torch.rand(m, generator=g),
                      "labels": torch.where(torch.rand(m, generator=g) < 0.3, wrong, right)})
    return preds, targets


@pytest.mark.parametrize("backend", ["pycocotools", "faster_coco_eval"])
def test_ap_is_what_torchmetrics_mean_average_precision_gives(backend):
    """objreg calls COCO's evaluators directly (torchmetrics took 1.6 s to import in every cold
    registration): per class and overall, at IoU 0.5 and 0.5:0.95, the figures are
    ``MeanAveragePrecision(class_metrics=True)``'s, up to its float32."""
    from torchmetrics.detection import MeanAveragePrecision

    classes = ["a", "b", "c", "d"]
    for seed in range(4):
        preds, targets = _random_detections(seed, 30, len(classes))
        ours = evaluate_predictions(preds, targets, classes, backend=backend)
        for column, thresholds, overall in (("ap50", [0.5], "map50"), ("ap50_95", None, "map50_95")):
            metric = MeanAveragePrecision(box_format="xyxy", iou_thresholds=thresholds,
                                          class_metrics=True, backend=backend)
            metric.update(preds, targets)
            theirs = metric.compute()
            per_class = dict(zip(theirs["classes"].tolist(), theirs["map_per_class"].tolist(), strict=True))
            expected = [per_class.get(k, -1.0) for k in range(1, len(classes) + 1)]
            expected = [v if v >= 0 else math.nan for v in expected]
            assert ours.per_class[column].tolist() == pytest.approx(expected, abs=1e-6, nan_ok=True)
            assert ours.summary[overall] == pytest.approx(float(theirs["map"]), abs=1e-6)
        assert 0.05 < np.nanmin(ours.per_class["ap50"]) < np.nanmax(ours.per_class["ap50"]) < 0.95


def test_operating_threshold_wrong_class_and_unknown_objects():
    targets = [_t([[10, 10, 50, 50]], [1], unknown=[[60, 60, 90, 90]])]
    preds = [_p(
        [[11, 11, 50, 50], [10, 10, 49, 50], [60, 60, 90, 90], [0, 0, 5, 5]],
        [2, 1, 1, 1],
        [0.95, 0.6, 0.7, 0.3],  # a confident wrong class, the right one, one on the unknown
    )]
    report = evaluate_predictions(preds, targets, CLASSES, score_threshold=0.5, iou_threshold=0.5)
    table = report.per_class.set_index("class")
    # apple: of 2 apple detections >= 0.5, one hits the apple -> precision 1/2, recall 1
    assert table.loc["apple", "precision"] == pytest.approx(0.5)
    assert table.loc["apple", "recall"] == pytest.approx(1.0)
    assert table.loc["lime", "fp"] == 1 and math.isnan(table.loc["lime", "recall"])
    c = report.confusion
    # class-agnostic: the lime (0.95) takes the apple; the 0.6 apple is left over (background);
    # the 0.7 apple lies on the unknown object; the 0.3 one is under the threshold
    assert c.loc["apple", "lime"] == 1
    assert c.loc["unknown", "apple"] == 1
    assert c.loc["background", "apple"] == 1
    assert c.to_numpy().sum() == 3
    assert report.summary["unknown_detections"] == 1


def test_ap_is_threshold_free_but_precision_is_not():
    preds = [
        _p([[10, 10, 50, 50], [60, 10, 100, 50]], [1, 2], [0.2, 0.2]),
        _p([[20, 20, 60, 60]], [1], [0.2]),
    ]
    report = evaluate_predictions(preds, TARGETS, CLASSES, score_threshold=0.5)
    assert report.summary["map50"] == pytest.approx(1.0)
    assert report.summary["recall"] == 0.0 and math.isnan(report.summary["precision"])


def test_coco_detections_format(tmp_path):
    preds = [_p([[10, 20, 50, 60]], [2], [0.876543219])]
    entries = coco_detections(preds, ["images/a.jpg"], CLASSES)
    assert entries == [{"image_id": 0, "file_name": "images/a.jpg", "category_id": 2,
                        "category_name": "lime", "bbox": [10.0, 20.0, 40.0, 40.0], "score": 0.87654}]
    path = write_coco_detections(preds, ["images/a.jpg"], CLASSES, tmp_path / "det.json",
                                 category_ids={"apple": 7, "lime": 9})
    assert json.loads(path.read_text())[0]["category_id"] == 9


def test_coco_detections_write_unknown_objects_with_their_norm():
    pred = {**_p([[10, 20, 50, 60], [0, 0, 5, 5]], [2, 1], [0.9, 0.6]),
            "feature_norm": torch.tensor([3.25, 20.0]), "unknown": torch.tensor([True, False])}
    unknown, known = coco_detections([pred], ["a.jpg"], CLASSES)
    assert unknown["category_name"] == "unknown" and unknown["category_id"] == 0
    assert unknown["known_as"] == "lime" and unknown["score"] == 0.9 and unknown["feature_norm"] == 3.25
    assert known["category_name"] == "apple" and "known_as" not in known and known["feature_norm"] == 20.0


class _FixedModel(torch.nn.Module):
    """Stands in for a detector: returns fixed detections, records the mode it ran in."""

    classes = CLASSES

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.modes = []

    def forward(self, images):
        self.modes.append(self.training)
        return [{"boxes": torch.tensor([[1.0, 1.0, 9.0, 9.0], [2.0, 2.0, 8.0, 8.0]]),
                 "labels": torch.tensor([1, 2]), "scores": torch.tensor([0.9, 0.4])} for _ in images]


def test_predict_thresholds_names_and_restores_mode():
    model = _FixedModel().train()
    images = [torch.rand(3, 10, 10), np.zeros((10, 12, 3), np.uint8)]
    out = predict(model, images, score_threshold=0.5)
    assert model.modes == [False] and model.training
    assert [p["class_names"] for p in out] == [["apple"], ["apple"]]
    assert out[0]["boxes"].shape == (1, 4)
    drawn = draw_detections(images[1], out[1], CLASSES)
    assert drawn.shape == (10, 12, 3) and drawn.dtype == np.uint8 and drawn.any()
    with pytest.raises(ValueError):
        predict(model, [np.zeros((10, 10), np.uint8)])


def test_detections_sheet_draws_each_picture_in_a_grid(tmp_path):
    import cv2

    from ml.evaluation import detections_sheet

    paths = []
    for i in range(5):
        path = tmp_path / f"v{i}.png"
        cv2.imwrite(str(path), np.full((60, 80, 3), 255, np.uint8))
        paths.append(path)
    found = {"boxes": torch.tensor([[10.0, 10.0, 50.0, 40.0]]), "labels": torch.tensor([1]),
             "scores": torch.tensor([0.9])}
    faint = {**found, "scores": torch.tensor([0.2])}  # under the threshold: not drawn
    sheet = detections_sheet(paths, [found, faint, found, found, found], ["kiwi"],
                             tmp_path / "out" / "sheet.jpg", 0.5, columns=2, tile_width=100)
    grid = cv2.imread(str(sheet))
    assert grid.shape[:2] == (3 * 75, 2 * 100)  # 5 tiles of 100 x 75 on 3 rows of 2
    first, second = grid[:75, :100], grid[:75, 100:]
    assert (first < 200).any(axis=2).sum() > 50  # the box and its label
    assert (second < 200).any(axis=2).sum() < 5  # plain white


def test_a_grid_pads_each_tile_to_the_tallest_and_fills_the_last_row():
    from ml.grid import tile_grid

    tiles = [np.full((h, 4, 3), v, np.uint8) for h, v in ((2, 10), (3, 20), (1, 30))]
    grid = tile_grid(tiles, columns=2, gap=1, fill=255)
    assert grid.shape == (2 * (3 + 1) + 1, 2 * (4 + 1) + 1, 3)
    assert (grid[1:3, 1:5] == 10).all() and (grid[3, 1:5] == 255).all()  # padded under the short one
    assert (grid[1:4, 6:10] == 20).all()
    assert (grid[5, 1:5] == 30).all() and (grid[5:8, 6:10] == 255).all()  # the blank last tile
    with pytest.raises(ValueError, match="at least one tile"):
        tile_grid([], columns=2)
