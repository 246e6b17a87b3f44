from __future__ import annotations

import pytest
import torch

from ml.config import ModelParams
from tests.ml.detector.detector_params import tiny_params as tiny_model_params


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
