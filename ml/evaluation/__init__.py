"""Evaluation of a detector: running it (:mod:`.predict`), scoring its detections
(:mod:`.metrics`: per-class AP50 and mAP50:95 by COCO's evaluator, precision and recall at the
operating score, confusion, open-set counts), writing them in COCO's format (:mod:`.coco`) and
drawing them (:mod:`.drawing`). The names below are the package's interface."""

from ml.evaluation.coco import coco_detections, write_coco_detections
from ml.evaluation.drawing import detections_sheet, draw_detections, sheet_test_images
from ml.evaluation.metrics import EvaluationReport, evaluate, evaluate_predictions
from ml.evaluation.predict import Prediction, predict, predict_dataset

__all__ = ["EvaluationReport", "Prediction", "coco_detections", "detections_sheet",
           "draw_detections", "evaluate", "evaluate_predictions", "predict", "predict_dataset",
           "sheet_test_images", "write_coco_detections"]
