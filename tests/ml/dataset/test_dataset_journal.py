"""The two parts under :class:`ml.dataset.versioning.DataRepo`, on their own: git and DVC as one-line
errors (:class:`ml.dataset.gitdvc.GitDvc`), and the journal that undoes a change
(:class:`ml.dataset.journal.ChangeJournal`), in a real initialised workspace."""

from __future__ import annotations

import pytest

from ml.dataset.gitdvc import DataRepoError, GitDvc, one_line, version_of
from ml.dataset.journal import ChangeJournal


def test_a_failed_command_is_one_line_naming_it_with_credentials_hidden(workspace):
    tools = GitDvc(workspace.root)
    with pytest.raises(DataRepoError) as failed:
        tools.git("show", "no-such-revision:data.dvc")
    message = str(failed.value)
    assert message.startswith("`git show no-such-revision:data.dvc` failed (exit 128): ")
    assert "\n" not in message
    with pytest.raises(DataRepoError) as failed:
        tools.dvc("remote", "add", "x", "ssh://user:secret@host/p", "--no-such-flag")
    assert str(failed.value).startswith("`dvc remote add x ssh://user:***@host/p --no-such-flag` failed")
    assert "secret" not in str(failed.value) and "\n" not in str(failed.value)
    assert one_line("progress\nERROR: it broke\nmore\n") == "it broke"  # DVC's own reason
    assert one_line("warning\nlast words\n") == "last words"


def test_git_commit_commits_only_what_changed(workspace):
    tools = GitDvc(workspace.root)
    assert tools.has_head() and version_of(tools.git("show", "HEAD:data.dvc")) == tools.head_version()
    assert tools.git_commit("nothing", ["data.dvc"]) is False
    (workspace.root / "note.txt").write_text("x")
    assert tools.git_commit("a note", ["note.txt"]) is True
    assert tools.git("log", "-1", "--format=%s").strip() == "a note"


def test_the_journal_puts_data_back_as_it_found_it(workspace):
    journal = ChangeJournal(workspace, GitDvc(workspace.root))
    with pytest.raises(DataRepoError, match="no change in progress"):
        journal.mark_versioned("abc")  # nothing begun: refused, and no journal written
    assert journal.read() is None and not journal.file.exists()

    manifest = workspace.data_dir / "manifest.csv"
    before, dvc_text = manifest.read_text(), workspace.data_dvc.read_text()
    started = journal.begin("test change", {"session": "s1"})
    assert journal.read() == started and started["phase"] == "applying"
    assert started["old_data_dvc"] == dvc_text and "manifest.csv" in started["backups"]

    (workspace.data_dir / "images" / "s1").mkdir(parents=True)  # data/images/ exists, s1 not
    (workspace.data_dir / "images" / "s1" / "new.jpg").write_bytes(b"new")
    manifest.write_text("image,role\nimages/s1/new.jpg,known\n")
    workspace.data_dvc.write_text("outs:\n- md5: 0123456789abcdef0123456789abcdef.dir\n  path: data\n")
    journal.mark_versioned("0123456789abcdef0123456789abcdef.dir")
    assert journal.read()["phase"] == "versioned"

    restored = []
    journal.rollback(journal.read(), restored.append)
    assert not (workspace.data_dir / "images" / "s1").exists()  # new files and folders gone
    assert manifest.read_text() == before and workspace.data_dvc.read_text() == dvc_text
    assert restored == []  # the backups put back every listed file: no DVC checkout needed
    journal.drop()
    assert journal.read() is None and not journal.backup_dir.exists()


def test_a_listed_file_the_backups_cannot_restore_is_checked_out_by_dvc(workspace):
    kept = workspace.data_dir / "images" / "old.jpg"
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_bytes(b"old")
    journal = ChangeJournal(workspace, GitDvc(workspace.root))
    started = journal.begin("test change", {})
    kept.write_bytes(b"overwritten")  # not backed up: only DVC has the old bytes
    restored = []
    journal.rollback(started, restored.append)
    assert restored == [started["old_version"]]
