"""Post-processing (merge, slack, clip) against hand-computed boxes."""

import pytest

from ml.config import LabelParams
from ml.labeling.postprocess import add_slack, clip, clusters, merge, postprocess, union

PARTS = [(10, 10, 50, 40), (45, 20, 80, 60), (200, 200, 220, 230)]  # two touching, one far


def test_union_of_boxes():
    assert union(PARTS[:2]) == (10, 10, 80, 60)
    with pytest.raises(ValueError):
        union([])


def test_clusters_group_touching_boxes_and_keep_far_ones_apart():
    assert clusters(PARTS, gap=0) == [[0, 1], [2]]
    # 5 px apart: joined only when the gap allows it
    apart = [(0, 0, 10, 10), (15, 0, 25, 10)]
    assert clusters(apart, gap=4) == [[0], [1]]
    assert clusters(apart, gap=6) == [[0, 1]]


def test_merge_modes():
    assert merge(PARTS, "all", 0) == (10, 10, 220, 230)
    assert merge(PARTS, "cluster", 0) == (10, 10, 80, 60)
    assert merge(PARTS, "none", 0) == (10, 10, 50, 40)
    assert merge([], "all", 0) is None
    with pytest.raises(ValueError):
        merge(PARTS, "bogus", 0)


def test_slack_in_pixels_and_percent():
    assert add_slack((10, 20, 110, 70), 3, 0.0) == (7, 17, 113, 73)
    # 10 % of 100 wide = 10, of 50 high = 5; plus 2 px
    assert add_slack((10, 20, 110, 70), 2, 0.1) == (-2, 13, 122, 77)
    # a fraction of a pixel is rounded up: 5 % of 30 = 1.5 -> 2
    assert add_slack((0, 0, 30, 30), 0, 0.05) == (-2, -2, 32, 32)


def test_clip_to_the_image():
    assert clip((-5, -3, 50, 40), 40, 30) == (0, 0, 40, 30)
    assert clip((50, 50, 60, 60), 40, 30) is None


def test_postprocess_merges_adds_slack_and_clips():
    params = LabelParams(merge="cluster", slack_px=4, slack_pct=0.0)
    assert postprocess(PARTS, 78, 300, params) == (6, 6, 78, 64)
    assert postprocess([], 100, 100, params) is None
