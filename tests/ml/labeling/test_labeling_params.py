"""The ``label`` section of params.yaml."""

import pytest

from ml.config import LabelParams, Params, ParamsError, parse_params


def test_defaults_are_registered_in_params():
    assert Params().label == LabelParams()
    assert LabelParams().labeler == "background"


def test_values_are_validated_with_the_key_named():
    with pytest.raises(ParamsError, match=r"label\.labeler"):
        parse_params({"label": {"labeler": "magic"}})
    with pytest.raises(ParamsError, match=r"label\.slack_pct"):
        parse_params({"label": {"slack_pct": 2.0}})
    with pytest.raises(ParamsError, match=r"label\.bogus: unknown key"):
        parse_params({"label": {"bogus": 1}})
    with pytest.raises(ParamsError, match="odd"):
        parse_params({"label": {"threshold_block_size": 50}})


def test_auto_merge_is_resolved_per_labeler():
    from ml.labeling import BackgroundLabeler, ClassicalLabeler

    assert ClassicalLabeler().params.merge == "none"
    assert BackgroundLabeler().params.merge == "cluster"
    assert ClassicalLabeler(LabelParams(merge="all")).params.merge == "all"
