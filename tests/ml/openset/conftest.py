from __future__ import annotations

import pytest
import torch

from ml.config import ModelParams


def tiny_model_params(**overrides) -> ModelParams:
    values = dict(
        head_channels=16, min_size=64, max_size=96, rpn_pre_nms_top_n_train=60,
        rpn_post_nms_top_n_train=20, rpn_pre_nms_top_n_test=60, rpn_post_nms_top_n_test=20,
        rpn_batch_size_per_image=32, box_batch_size_per_image=16, box_score_thresh=0.0,
        box_detections_per_img=20, anchor_sizes=[16, 32, 64],
    )
    values.update(overrides)
    return ModelParams(**values)


@pytest.fixture
def tiny_params() -> ModelParams:
    return tiny_model_params()


@pytest.fixture
def batch() -> tuple[list[torch.Tensor], list[dict[str, torch.Tensor]]]:
    g = torch.Generator().manual_seed(0)
    images = [torch.rand(3, 64, 80, generator=g), torch.rand(3, 72, 64, generator=g)]
    targets = [
        {"boxes": torch.tensor([[8.0, 8.0, 40.0, 36.0]]), "labels": torch.tensor([1])},
        {"boxes": torch.tensor([[10.0, 12.0, 50.0, 60.0]]), "labels": torch.tensor([2])},
    ]
    return images, targets
