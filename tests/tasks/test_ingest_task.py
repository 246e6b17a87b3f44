"""tasks.ingest: uncached tasks over ml.ingest; the quarantine becomes a Prefect table artifact
(read back from a real Prefect API)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from prefect import Task, flow
from prefect.cache_policies import NO_CACHE

import tasks.ingest as ti
from ml.config import IngestParams, SimParams
from ml.sim import capture_session
from ml.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ml" / "ingest"))
from ingest_helpers import textured  # noqa: E402


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cap") / "s"
    capture_session(root, "lime", SimParams(image_width=320, image_height=240), seed=4, views_per_side=6)
    (root / "front" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really")
    return root


def test_every_task_is_uncached():
    found = {t.name: t for t in vars(ti).values() if isinstance(t, Task)}
    assert set(found) == {"ingest-captures", "capture-camera"}
    assert all(t.cache_policy is NO_CACHE for t in found.values())


def test_ingest_task_without_artifact_and_the_table_rows(tmp_path, session):
    result = ti.ingest_captures_task.fn(Workspace(tmp_path), session, None, IngestParams(min_images=10), "s1",
                                        artifact_key=None)
    assert result.n_accepted == 12 and result.staging == tmp_path / ".objreg/staging/s1"
    rows = ti.quarantine_table(result)
    assert rows == [{"file": "front/broken.jpg", "check": "decode", "reason": rows[0]["reason"]}]
    assert "not a decodable image" in rows[0]["reason"]


def test_capture_camera_task_takes_params_frames(tmp_path):
    import cv2

    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    for k in range(10):
        writer.write(textured(160, 120, seed=k))
    writer.release()
    params = IngestParams(camera_frames=4, camera_interval_s=0.2)
    paths = ti.capture_camera.fn(str(video), tmp_path / "out", params)
    assert len(paths) == 4


@pytest.mark.slow  # starts a temporary Prefect server (~30 s)
def test_the_quarantine_is_a_prefect_table_artifact(tmp_path, session):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.testing.utilities import prefect_test_harness

    @flow
    def ingest_flow() -> int:
        return ti.ingest_captures_task(Workspace(tmp_path), session, None, IngestParams(min_images=10), "s2",
                                       artifact_key="ingest-test").n_quarantined

    with prefect_test_harness(server_startup_timeout=90):
        assert ingest_flow() == 1
        with get_client(sync_client=True) as client:
            key = ArtifactFilterKey(any_=["ingest-test"])
            found = client.read_artifacts(artifact_filter=ArtifactFilter(key=key))
    assert len(found) == 1 and found[0].type == "table"
    assert "front/broken.jpg" in str(found[0].data) and "not a decodable image" in str(found[0].data)
