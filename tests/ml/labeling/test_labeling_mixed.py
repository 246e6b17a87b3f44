"""Mixed captures: simulated sessions with known objects beside the new one, or two copies of it,
labelled by the background labeler and resolved with a champion's detections."""

from pathlib import Path

import pandas as pd
import pytest
import torch

from ml.config import LabelParams, SimParams
from ml.dataset.classes import ClassRegistry
from ml.dataset.manifest import assign_class_ids, rows_frame, validate
from ml.labeling import LOW_CONFIDENCE, SEVERAL_OBJECTS, BackgroundLabeler, iou, manifest_rows
from ml.labeling.mixed import holds_known, known_class, object_groups, resolve_mixed, resolve_session
from ml.sim.session import capture_session

KNOWN = ("apple", "lime")


def _session(root: Path, kind: str, **mixed):
    session = capture_session(root, kind, SimParams(), 5, views_per_side=3, **mixed)
    results = BackgroundLabeler(LabelParams()).label(session.images(), session.empty_image)
    return session.ground_truth(), results


def _truth_of(truth: pd.DataFrame, result) -> pd.DataFrame:
    rel = f"{result.image.parent.name}/{result.image.name}"
    return truth[truth["file"] == rel]


def _champion_sees(truth: pd.DataFrame, names=KNOWN, score=0.95) -> dict:
    """What a champion that knows ``names`` reports: their true boxes (shifted a little) at
    ``score``, as :func:`ml.evaluation.predict` returns detections."""
    rows = truth[truth["class_name"].isin(names)]
    boxes = torch.tensor(rows[["x1", "y1", "x2", "y2"]].to_numpy(float) + [2, -1, 1, 2], dtype=torch.float32)
    return {"boxes": boxes.reshape(-1, 4), "scores": torch.full((len(rows),), score),
            "class_names": list(rows["class_name"])}


@pytest.fixture(scope="module")
def beside(tmp_path_factory):
    return _session(tmp_path_factory.mktemp("mixed") / "pear", "pear", beside=KNOWN)


def test_a_session_beside_known_objects_lists_every_object_in_its_truth(beside):
    truth, results = beside
    assert len(results) == 6
    for result in results:
        assert sorted(_truth_of(truth, result)["class_name"]) == ["apple", "lime", "pear"]


def test_the_labeler_alone_flags_every_mixed_view(beside):
    _, results = beside
    assert all(SEVERAL_OBJECTS in r.flags for r in results)


def test_the_champion_names_the_known_objects_and_the_new_one_is_boxed(beside):
    truth, results = beside
    detections = [_champion_sees(_truth_of(truth, r)) for r in results]
    resolved = resolve_session(results, detections, LabelParams())
    for result in resolved:
        gt = _truth_of(truth, result)
        pear = tuple(gt[gt["class_name"] == "pear"][["x1", "y1", "x2", "y2"]].iloc[0])
        assert SEVERAL_OBJECTS not in result.flags and result.extra_boxes == ()
        assert LOW_CONFIDENCE not in result.flags  # the confidence now counts every object found
        assert iou(result.box, pear) >= 0.8, (result.image.name, result.box, pear)
        assert sorted(name for _, name in result.known_objects) == ["apple", "lime"]


def test_an_unsure_champion_leaves_the_view_flagged_when_it_names_everything(beside):
    """A champion that calls the new object by a known name too (a look-alike) resolves nothing:
    the view says nothing trustworthy about the new object."""
    truth, results = beside
    result = results[0]
    everything = _champion_sees(_truth_of(truth, result), names=("apple", "lime", "pear"))
    everything["class_names"] = ["apple" if n == "pear" else n for n in everything["class_names"]]
    assert resolve_mixed(result, everything, LabelParams()) == result
    below = _champion_sees(_truth_of(truth, result), score=0.6)  # under mixed_known_score 0.8
    assert known_class(result.raw_boxes[0], below, 0.8, 0.5) is None
    # the known ones named, the new one half known (a known class at 0.4, over mixed_new_max_score)
    half = _champion_sees(_truth_of(truth, result), names=("apple", "lime", "pear"))
    half["class_names"] = ["apple" if n == "pear" else n for n in half["class_names"]]
    half["scores"] = torch.tensor([0.4 if n == "pear" else 0.95 for n in _truth_of(truth, result)
                                   .query("class_name in ('apple', 'lime', 'pear')")["class_name"]])
    assert resolve_mixed(result, half, LabelParams()) == result
    assert resolve_mixed(result, half, LabelParams(mixed_new_max_score=0.5)) != result


def test_two_copies_of_the_new_object_are_both_boxed(tmp_path):
    truth, results = _session(tmp_path / "kiwi", "kiwi", copies=2)
    nothing = {"boxes": torch.zeros((0, 4)), "scores": torch.zeros(0), "class_names": []}
    resolved = resolve_session(results, [nothing] * len(results), LabelParams())
    for result in resolved:
        gt = _truth_of(truth, result)[["x1", "y1", "x2", "y2"]].to_numpy()
        assert len(result.boxes) == 2 and not result.known_objects
        for true in gt:  # each copy found by one of the boxes
            assert max(iou(tuple(true), box) for box in result.boxes) >= 0.8


def test_two_new_boxes_in_a_session_of_one_object_keep_their_flag(beside, tmp_path):
    """Among views that show one new object, a view that comes apart into two unknown groups is
    not taken for two copies."""
    truth, results = beside
    _, pair_views = _session(tmp_path / "kiwi", "kiwi", copies=2)
    session = [*results, pair_views[0]]
    detections = [_champion_sees(_truth_of(truth, r)) for r in results]
    nothing = {"boxes": torch.zeros((0, 4)), "scores": torch.zeros(0), "class_names": []}
    resolved = resolve_session(session, [*detections, nothing], LabelParams())
    assert all(SEVERAL_OBJECTS not in r.flags for r in resolved[:-1]) and resolved[-1] == pair_views[0]
    assert SEVERAL_OBJECTS in resolved[-1].flags


def test_a_resolved_view_becomes_manifest_rows_of_both_classes(beside, tmp_path):
    truth, results = beside
    resolved = resolve_mixed(results[0], _champion_sees(_truth_of(truth, results[0])), LabelParams())
    rows = rows_frame(manifest_rows([resolved], "pear", "background", "s1", "train"))
    assert sorted(rows["class_name"]) == ["apple", "lime", "pear"]
    assert set(rows.loc[rows["class_name"] != "pear", "box_source"]) == {"auto:champion"}
    classes = ClassRegistry()
    assert len(validate(assign_class_ids(rows, classes), classes)) == 3  # rows that agree on their image


def test_a_group_holding_a_known_object_without_being_it_leaves_the_view_flagged(beside):
    """Objects touching make one group; a known detection inside it (IoU under 0.5 with the
    group) says so, and the view is not resolved."""
    truth, results = beside
    result = results[0]
    pear_group = next(box for box, _, whole in object_groups(result, LabelParams()) if whole
                      and known_class(box, _champion_sees(_truth_of(truth, result)), 0.8, 0.5) is None)
    x1, y1, x2, y2 = pear_group
    inside = (x1, y1, (x1 + x2) // 2, (y1 + y2) // 2)  # a quarter of the group: IoU 0.25
    touching = _champion_sees(_truth_of(truth, result))
    touching["boxes"] = torch.cat([touching["boxes"], torch.tensor([inside], dtype=torch.float32)])
    touching["scores"] = torch.cat([touching["scores"], torch.tensor([0.9])])
    touching["class_names"] = [*touching["class_names"], "apple"]
    assert holds_known(pear_group, touching, 0.8)
    assert not holds_known(pear_group, _champion_sees(_truth_of(truth, result)), 0.8)
    assert resolve_mixed(result, touching, LabelParams()) == result
