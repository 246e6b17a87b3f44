"""DataRepo with real git + real DVC in temp workspaces (copies of one initialised template)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from filelock import FileLock

from ml.config import WorkspaceParams
from ml.dataset.change import DataChange
from ml.dataset.importers import import_labelme
from ml.dataset.manifest import make_rows, rows_frame, write_manifest
from ml.dataset.versioning import DataChangeError, DataRepo, DataRepoError, normalize_version
from ml.faults import ENV, POINTS
from ml.workspace import Workspace


def git(ws, *args):
    return subprocess.run(["git", *args], cwd=ws.root, check=True, capture_output=True,
                          text=True).stdout.strip()


def labelme_source(root, image_factory, n, seed=0, label="apple"):
    for i in range(n):
        image_factory(root / f"img{i}.jpg", 64, 48, seed=seed + i)
        doc = {"shapes": [{"label": label, "points": [[5, 4], [40, 30]],
                           "shape_type": "rectangle"}], "imagePath": f"img{i}.jpg"}
        (root / f"img{i}.json").write_text(json.dumps(doc))
    return root


def add_session(repo, tmp_path, image_factory, session, n=3, seed=0, label="apple"):
    src = labelme_source(tmp_path / f"src-{session}", image_factory, n, seed, label)
    return repo.commit_change(f"import {session}", import_labelme(src, session).change())


def test_init_sets_up_git_dvc_remote_and_first_version(workspace, repo):
    version = repo.current_version()
    assert version is not None and version.endswith(".dir")
    config = (workspace.root / ".dvc" / "config").read_text()
    for line in ("analytics = false", "check_update = false", "autostage = false",
                 "remote = local", "url = ../.dvc-remote"):
        assert line in config
    assert git(workspace, "log", "--format=%s") == "data: init\nobjreg: set up DVC"
    assert sorted(p.name for p in workspace.data_dir.iterdir()) == [
        "classes.json", "images", "manifest.csv"]
    assert repo.status().clean
    assert repo.init() == version  # idempotent: no new commit
    assert git(workspace, "rev-list", "--count", "HEAD") == "2"


def test_fresh_init_in_empty_folder(tmp_path, workspace_factory):
    ws = workspace_factory(tmp_path / "new", git_commit_data=False, dvc_remote="")
    repo = DataRepo(ws, ws.load_params().workspace)
    version = repo.init()
    assert (ws.root / ".git").is_dir() and (ws.root / ".dvc").is_dir()
    assert repo.current_version() == version
    assert "remote" not in (ws.root / ".dvc" / "config").read_text()
    assert repo.history() == []  # data.dvc never committed with git_commit_data false
    assert repo.status().git_uncommitted


def test_a_failing_dvc_command_does_not_echo_the_remote_password(tmp_path, workspace_factory):
    ws = workspace_factory(tmp_path / "new", dvc_remote="foo://alice:hunter2@dvc.example.org/x")
    with pytest.raises(DataRepoError, match="remote add") as failed:
        DataRepo(ws, ws.load_params().workspace).init()  # DVC rejects the scheme, echoing the URL
    assert "hunter2" not in str(failed.value) and "alice:***@dvc.example.org" in str(failed.value)


def test_commit_change_versions_and_checkout_restores_bytes(
        workspace, repo, tmp_path, image_factory, hash_tree):
    v0 = repo.current_version()
    t0 = time.perf_counter()
    v1 = add_session(repo, tmp_path, image_factory, "s1", n=10)
    elapsed = time.perf_counter() - t0
    print(f"commit_change of 10 images: {elapsed:.2f} s")
    assert v1 != v0 and v1 == repo.current_version()
    snapshot = hash_tree(workspace.data_dir)
    assert len([k for k in snapshot if k.endswith(".jpg")]) == 10

    v2 = add_session(repo, tmp_path, image_factory, "s2", n=2, seed=50, label="lime")
    assert len(repo.manifest()) == 12 and repo.classes().active() == {"apple": 1, "lime": 2}
    assert [h.version for h in repo.history()] == [v2, v1, v0]
    assert [h.message for h in repo.history()][:2] == ["data: import s2", "data: import s1"]

    assert repo.checkout(v1) == v1
    assert hash_tree(workspace.data_dir) == snapshot  # same files, same bytes, none extra
    assert repo.current_version() == v1
    assert git(workspace, "log", "-1", "--format=%s") == f"data: checkout {v1}"
    assert repo.status().clean
    repo.checkout(v2.removesuffix(".dir"))  # accepted without .dir too
    assert len(repo.manifest()) == 12


def test_checkout_pulls_from_remote_when_cache_lacks_it(
        workspace, repo, tmp_path, image_factory, hash_tree):
    v1 = add_session(repo, tmp_path, image_factory, "s1", n=2)
    snapshot = hash_tree(workspace.data_dir)
    add_session(repo, tmp_path, image_factory, "s2", n=1, seed=9)
    shutil.rmtree(workspace.root / ".dvc" / "cache")
    repo.checkout(v1)
    assert hash_tree(workspace.data_dir) == snapshot


def test_checkout_unknown_version_changes_nothing(workspace, repo, hash_tree):
    before, dvc_file = hash_tree(workspace.data_dir), workspace.data_dvc.read_bytes()
    with pytest.raises(DataRepoError, match="unknown data version 0{32}.dir"):
        repo.checkout("0" * 32)
    assert hash_tree(workspace.data_dir) == before
    assert workspace.data_dvc.read_bytes() == dvc_file
    with pytest.raises(DataRepoError, match="is not a data version"):
        normalize_version("HEAD~1")
    head = git(workspace, "rev-parse", "HEAD")
    assert repo.checkout(repo.current_version()) == repo.current_version()  # no-op
    assert git(workspace, "rev-parse", "HEAD") == head and not repo.journal_file.exists()


def test_failing_stage_rolls_back(workspace, repo, tmp_path, image_factory, hash_tree):
    add_session(repo, tmp_path, image_factory, "s1", n=2)
    before, dvc_file = hash_tree(workspace.data_dir), workspace.data_dvc.read_bytes()
    head = git(workspace, "rev-parse", "HEAD")
    source = image_factory(tmp_path / "capture" / "new.jpg", seed=77)

    def stage(data):
        shutil.copy2(source, data / "images" / "s1" / "new.jpg")
        (data / "images" / "extra").mkdir()
        shutil.copy2(source, data / "images" / "extra" / "x.jpg")
        (data / "manifest.csv").write_text("garbage that is not the manifest\n")
        raise RuntimeError("camera unplugged")

    with pytest.raises(DataChangeError, match=r"rolled back: RuntimeError: camera unplugged$"):
        repo.commit_change("capture", stage)
    assert hash_tree(workspace.data_dir) == before
    assert not (workspace.data_dir / "images" / "extra").exists()
    assert workspace.data_dvc.read_bytes() == dvc_file
    assert git(workspace, "rev-parse", "HEAD") == head
    assert not repo.journal_file.exists() and source.is_file()
    assert repo.status().clean


def test_invalid_result_is_rolled_back(workspace, repo, hash_tree):
    before = hash_tree(workspace.data_dir)
    rows = rows_frame(make_rows("images/s9/ghost.jpg", "a" * 64, 10, 10, [], split="train",
                                session="s9", box_source="manual"))
    with pytest.raises(DataChangeError, match="image images/s9/ghost.jpg is not in data/"):
        repo.commit_change("ghost", lambda data: write_manifest(rows, data / "manifest.csv"))
    assert hash_tree(workspace.data_dir) == before


def test_failure_after_dvc_add_rolls_back(workspace, repo, tmp_path, image_factory, hash_tree):
    before, dvc_file = hash_tree(workspace.data_dir), workspace.data_dvc.read_bytes()
    remote = workspace.root / ".dvc-remote"
    shutil.rmtree(remote)
    remote.write_text("a file where the remote folder should be")  # dvc push must fail
    src = labelme_source(tmp_path / "src", image_factory, 2)
    t0 = time.perf_counter()
    with pytest.raises(DataChangeError,
                       match=r"rolled back: `dvc push data.dvc` failed .*\(tried 2 times\)"):
        repo.commit_change("import s1", import_labelme(src, "s1").change())
    assert time.perf_counter() - t0 >= 1.0  # it waited before the retry
    assert hash_tree(workspace.data_dir) == before
    assert workspace.data_dvc.read_bytes() == dvc_file
    assert git(workspace, "status", "--porcelain", "--", "data.dvc") == ""


KILLED = textwrap.dedent("""
    import os, shutil, sys
    from pathlib import Path
    from ml.workspace import Workspace
    from ml.dataset.versioning import DataRepo
    from ml.dataset.importers import import_labelme
    ws = Workspace(Path(sys.argv[1]))
    repo = DataRepo(ws, ws.load_params().workspace)
    change = import_labelme(Path(sys.argv[2]), "s2").change()
    if sys.argv[3] == "during-stage":
        def stage(data):
            change.apply(data)
            os._exit(9)
        repo.commit_change("killed", stage)
    else:  # SIGKILLed by the failpoint after `dvc add` rewrote data.dvc, before push/commit
        repo.commit_change("killed", change)
""")


@pytest.mark.parametrize("when", ["during-stage", "data-versioned"])
def test_recover_rolls_back_a_killed_change(
        workspace, repo, tmp_path, image_factory, hash_tree, when):
    add_session(repo, tmp_path, image_factory, "s1", n=2)
    before, dvc_file = hash_tree(workspace.data_dir), workspace.data_dvc.read_bytes()
    src = labelme_source(tmp_path / "src-s2", image_factory, 3, seed=20)
    env = {**os.environ, ENV: when} if when in POINTS else None
    done = subprocess.run([sys.executable, "-c", KILLED, str(workspace.root), str(src), when],
                          capture_output=True, text=True, env=env)
    assert done.returncode == (-signal.SIGKILL if env else 9), done.stderr
    assert repo.journal_file.exists()
    assert hash_tree(workspace.data_dir) != before
    if when == "data-versioned":
        assert workspace.data_dvc.read_bytes() != dvc_file

    assert repo.recover() == "rolled back"
    assert hash_tree(workspace.data_dir) == before
    assert workspace.data_dvc.read_bytes() == dvc_file
    assert not repo.journal_file.exists()
    assert repo.recover() is None
    assert repo.status().clean and len(repo.manifest()) == 2


DISK_FULL = textwrap.dedent("""
    import resource, signal, sys
    from pathlib import Path
    from ml.workspace import Workspace
    from ml.dataset.versioning import DataChangeError, DataRepo
    from ml.dataset.importers import import_labelme
    ws = Workspace(Path(sys.argv[1]))
    repo = DataRepo(ws, ws.load_params().workspace)
    change = import_labelme(Path(sys.argv[2]), "s2").change()
    # the kernel refuses to grow any file past the limit (EFBIG), as a full disk refuses (ENOSPC)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[3]), resource.RLIM_INFINITY))
    try:
        repo.commit_change("disk full", change)
    except DataChangeError as err:
        print(err)
        sys.exit(3)
""")


def test_a_write_that_fails_mid_change_leaves_the_data_as_it_was(
        workspace, repo, tmp_path, image_factory, hash_tree):
    add_session(repo, tmp_path, image_factory, "s1", n=2)
    before, dvc_file = hash_tree(workspace.data_dir), workspace.data_dvc.read_bytes()
    src = tmp_path / "big"
    for i in range(3):  # ~60 kB each: past the limit; manifest and journal stay below it
        image_factory(src / f"img{i}.jpg", 320, 240, seed=40 + i)
        doc = {"shapes": [{"label": "apple", "points": [[5, 4], [40, 30]], "shape_type": "rectangle"}],
               "imagePath": f"img{i}.jpg"}
        (src / f"img{i}.json").write_text(json.dumps(doc))
    assert min(p.stat().st_size for p in src.glob("*.jpg")) > 32_000
    done = subprocess.run([sys.executable, "-c", DISK_FULL, str(workspace.root), str(src), "16000"],
                          capture_output=True, text=True)
    assert done.returncode == 3, done.stdout + done.stderr
    assert "rolled back" in done.stdout and "File too large" in done.stdout
    assert hash_tree(workspace.data_dir) == before
    assert workspace.data_dvc.read_bytes() == dvc_file
    assert not repo.journal_file.exists() and repo.status().clean


def test_lock_makes_a_second_registration_wait_then_fail(workspace, hash_tree):
    impatient = DataRepo(workspace, workspace.load_params().workspace, lock_timeout_s=0.3)
    before = hash_tree(workspace.data_dir)
    with FileLock(str(workspace.lock_file)):
        t0 = time.perf_counter()
        with pytest.raises(DataRepoError, match=r"data/ is busy: .*waited 0.3 s"):
            impatient.commit_change("blocked", lambda data: None)
        assert time.perf_counter() - t0 >= 0.3
    assert hash_tree(workspace.data_dir) == before and not impatient.journal_file.exists()


def test_status_reports_untracked_edits(workspace, repo):
    assert repo.status().clean
    (workspace.data_dir / "stray.txt").write_text("written behind the registry's back")
    status = repo.status()
    assert not status.clean and status.changes == {"data": "modified"}
    assert "data: modified" in status.summary()


def test_change_with_classes_only(repo):
    old = repo.current_version()
    change = DataChange(add_classes=["pear", "kiwi"], retire_classes=["pear"])
    assert repo.commit_change("classes", change) != old
    assert repo.classes().active() == {"kiwi": 2}
    assert repo.classes().name_of(1) == "pear"  # retired, id kept


def test_rollback_restores_edited_and_deleted_files_from_dvc(
        workspace, repo, tmp_path, image_factory, hash_tree):
    add_session(repo, tmp_path, image_factory, "s1", n=3)
    before = hash_tree(workspace.data_dir)

    def stage(data):
        image_factory(data / "images" / "s1" / "img0.jpg", seed=123)  # overwritten in place
        (data / "images" / "s1" / "img1.jpg").unlink()
        raise ValueError("labeler crashed")

    with pytest.raises(DataChangeError, match="rolled back: ValueError: labeler crashed"):
        repo.commit_change("relabel", stage)
    assert hash_tree(workspace.data_dir) == before
    assert repo.status().clean


def test_data_version_reads_data_dvc(tmp_path):
    (tmp_path / "data.dvc").write_text(
        "outs:\n- md5: 0123456789abcdef0123456789abcdef.dir\n  hash: md5\n  path: data\n")
    ws = Workspace(tmp_path)
    assert DataRepo(ws, WorkspaceParams()).current_version() == "0123456789abcdef0123456789abcdef.dir"


class _SftpServer:
    """A real SSH server with SFTP (asyncssh) on loopback, in a thread: the DVC remote's host.
    Key authentication only; ``stop()`` closes it (an unreachable remote)."""

    def __init__(self, folder):
        import asyncio
        import threading

        import asyncssh

        folder.mkdir(parents=True, exist_ok=True)
        self.keyfile = folder / "client_key"
        client_key = asyncssh.generate_private_key("ssh-ed25519")
        client_key.write_private_key(str(self.keyfile))
        self.keyfile.chmod(0o600)
        client_key.write_public_key(str(folder / "client_key.pub"))
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()

        async def listen():
            return await asyncssh.listen(
                "127.0.0.1", 0, server_host_keys=[asyncssh.generate_private_key("ssh-ed25519")],
                authorized_client_keys=str(folder / "client_key.pub"), sftp_factory=True)

        self.server = asyncio.run_coroutine_threadsafe(listen(), self.loop).result(timeout=30)
        self.port = self.server.sockets[0].getsockname()[1]

    def url(self, path) -> str:
        import getpass

        return f"ssh://{getpass.getuser()}@127.0.0.1:{self.port}{path}"

    def stop(self) -> None:
        import asyncio

        async def close():
            self.server.close()
            await self.server.wait_closed()

        asyncio.run_coroutine_threadsafe(close(), self.loop).result(timeout=30)
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture
def sftp(tmp_path):
    server = _SftpServer(tmp_path / "ssh")
    yield server
    if server.loop.is_running():
        server.stop()


def test_an_ssh_remote_takes_every_push_and_gives_back_a_version_the_cache_lost(
        tmp_path, workspace_factory, sftp, image_factory, hash_tree):
    remote = tmp_path / "remote-on-ssh-host"
    ws = workspace_factory(tmp_path / "ws", dvc_remote=sftp.url(remote), dvc_remote_keyfile=str(sftp.keyfile),
                           service_retries=0)
    repo = DataRepo(ws, ws.load_params().workspace)
    repo.init()
    assert f"keyfile = {sftp.keyfile}" in (ws.root / ".dvc" / "config.local").read_text()
    assert str(sftp.keyfile) not in (ws.root / ".dvc" / "config").read_text()  # not in git
    v1 = add_session(repo, tmp_path, image_factory, "s1", n=2)
    snapshot = hash_tree(ws.data_dir)
    add_session(repo, tmp_path, image_factory, "s2", n=1, seed=9)
    assert len(list((remote / "files" / "md5").rglob("*"))) > 6  # images, manifest, listings
    shutil.rmtree(ws.root / ".dvc" / "cache")
    repo.checkout(v1)  # fetched over SFTP
    assert hash_tree(ws.data_dir) == snapshot


def test_an_unreachable_ssh_remote_fails_a_pull_or_a_change_and_leaves_the_data_as_it_was(
        tmp_path, workspace_factory, sftp, image_factory, hash_tree):
    ws = workspace_factory(tmp_path / "ws", dvc_remote=sftp.url(tmp_path / "remote"),
                           dvc_remote_keyfile=str(sftp.keyfile), service_retries=0)
    repo = DataRepo(ws, ws.load_params().workspace)
    repo.init()
    v1 = add_session(repo, tmp_path, image_factory, "s1", n=2)
    add_session(repo, tmp_path, image_factory, "s2", n=1, seed=9)
    # v1's listing on the remote only (the file alone: its folder may hold v2's objects too)
    (ws.root / ".dvc" / "cache" / "files" / "md5" / v1[:2] / v1[2:]).unlink()
    before, version = hash_tree(ws.data_dir), repo.current_version()
    sftp.stop()
    with pytest.raises(DataChangeError, match=r"rolled back: .*`dvc fetch data.dvc` failed"):
        repo.checkout(v1)  # what a cell sharing a model does to get the champion's data
    assert hash_tree(ws.data_dir) == before and repo.current_version() == version
    with pytest.raises(DataChangeError, match="rolled back: `dvc push data.dvc` failed"):
        add_session(repo, tmp_path, image_factory, "s3", n=2, seed=20)
    assert hash_tree(ws.data_dir) == before and repo.current_version() == version
    assert repo.status().clean
