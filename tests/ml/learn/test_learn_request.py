"""The learn request: built once, it carries exactly the learn-object flow's arguments."""

from __future__ import annotations

import dataclasses
import inspect
import json

import pytest

from ml.learn.request import LearnRequest


def test_the_request_names_every_argument_of_the_flow_and_nothing_else():
    from flows.learn_object import learn_object

    flow_args = inspect.signature(learn_object.fn).parameters
    assert [f.name for f in dataclasses.fields(LearnRequest)] == list(flow_args)
    assert {p.kind for p in flow_args.values()} == {inspect.Parameter.KEYWORD_ONLY}
    with pytest.raises(TypeError):
        LearnRequest("/ws", "kiwi")  # by keyword only: no call can put an argument in the wrong place


def test_a_request_is_frozen_and_travels_as_json():
    request = LearnRequest(workspace="/ws", label="kiwi", captures="/cap/front",
                           captures_back="/cap/back", time_budget_s=45.0, triggered_at=1.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        request.label = "pear"
    assert LearnRequest(**json.loads(json.dumps(request.arguments()))) == request
    assert request.folders == ["/cap/front", "/cap/back"]
    assert LearnRequest(workspace="/ws", label="kiwi", camera="0").folders == []
