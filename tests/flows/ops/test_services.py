"""``objreg services``: real PostgreSQL, a real MLflow server on it and a real Prefect server on
it, on loopback; two cells' workspaces register through them at the same moment.

The tests run in file order on one xdist worker (``--dist loadfile``); the last one stops the
services and checks that nothing is left running. Two longer stories run against services of
their own, so that they can run beside these: ``test_services_workers.py`` (two cells' process
workers, one killed) and ``test_services_trainer.py`` (a cell hands its training to a trainer).
"""

from __future__ import annotations

import json
import socket
import stat
import urllib.request

import pytest

from flows.ops.services import ServicesFolder
from ml.tracking import CELL_TAG, CHAMPION, connect, get_version, list_versions
from tests.flows.learning import make_captures, set_params
from tests.flows.plant import (
    flow_run,
    kill_with_children,
    last_commit,
    objreg,
    prefect_flow_runs,
    state,
    wait,
)

pytestmark = pytest.mark.slow


def test_up_starts_three_servers_and_a_second_up_changes_nothing(services):
    folder = services.folder
    rows = services.objreg("services", "status", "--dir", str(folder))
    assert rows.returncode == 0 and rows.stdout.count(" up ") == 3, rows.stdout
    again = services.objreg("services", "up", "--dir", str(folder))
    assert again.returncode == 0 and "starting" not in again.stdout
    assert json.loads((folder / "services.json").read_text())["pids"] == services.record["pids"]
    assert stat.S_IMODE(ServicesFolder(folder).pgpass.stat().st_mode) == 0o600
    with urllib.request.urlopen(services.mlflow_uri + "/health", timeout=5) as reply:
        assert reply.status == 200


def test_two_cells_train_at_once_each_into_its_own_model(services, initialised_template, tmp_path):
    cells = {name: services.cell(initialised_template, tmp_path / name, name, own_model=True)
             for name in ("a", "b")}
    trainings = (["train-base", "--time-budget", "3", "-w", str(ws)] for ws in cells.values())
    for done in services.at_once(*trainings):
        assert done.returncode == 0, done.stdout[-2000:]
        assert "taking the slot" not in done.stdout  # nothing shared: no slot, no data followed
    client = connect(services.mlflow_uri)
    for name in cells:
        champion = get_version(client, f"objreg-detector-{name}", CHAMPION)
        assert champion.version == "1" and champion.tags[CELL_TAG] == name
        assert client.get_run(champion.run_id).data.tags[CELL_TAG] == name
        assert champion.source.startswith("mlflow-artifacts:")  # kept by the server, not the cell


def test_two_cells_sharing_one_model_take_turns_and_the_champion_knows_both_new_classes(
        services, initialised_template, tmp_path):
    remote = tmp_path / "plant-dvc-remote"  # the DVC remote both cells push to and pull from
    cells = {name: services.cell(initialised_template, tmp_path / name, name, own_model=False,
                                 dvc_remote=remote) for name in ("c", "d")}
    for done in services.at_once(*(["init", str(ws)] for ws in cells.values())):  # DVC to the shared remote
        assert done.returncode == 0, done.stdout[-2000:]
    base = services.objreg("train-base", "--time-budget", "3", "-w", str(cells["c"]))  # the plant's base: v1
    assert base.returncode == 0, base.stdout[-2000:]

    kinds = {"c": "kiwi", "d": "plum"}
    captures = {name: make_captures(ws, tmp_path / f"{kinds[name]}-views", kinds[name])
                for name, ws in cells.items()}
    runs = services.at_once(*(["learn", "--label", kinds[name], "--captures", str(captures[name] / "front"),
                               "--captures-back", str(captures[name] / "back"), "-w", str(ws)]
                              for name, ws in cells.items()))
    for done in runs:
        assert done.returncode == 0, done.stdout[-2000:]
    assert all("taking the slot of shared model objreg-detector" in done.stdout for done in runs)
    assert sum("checking it out" in done.stdout for done in runs) == 1  # the second on the first's data
    flow_runs = prefect_flow_runs(services.prefect_api)
    assert sum(run["state_type"] == "COMPLETED" and run["name"] in ("learn-kiwi", "learn-plum")
               for run in flow_runs) == 2, [run["name"] for run in flow_runs]
    client = connect(services.mlflow_uri)
    versions = list_versions(client, "objreg-detector")
    cells_of = [v.tags[CELL_TAG] for v in versions]  # newest first: the two registrations, the base
    assert sorted(cells_of[:2]) == ["c", "d"] and cells_of[2:] == ["c"]
    champion = get_version(client, "objreg-detector", CHAMPION)
    assert champion.version == "3"
    assert sorted(champion.tags["classes"].split(",")) == ["apple", "kiwi", "lime", "plum"]
    for ws in cells.values():
        status = services.objreg("data", "status", "-w", str(ws))
        assert status.returncode == 0 and status.stdout.startswith("clean at "), status.stdout
    last = cells[champion.tags[CELL_TAG]]  # the cell that registered last is on the champion's data
    assert services.objreg("data", "status", "-w", str(last)).stdout.startswith(
        f"clean at {champion.tags['data_version']}")


def test_a_cell_worker_killed_mid_registration_loses_nothing_and_a_rerun_finishes_it(
        services, tmp_path):
    ws = services.cells[0]  # cell a, own model, its base champion v1
    client = connect(services.mlflow_uri)
    deployed = services.objreg("deploy", "--pool", "cells", "-w", str(ws))
    assert deployed.returncode == 0 and "prefect worker start --pool cells --work-queue a" in deployed.stdout
    views = make_captures(ws, tmp_path / "pear-views", "pear")
    api = services.prefect_api
    first = flow_run(api, "learn-object/learn-object-a", {"label": "pear", "captures": str(views / "front"),
                                                          "captures_back": str(views / "back")})
    worker = services.worker(tmp_path / "worker-1.log")
    wait(lambda: last_commit(ws).startswith("data: learn pear"), 180, "the views to be committed")
    kill_with_children(worker)  # as a power cut would: the worker and the flow run it started
    assert get_version(client, "objreg-detector-a", CHAMPION).version == "1"
    assert services.objreg("data", "status", "-w", str(ws)).returncode == 0

    # the operator asks again from the cell's terminal: the same session continues
    again = services.objreg("learn", "--label", "pear", "--captures", str(views / "front"), "--captures-back",
                            str(views / "back"), "-w", str(ws))
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert "already in the data: continuing its registration" in again.stdout + again.stderr
    assert state(api, first) != "COMPLETED"
    champion = get_version(client, "objreg-detector-a", CHAMPION)
    assert champion.version == "2" and champion.tags[CELL_TAG] == "a"
    assert champion.tags["classes"].split(",") == ["apple", "lime", "pear"]
    assert champion.tags["data_version"] in (ws / "data.dvc").read_text()

    # the engineer's commands against the server: detect downloads the champion through it
    detected = services.objreg("detect", str(views / "front"), "--out", str(tmp_path / "preds.json"),
                       "--score-threshold", "0", "-w", str(ws))
    assert detected.returncode == 0 and "detections in" in detected.stdout, detected.stderr[-2000:]
    # what is checked is the champion's path through the server, not the tiny model: trained 4 s
    # beside a busy neighbour it found nothing on the views at all in 2 of 3 suite runs
    named = {entry["file_name"] for entry in json.loads((tmp_path / "preds.json").read_text())}
    assert named <= {str(path) for path in (views / "front").iterdir()}
    rolled = services.objreg("rollback", "-w", str(ws))
    assert rolled.returncode == 0 and "champion: v2 -> v1" in rolled.stdout
    assert get_version(client, "objreg-detector-a", CHAMPION).version == "1"


def test_the_database_password_reaches_no_log_console_file_or_mlflow(services):
    services.assert_password_nowhere(cells=4, worker_logs=1)  # cells a-d, cell a's worker


def test_down_stops_everything_and_a_cell_then_gets_one_line_naming_mlflow(services, initialised_template,
                                                                          tmp_path):
    folder = services.folder
    ws = services.cell(initialised_template, tmp_path / "e", "e", own_model=True)
    stopped = services.objreg("services", "down", "--dir", str(folder))
    assert stopped.returncode == 0
    for name in ("mlflow", "prefect", "postgres"):
        assert f"{name}: stopped" in stopped.stdout
    for port in services.record["ports"].values():
        with socket.socket() as probe:
            assert probe.connect_ex((services.record["host"], port)) != 0
    assert services.objreg("services", "status", "--dir", str(folder)).returncode == 1
    set_params(ws, {"workspace": {"service_retries": 1}})
    models = services.objreg("models", "-w", str(ws))
    lines = models.stderr.strip().splitlines()
    assert models.returncode == 1 and len(lines) == 1
    assert f"MLflow at {services.mlflow_uri}" in lines[0] and "did not answer" in lines[0]


def test_status_of_a_folder_without_services_is_one_line(tmp_path):
    done = objreg("services", "status", "--dir", str(tmp_path))
    assert done.returncode == 1 and done.stderr.strip().splitlines() == [
        f"error: {tmp_path}: no services here (run `objreg services up --dir {tmp_path}`)"]


def test_a_cell_sharing_a_model_without_a_prefect_server_is_refused_in_one_line(workspace, tmp_path):
    set_params(workspace, {"workspace": {"cell": "f"}})
    views = make_captures(workspace, tmp_path / "kiwi-views")
    done = objreg("learn", "--label", "kiwi", "--captures", str(views / "front"), "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: cell 'f' shares model 'objreg-detector': that needs the Prefect server all cells use "
        "(workspace.prefect_api_url)"]


def test_deploy_without_a_prefect_server_is_refused_in_one_line(workspace):
    done = objreg("deploy", "--pool", "cells", "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: deploying to a work pool needs a Prefect server: set workspace.prefect_api_url "
        "(or PREFECT_API_URL)"]


def test_a_cell_training_on_a_trainer_without_a_prefect_server_is_refused_in_one_line(workspace, tmp_path):
    views = make_captures(workspace, tmp_path / "kiwi-views")
    set_params(workspace, {"workspace": {"trainer": "t1"}})
    done = objreg("learn", "--label", "kiwi", "--captures", str(views / "front"), "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: training on trainer 't1' needs the Prefect server its worker polls "
        "(workspace.prefect_api_url)"]
