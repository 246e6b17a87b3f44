"""tasks.versioning: every task is uncached, and each only forwards to ml.dataset."""

from __future__ import annotations

import pytest
from prefect import Task
from prefect.cache_policies import NO_CACHE

import tasks.versioning as tv
from ml.config import WorkspaceParams
from ml.workspace import Workspace

TASKS = [obj for obj in vars(tv).values() if isinstance(obj, Task)]


def test_every_task_is_uncached():
    assert {t.name for t in TASKS} >= {"data-init", "data-commit", "data-import", "data-checkout",
                                       "data-recover", "data-export-coco"}
    for t in TASKS:
        assert t.cache_policy is NO_CACHE, t.name


def test_commands_refuse_a_folder_that_is_no_data_repo(tmp_path):
    from ml.dataset.versioning import DataRepoError

    with pytest.raises(DataRepoError, match="not a data repo yet"):
        tv.checkout_data.fn(Workspace(tmp_path), WorkspaceParams(), "0" * 32 + ".dir")
