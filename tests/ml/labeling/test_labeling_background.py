"""Reference-background differencing on constructed images: shadows are not object."""

import cv2
import numpy as np
import pytest

from ml.config import LabelParams
from ml.labeling import NO_OBJECT, BackgroundLabeler, iou
from ml.labeling.background import difference, estimate_reference

W, H = 240, 180
OBJECT = (60, 60, 120, 120)  # x1, y1, x2, y2 of a coloured square
SHADOW = (110, 60, 200, 150)  # the shadow it casts, to the lower right (overlaps the object)


def _paper(seed: int = 0) -> np.ndarray:
    """Off-white paper with a lamp gradient and a little noise (BGR float)."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(0.85, 1.0, W, dtype=np.float32)[None, :, None]
    ys = np.linspace(1.0, 0.9, H, dtype=np.float32)[:, None, None]
    paper = np.array([225, 232, 236], np.float32) * xs * ys
    return paper + rng.normal(0, 1.5, (H, W, 3)).astype(np.float32)


def _scene(shadow_factor=0.55, gain=(1.0, 1.0, 1.0), colour=(40, 60, 200), seed=1):
    """A view: paper with a soft neutral shadow (same chromaticity, darker) and a coloured
    square on top, under another exposure / white balance ``gain``."""
    img = _paper(seed)
    shade = np.ones((H, W), np.float32)
    x1, y1, x2, y2 = SHADOW
    shade[y1:y2, x1:x2] = shadow_factor
    shade = cv2.GaussianBlur(shade, (0, 0), 2.0)
    img *= shade[..., None]
    x1, y1, x2, y2 = OBJECT
    img[y1:y2, x1:x2] = colour
    img *= np.asarray(gain, np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _write(tmp_path, name, image):
    path = tmp_path / name
    cv2.imwrite(str(path), image)
    return path


def _rgb_difference_box(view: np.ndarray, ref: np.ndarray, threshold: float = 30.0):
    """What plain RGB differencing finds: every pixel that changed by > threshold."""
    diff = np.abs(view.astype(np.float32) - ref.astype(np.float32)).sum(axis=2)
    ys, xs = np.nonzero(diff > threshold)
    return (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)


def test_the_shadow_is_not_taken_for_object(tmp_path):
    ref = _paper(0).clip(0, 255).astype(np.uint8)
    view = _scene()
    # Plain RGB differencing takes the shadow for object (the failure this labeler avoids) ...
    assert iou(_rgb_difference_box(view, ref), OBJECT) < 0.6
    # ... chromaticity + brightness ratio does not.
    result = BackgroundLabeler().label([_write(tmp_path, "v.png", view)],
                                       _write(tmp_path, "empty.png", ref))[0]
    assert iou(result.box, OBJECT) > 0.9, result
    assert result.flags == ()


def test_exposure_and_white_balance_changes_are_normalised(tmp_path):
    ref = _paper(0).clip(0, 255).astype(np.uint8)
    view = _scene(gain=(1.12, 1.0, 0.9))
    result = BackgroundLabeler().label([_write(tmp_path, "v.png", view)],
                                       _write(tmp_path, "empty.png", ref))[0]
    assert iou(result.box, OBJECT) > 0.9, result
    # an empty view under another exposure is empty
    empty = (_paper(3) * np.float32(0.87)).clip(0, 255).astype(np.uint8)
    nothing = BackgroundLabeler().label([_write(tmp_path, "e.png", empty)],
                                        _write(tmp_path, "empty.png", ref))[0]
    assert nothing.box is None and nothing.flags == (NO_OBJECT,)


def test_a_grey_object_much_darker_than_a_shadow_is_found(tmp_path):
    ref = _paper(0).clip(0, 255).astype(np.uint8)
    view = _scene(colour=(50, 52, 53))  # neutral: only the brightness ratio tells
    result = BackgroundLabeler().label([_write(tmp_path, "v.png", view)],
                                       _write(tmp_path, "empty.png", ref))[0]
    assert iou(result.box, OBJECT) > 0.9, result


def test_difference_is_brightness_free():
    ref = np.full((4, 4, 3), [100.0, 150.0, 200.0], np.float32)
    chroma, ratio = difference(ref * np.float32(0.5), ref)
    assert np.allclose(chroma, 0.0, atol=1e-6)
    assert np.allclose(ratio, 0.5)


def test_without_reference_on_a_coloured_backdrop(tmp_path):
    """No empty.png: the backdrop (blue cloth, darker towards the bottom) is estimated."""
    rows = np.linspace(1.0, 0.7, H, dtype=np.float32)[:, None, None]
    cloth = np.array([150, 70, 50], np.float32) * rows * np.ones((1, W, 1), np.float32)
    x1, y1, x2, y2 = OBJECT
    cloth[y1:y2, x1:x2] = (60, 200, 220)  # a yellow box
    estimated = estimate_reference(cloth + 3, LabelParams())
    assert np.abs(estimated[:, :20] - cloth[:, :20] - 3).max() < 3
    result = BackgroundLabeler().label([_write(tmp_path, "c.png", cloth.astype(np.uint8))])[0]
    assert iou(result.box, OBJECT) > 0.9, result


@pytest.mark.parametrize("work_size", [64, 320])
def test_refinement_recovers_full_resolution(tmp_path, work_size):
    ref = _paper(0).clip(0, 255).astype(np.uint8)
    result = BackgroundLabeler(LabelParams(work_size=work_size)).label(
        [_write(tmp_path, "v.png", _scene())], _write(tmp_path, "empty.png", ref))[0]
    assert iou(result.box, OBJECT) > 0.93, result


def _session(tmp_path, shadow_factor, offsets, n=6):
    """Views of the square at moving places, its shadow displaced by ``offsets[i]`` (dx, dy)."""
    paths, truths = [], []
    for i in range(n):
        img = _paper(10 + i)
        shade = np.ones((H, W), np.float32)
        mx, my = 10 * (i % 3) - 10, 8 * (i // 3) - 4
        dx, dy = offsets[i]
        x1, y1, x2, y2 = OBJECT[0] + mx, OBJECT[1] + my, OBJECT[2] + mx, OBJECT[3] + my
        shade[y1 + dy:y2 + dy, x1 + dx:x2 + dx] = shadow_factor
        img *= cv2.GaussianBlur(shade, (0, 0), 2.0)[..., None]
        img[y1:y2, x1:x2] = (40, 60, 200)
        paths.append(_write(tmp_path, f"v{i}.png", np.clip(img, 0, 255).astype(np.uint8)))
        truths.append((x1, y1, x2, y2))
    return paths, truths, _write(tmp_path, "empty.png", _paper(0).clip(0, 255).astype(np.uint8))


def test_a_session_with_dark_shadows_lowers_the_shadow_floor(tmp_path):
    paths, truths, ref = _session(tmp_path, 0.35, [(40, 30)] * 6)  # darker than the 0.5 floor
    fixed = BackgroundLabeler(LabelParams(shadow_floor="fixed")).label(paths, ref)
    assert np.mean([iou(r.box, t) for r, t in zip(fixed, truths, strict=True)]) < 0.7
    labeler = BackgroundLabeler()
    results = labeler.label(paths, ref)
    assert 0.15 < labeler.shadow_floor < 0.35
    assert min(iou(r.box, t) for r, t in zip(results, truths, strict=True)) > 0.9


def test_dark_regions_that_turn_with_the_object_keep_the_floor(tmp_path):
    turning = [(40, 30), (-40, 30), (40, -30), (-40, -30), (0, 45), (0, -45)]
    paths, _, ref = _session(tmp_path, 0.35, turning)
    labeler = BackgroundLabeler()
    labeler.label(paths, ref)
    assert labeler.shadow_floor == LabelParams().shadow_min_ratio
