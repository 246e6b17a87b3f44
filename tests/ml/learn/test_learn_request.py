"""The learn request: built once, it carries exactly the learn-object flow's arguments."""

from __future__ import annotations

import dataclasses
import inspect
import json

import pytest

from ml.learn.request import LearnRequest


def test_the_request_names_every_argument_of_the_flow_and_nothing_else():
    from flows.learn_object import learn_object

    flow_args = list(inspect.signature(learn_object.fn).parameters)
    assert [f.name for f in dataclasses.fields(LearnRequest)] == flow_args


def test_a_request_is_frozen_and_travels_as_json():
    request = LearnRequest("/ws", "kiwi", "/cap/front", "/cap/back", time_budget_s=45.0,
                           triggered_at=1.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        request.label = "pear"
    assert LearnRequest(**json.loads(json.dumps(request.arguments()))) == request
    assert request.folders == ["/cap/front", "/cap/back"]
    assert LearnRequest("/ws", "kiwi", camera="0").folders == []
