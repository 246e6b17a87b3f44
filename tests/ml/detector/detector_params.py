"""Tiny detector settings shared by the detector tests."""

from __future__ import annotations

from ml.config import ModelParams


def tiny_params(**overrides) -> ModelParams:
    values = dict(
        head_channels=16, min_size=64, max_size=96, rpn_pre_nms_top_n_train=60,
        rpn_post_nms_top_n_train=20, rpn_pre_nms_top_n_test=60, rpn_post_nms_top_n_test=20,
        rpn_batch_size_per_image=32, box_batch_size_per_image=16, box_score_thresh=0.0,
        box_detections_per_img=20, anchor_sizes=[16, 32, 64],
    )
    if "backbone" in overrides:  # another backbone: its own default weights (packaged or none)
        values["backbone_weights"] = ModelParams.weights_for(overrides["backbone"])
    values.update(overrides)
    return ModelParams(**values)
