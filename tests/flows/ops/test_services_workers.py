"""Two cells of one shared model, each with its own Prefect process worker, against real
``objreg services`` of their own (see test_services.py): one worker killed mid-registration."""

from __future__ import annotations

import pytest

from ml.tracking import CELL_TAG, CHAMPION, connect, get_version, list_versions
from tests.flows.learning import make_captures
from tests.flows.plant import flow_run, kill_with_children, last_commit, state, wait

pytestmark = pytest.mark.slow


def test_two_cell_workers_register_into_one_model_at_once_and_a_killed_one_loses_nothing(
        services, initialised_template, tmp_path):
    """Two cells of one shared model, each with its own process worker, are sent a request at the
    same moment. Cell f's worker is killed once f holds the model's slot and has committed its
    views; cell e's registration still lands (after the slot's lease runs out, if f held it
    first), and f's rerun from the terminal finishes f's."""
    api = services.prefect_api
    model = "objreg-plant"  # a model of its own: the other tests' versions do not move
    remote = tmp_path / "plant-dvc-remote"
    cells = {name: services.cell(initialised_template, tmp_path / name, name, own_model=False,
                                 dvc_remote=remote, model=model) for name in ("e", "f")}
    for ws in cells.values():
        done = services.objreg("init", str(ws))
        assert done.returncode == 0, done.stdout[-2000:]
        deployed = services.objreg("deploy", "--pool", "cells", "-w", str(ws))
        assert deployed.returncode == 0, deployed.stdout[-2000:] + deployed.stderr[-2000:]
    base = services.objreg("train-base", "--time-budget", "3", "-w", str(cells["e"]))  # the plant's base: v1
    assert base.returncode == 0, base.stdout[-2000:]
    kinds = {"e": "kiwi", "f": "plum"}
    views = {name: make_captures(ws, tmp_path / f"{kinds[name]}-views", kinds[name])
             for name, ws in cells.items()}
    workers = {name: services.worker(tmp_path / f"worker-{name}.log", queue=name) for name in cells}
    runs = {name: flow_run(api, f"learn-object/learn-object-{name}",
                            {"label": kinds[name], "captures": str(views[name] / "front"),
                             "captures_back": str(views[name] / "back")}) for name in cells}
    try:
        wait(lambda: last_commit(cells["f"]).startswith("data: learn plum"), 300,
              "cell f's views to be committed")
        kill_with_children(workers["f"])  # a power cut on cell f, holding the model's slot
        wait(lambda: state(api, runs["e"]) in ("COMPLETED", "FAILED", "CRASHED"), 300,
              "cell e's registration")
    finally:
        for worker in workers.values():
            if worker.poll() is None:
                kill_with_children(worker)
    assert state(api, runs["e"]) == "COMPLETED", (tmp_path / "worker-e.log").read_text()[-3000:]
    assert state(api, runs["f"]) != "COMPLETED"
    for ws in cells.values():  # f's data is whole: its commit, or none
        assert services.objreg("data", "status", "-w", str(ws)).returncode == 0

    again = services.objreg("learn", "--label", "plum", "--captures", str(views["f"] / "front"),
                            "--captures-back", str(views["f"] / "back"), "-w", str(cells["f"]))
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    # f's views stay in its data when e registered before f took the slot; when e registered
    # after, f first checks out e's data (which lacks them) and adds them again
    assert ("already in the data: continuing its registration" in again.stdout
            or "checking it out" in again.stdout), again.stdout[-2000:]
    client = connect(services.mlflow_uri)
    champion = get_version(client, model, CHAMPION)
    assert sorted(champion.tags["classes"].split(",")) == ["apple", "kiwi", "lime", "plum"]
    assert sorted(v.tags[CELL_TAG] for v in list_versions(client, model)) == ["e", "e", "f"]
    assert services.objreg("data", "status", "-w", str(cells["f"])).stdout.startswith(
        f"clean at {champion.tags['data_version']}")


def test_the_database_password_reaches_no_log_console_file_or_mlflow(services):
    services.assert_password_nowhere(cells=2, worker_logs=2)  # cells e and f, their workers
