from concurrent.futures import ThreadPoolExecutor

from ml.registry import WEIGHTS_FILE, resolve_checkpoint
from ml.tracking import connect, ensure_experiment, register_checkpoint
from ml.workspace import Workspace


def _registered(client, tmp_path, name):
    """One version of ``name`` whose folder holds a weights file (bytes, not a model)."""
    exp = ensure_experiment(client, f"test-{name}", tmp_path / "artifacts")
    run = client.create_run(exp)
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / WEIGHTS_FILE).write_bytes(b"weights")
    version = register_checkpoint(client, run.info.run_id, name, folder, {})
    client.set_terminated(run.info.run_id)
    return version


def test_a_broken_leftover_cache_is_fetched_again(mlflow_uri, tmp_path):
    client = connect(mlflow_uri)
    version = _registered(client, tmp_path, "cache-leftover")
    ws = Workspace(tmp_path / "ws")
    leftover = ws.state_dir / "models" / f"cache-leftover-v{version.version}"
    leftover.mkdir(parents=True)
    (leftover / "half.tmp").write_bytes(b"x")  # a copy killed before its weights arrived

    weights, found = resolve_checkpoint(version.version, ws, client, "cache-leftover")

    assert found.version == version.version and weights.read_bytes() == b"weights"
    assert not (leftover / "half.tmp").exists()
    assert sorted(p.name for p in leftover.parent.iterdir()) == [leftover.name]  # no partials left


def test_fetches_of_one_version_at_once_never_take_a_file_from_another(mlflow_uri, tmp_path):
    """Each caller gets a weights file that stays; none deletes the copy another one returned."""
    client = connect(mlflow_uri)
    version = _registered(client, tmp_path, "cache-race")
    ws = Workspace(tmp_path / "ws")

    def fetch(_):
        weights, _ = resolve_checkpoint(version.version, ws, client, "cache-race")
        return weights

    with ThreadPoolExecutor(8) as pool:
        paths = list(pool.map(fetch, range(16)))

    assert len(set(paths)) == 1 and paths[0].read_bytes() == b"weights"
    assert sorted(p.name for p in paths[0].parent.parent.iterdir()) == [paths[0].parent.name]
