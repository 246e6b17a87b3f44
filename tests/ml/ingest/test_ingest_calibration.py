"""The calibrated defaults: no good view refused (simulated kinds and seeds, real ETH-80 views),
every synthetic bad one caught (strong blur, over/under exposure, one colour, duplicates).
The full measurement over all sessions is ``python -m benchmarks.ingest``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ml.config import IngestParams, SimParams
from ml.ingest import ingest_captures
from ml.ingest.calibration import BAD_KINDS, bad_counts, session_views
from ml.sim import capture_session
from tests.conftest import shared_data

SESSIONS = [("lemon", 11), ("bolt", 12)]


@pytest.fixture(scope="module")
def sim_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    return [capture_session(root / f"{k}-{s}", k, SimParams(), seed=s, views_per_side=3).root
            for k, s in SESSIONS]


def test_no_simulated_view_is_refused_and_every_synthetic_bad_one_is_caught(tmp_path, sim_sessions):
    params = IngestParams(min_images=6)
    rng = np.random.default_rng(0)
    for k, folder in enumerate(sim_sessions):
        result = ingest_captures(folder, None, tmp_path / "st", tmp_path / "q", params, f"s{k}")
        assert result.n_quarantined == 0, result.quarantined.reason.tolist()
        counts = bad_counts(session_views(folder), params, rng)
        for kind in BAD_KINDS[:5]:
            caught, tried = counts[kind]
            assert caught == tried, (folder.name, kind, counts[kind])


def test_no_real_eth80_view_is_refused(tmp_path):
    root = shared_data("eth80")
    params = IngestParams()
    for category in ("apple", "car", "cow", "cup", "pear"):
        folder = sorted(p for p in (root / category).iterdir() if p.is_dir())[-1]
        result = ingest_captures(folder, None, tmp_path / "st", tmp_path / "q", params, folder.name)
        assert result.n_accepted == 41, result.quarantined.reason.tolist()


def test_the_margins_hold_on_one_real_view():
    """Each bad version of a real view fails exactly the check meant for it."""
    from ml.ingest import BadImage, judge, measure, work_copy

    view = cv2.imread(str(sorted(shared_data("eth80", "cow", "cow1").glob("*.png"))[0]))
    params = IngestParams()
    judge(measure(work_copy(view, params.work_side_px)), params)  # the good one passes
    cases = {"blurred": cv2.GaussianBlur(view, (0, 0), 2.56),
             "overexposed": cv2.convertScaleAbs(view, alpha=3),
             "underexposed": cv2.convertScaleAbs(view, alpha=0.125),
             "one-colour": np.full_like(view, 120)}
    for check, bad in cases.items():
        with pytest.raises(BadImage) as err:
            judge(measure(work_copy(bad, params.work_side_px)), params)
        assert err.value.check == check
