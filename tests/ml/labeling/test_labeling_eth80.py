"""Real ETH-80 views (blue cloth, no empty shot): skipped when ../shared/data is absent."""

from pathlib import Path

import pandas as pd
import pytest

from ml.labeling import BackgroundLabeler, ClassicalLabeler, box_quality

ETH80 = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "eth80"


def _instance(name: str):
    if not (ETH80 / "boxes.csv").is_file():
        pytest.skip(f"real image data not available: {ETH80} is absent")
    root = ETH80
    boxes = pd.read_csv(root / "boxes.csv")
    views = boxes[boxes["instance"] == name]
    truth = {str(root / f): (a, b, c, d) for f, a, b, c, d in
             zip(views.image, views.xmin, views.ymin, views.xmax, views.ymax, strict=True)}
    return [root / f for f in views.image], truth


def test_background_labeler_on_a_real_instance():
    images, truth = _instance("cup4")
    quality = box_quality(BackgroundLabeler().label(images), truth)
    assert quality.n == 41
    assert quality.mean_iou > 0.85 and quality.corloc > 0.95


def test_classical_labeler_handles_the_blue_cloth():
    images, truth = _instance("apple4")
    assert box_quality(ClassicalLabeler().label(images), truth).mean_iou > 0.85
