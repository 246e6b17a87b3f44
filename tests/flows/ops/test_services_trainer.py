"""A cell hands its training to a trainer workspace through real ``objreg services`` of their
own (see test_services.py) and the shared DVC remote."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from ml.tracking import CELL_TAG, CHAMPION, connect, get_version, list_versions
from tests.flows.learning import make_captures, set_params
from tests.flows.plant import flow_run, flow_run_record, kill_with_children, state, wait

pytestmark = pytest.mark.slow


def test_a_cell_hands_its_training_to_a_trainer_that_pulls_the_views_from_the_dvc_remote(
        services, initialised_template, tmp_path):
    """Cell g ingests, labels and commits its views; trainer t1, a workspace of its own on another
    work pool, checks that data version out of the shared DVC remote, trains, judges and
    registers. The first time, the trainer cannot reach the remote: nothing is trained, the
    champion stays, and the cell's data goes back to the version before."""
    api = services.prefect_api
    remote = tmp_path / "plant-dvc-remote"
    cell = services.cell(initialised_template, tmp_path / "g", "g", own_model=True, dvc_remote=remote)
    trainer = services.cell(initialised_template, tmp_path / "trainer", "", own_model=False,
                            dvc_remote=remote)
    for ws in (cell, trainer):
        done = services.objreg("init", str(ws))
        assert done.returncode == 0, done.stdout[-2000:]
    assert services.objreg("train-base", "--time-budget", "3", "-w", str(cell)).returncode == 0  # g's v1
    deployed = services.objreg("deploy", "--trainer", "t1", "--pool", "trainers", "-w", str(trainer))
    assert deployed.returncode == 0, deployed.stdout[-2000:] + deployed.stderr[-2000:]
    assert "prefect worker start --pool trainers --work-queue t1" in deployed.stdout
    set_params(cell, {"workspace": {"trainer": "t1"}})
    before = services.objreg("data", "status", "-w", str(cell)).stdout
    views = make_captures(cell, tmp_path / "plum-views", "plum")
    learn = ["learn", "--label", "plum", "--captures", str(views / "front"), "--captures-back",
             str(views / "back"), "-w", str(cell)]
    unplugged = tmp_path / "unplugged"  # the trainer's mount of the remote, gone: a plain file
    unplugged.write_text("")
    remote_on_trainer = [str(Path(sys.executable).with_name("dvc")), "remote", "modify", "--local", "local"]
    subprocess.run([*remote_on_trainer, "url", str(unplugged)], cwd=trainer, check=True)
    worker = services.worker(tmp_path / "trainer-worker.log", queue="t1", pool="trainers")
    client = connect(services.mlflow_uri)
    try:
        failed = services.objreg(*learn)
        assert failed.returncode == 1, failed.stdout[-2000:] + failed.stderr[-2000:]
        said = failed.stdout + failed.stderr  # the flow's prints go to its log, on stderr
        assert "handing over to trainer t1" in said and "restoring data version" in said, said[-2000:]
        error = said.strip().splitlines()[-1]
        assert error.startswith("error: trainer t1, run ") and "could not be fetched" in error, error
        assert "Not a directory" in error  # DVC's own reason
        assert get_version(client, "objreg-detector-g", CHAMPION).version == "1"
        after = services.objreg("data", "status", "-w", str(cell)).stdout
        assert after.splitlines()[0] == before.splitlines()[0]

        subprocess.run([*remote_on_trainer, "--unset", "url"], cwd=trainer, check=True)  # plugged in again
        again = services.objreg(*learn)
        assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
        assert "trainer t1 registered objreg-detector-g v2" in again.stdout + again.stderr
        champion = get_version(client, "objreg-detector-g", CHAMPION)
        trained = flow_run_record(api, client.get_run(champion.run_id).data.tags["prefect.flow_run_id"])

        # the same request reaches the trainer a second time (a cell's retry): it is not trained twice
        duplicate = flow_run(api, "train-registration/train-t1", trained["parameters"])
        wait(lambda: state(api, duplicate) in ("COMPLETED", "FAILED", "CRASHED"), 120, "the duplicate run")
        assert state(api, duplicate) == "COMPLETED", (tmp_path / "trainer-worker.log").read_text()[-3000:]
    finally:
        kill_with_children(worker)
    assert "is already registered as objreg-detector-g v2: not training it again" in (
        tmp_path / "trainer-worker.log").read_text()
    assert [v.version for v in list_versions(client, "objreg-detector-g")] == ["2", "1"]
    assert champion.version == "2" and champion.tags[CELL_TAG] == "g"
    assert champion.tags["classes"].split(",") == ["apple", "lime", "plum"]
    with urllib.request.urlopen(f"{api}/deployments/{trained['deployment_id']}", timeout=10) as reply:
        assert json.loads(reply.read())["name"] == "train-t1"  # trained by the trainer's worker
    for ws in (cell, trainer):  # both on the champion's data: pushed by g, pulled by t1
        assert services.objreg("data", "status", "-w", str(ws)).stdout.startswith(
            f"clean at {champion.tags['data_version']}")


def test_the_database_password_reaches_no_log_console_file_or_mlflow(services):
    services.assert_password_nowhere(cells=2, worker_logs=1)  # cell g and the trainer, its worker
