"""Each mask labeler on small simulated capture sessions (shadows, lamp gradient, exposure)."""

import numpy as np
import pytest

from ml.labeling import BackgroundLabeler, ClassicalLabeler, box_quality, iou, make_labeler


@pytest.mark.parametrize("kind", ["orange", "mug", "gear"])
def test_background_labeler_on_a_session(sim_sessions, truth_of, kind):
    session = sim_sessions[kind]
    results = BackgroundLabeler().label(session.images(), session.empty_image)
    quality = box_quality(results, truth_of(session))
    assert quality.n == 6
    assert quality.mean_iou > 0.85, [(r.image.name, r.box, r.flags) for r in results]
    assert quality.corloc == 1.0


def test_classical_labeler_on_sessions(sim_sessions, truth_of):
    ious = []
    for session in sim_sessions.values():
        truth = truth_of(session)
        for r in ClassicalLabeler().label(session.images()):
            ious.append(iou(r.box, truth[str(r.image)]))
    assert np.mean(ious) > 0.6  # the baseline: finds the object, shadows included at times


def test_reference_matters_for_the_background_labeler(sim_sessions, truth_of):
    """Against its empty.png the labeler is at least as good as with an estimated backdrop."""
    session = sim_sessions["orange"]
    truth = truth_of(session)
    with_ref = box_quality(BackgroundLabeler().label(session.images(), session.empty_image), truth)
    without = box_quality(BackgroundLabeler().label(session.images()), truth)
    assert with_ref.mean_iou >= without.mean_iou - 0.02


def test_make_labeler_by_name():
    assert make_labeler(name="classical").name == "classical"
    assert make_labeler().name == "background"
    with pytest.raises(ValueError, match="unknown labeler"):
        make_labeler(name="magic")
    with pytest.raises(ValueError, match="needs a checkpoint"):
        make_labeler(name="learned")
