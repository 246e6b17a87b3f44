import pytest

from ml.config import Params
from ml.workspace import Workspace, WorkspaceError, find_workspace, find_workspace_if_any


def test_found_upwards_from_a_subfolder(tmp_path):
    (tmp_path / "params.yaml").write_text("{}\n")
    sub = tmp_path / "a" / "b"
    sub.mkdir(parents=True)
    assert find_workspace(start=sub).root == tmp_path.resolve()


def test_explicit_folder_without_params_is_refused(tmp_path):
    with pytest.raises(WorkspaceError, match="no params.yaml there"):
        find_workspace(tmp_path)


def test_environment_variable_is_used(tmp_path, monkeypatch):
    (tmp_path / "params.yaml").write_text("{}\n")
    monkeypatch.setenv("OBJREG_WORKSPACE", str(tmp_path))
    assert find_workspace().root == tmp_path.resolve()


def test_no_workspace_anywhere(tmp_path, monkeypatch):
    monkeypatch.delenv("OBJREG_WORKSPACE", raising=False)
    with pytest.raises(WorkspaceError, match="objreg init"):
        find_workspace(start=tmp_path)


def test_state_paths_live_in_the_workspace(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    ws, params = Workspace(tmp_path), Params()
    assert ws.mlflow_tracking_uri(params) == f"sqlite:///{tmp_path / 'mlflow.db'}"
    assert ws.prefect_home(params) == tmp_path / ".prefect"
    assert ws.dvc_remote_url(params) == str(tmp_path / ".dvc-remote")


def test_remote_urls_and_tracking_server_are_kept(tmp_path, monkeypatch):
    ws = Workspace(tmp_path)
    params = Params.model_validate({"workspace": {"dvc_remote": "s3://bucket/objreg"}})
    assert ws.dvc_remote_url(params) == "s3://bucket/objreg"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert ws.mlflow_tracking_uri(params) == "http://127.0.0.1:5000"


def test_a_command_that_works_without_a_workspace_gets_none_only_when_none_was_named(tmp_path, monkeypatch):
    monkeypatch.delenv("OBJREG_WORKSPACE", raising=False)
    monkeypatch.chdir(tmp_path)
    assert find_workspace_if_any() is None
    with pytest.raises(WorkspaceError, match="no params.yaml there"):
        find_workspace_if_any(tmp_path)  # named, but not a workspace: an error, not the defaults
    monkeypatch.setenv("OBJREG_WORKSPACE", str(tmp_path / "gone"))
    with pytest.raises(WorkspaceError, match="no params.yaml there"):
        find_workspace_if_any()
    (tmp_path / "params.yaml").write_text("{}\n")
    monkeypatch.delenv("OBJREG_WORKSPACE")
    assert find_workspace_if_any().root == tmp_path.resolve()
