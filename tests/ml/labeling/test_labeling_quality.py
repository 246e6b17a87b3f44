"""Quality flags, each triggered by a constructed case, and the accepted/flagged split."""

from pathlib import Path

from ml.config import LabelParams
from ml.labeling import (
    AREA_OUTLIER,
    LOW_CONFIDENCE,
    NO_OBJECT,
    SEVERAL_OBJECTS,
    TOUCHES_BORDER,
    LabelResult,
    image_flags,
    session_flags,
    split_flagged,
)

P = LabelParams(merge="all", min_confidence=0.5, border_margin_px=1, cluster_gap_px=6,
                area_outlier_factor=2.0)
W, H = 200, 100


def test_a_clean_box_has_no_flag():
    assert image_flags([(50, 20, 120, 80)], 0.9, W, H, P) == ()


def test_no_object():
    assert image_flags([], 0.0, W, H, P) == (NO_OBJECT,)


def test_several_disjoint_objects():
    assert SEVERAL_OBJECTS in image_flags([(10, 10, 40, 40), (120, 10, 150, 40)], 0.9, W, H, P)
    # two parts of one object (touching) are one object
    assert image_flags([(10, 10, 40, 40), (38, 10, 70, 40)], 0.9, W, H, P) == ()


def test_touches_border():
    assert image_flags([(0, 20, 50, 60)], 0.9, W, H, P) == (TOUCHES_BORDER,)
    assert image_flags([(100, 20, 199, 60)], 0.9, W, H, P) == (TOUCHES_BORDER,)
    assert image_flags([(2, 2, 198, 98)], 0.9, W, H, P) == ()


def test_low_confidence():
    assert image_flags([(50, 20, 120, 80)], 0.3, W, H, P) == (LOW_CONFIDENCE,)


def _result(name, box, flags=()):
    return LabelResult(Path(name), box, 0.9, (box,) if box else (), tuple(flags), W, H)


def test_area_outlier_against_the_session_median():
    results = [_result(f"{i}.png", (10, 10, 50, 50)) for i in range(4)]  # area 1600
    results.append(_result("big.png", (0, 0, 100, 100)))  # 10000 > 2 x 1600
    results.append(_result("small.png", (10, 10, 30, 30)))  # 400 < 1600 / 2
    results.append(_result("none.png", None, [NO_OBJECT]))
    flagged = {r.image.name: r.flags for r in session_flags(results, 2.0)}
    assert flagged["big.png"] == (AREA_OUTLIER,)
    assert flagged["small.png"] == (AREA_OUTLIER,)
    assert flagged["0.png"] == ()
    assert flagged["none.png"] == (NO_OBJECT,)


def test_split_flagged_keeps_order():
    results = [_result("a.png", (1, 1, 5, 5)), _result("b.png", None, [NO_OBJECT]),
               _result("c.png", (1, 1, 5, 5))]
    accepted, flagged = split_flagged(results)
    assert [r.image.name for r in accepted] == ["a.png", "c.png"]
    assert [r.image.name for r in flagged] == ["b.png"]
