"""The labeler registers as its own MLflow model with the champion alias."""

import pytest
import torch

from ml.config import ModelParams
from ml.detector import build_detector, save_checkpoint
from ml.labeling.registry import LABELER_MODEL_NAME, register_labeler
from ml.tracking import connect, ensure_experiment, get_version

TINY = ModelParams(head_channels=16, min_size=64, max_size=96, anchor_sizes=[16, 32, 64])


def test_register_labeler(tmp_path, mlflow_uri):
    torch.manual_seed(0)
    path = tmp_path / "labeler.pt"
    save_checkpoint(build_detector(["object"], TINY), path)
    client = connect(mlflow_uri)
    experiment = ensure_experiment(client, "labeler-test", tmp_path / "artifacts")
    run_id = client.create_run(experiment).info.run_id
    version = register_labeler(client, run_id, path, tags={"base_version": "3"})
    assert version.name == LABELER_MODEL_NAME
    assert version.tags["role"] == "labeler" and version.tags["base_version"] == "3"
    assert get_version(client, LABELER_MODEL_NAME, "champion").version == version.version

    several = tmp_path / "two.pt"
    save_checkpoint(build_detector(["a", "b"], TINY), several)
    with pytest.raises(ValueError, match="one class"):
        register_labeler(client, run_id, several)
