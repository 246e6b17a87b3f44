"""``objreg services``: real PostgreSQL, a real MLflow server on it and a real Prefect server on
it, on loopback; two cells' workspaces register through them at the same moment.

The tests run in file order on one xdist worker (``--dist loadfile``); the last one stops the
services and checks that nothing is left running.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from flows.services import ServicesFolder, urls
from ml.tracking import CELL_TAG, CHAMPION, connect, get_version, list_versions
from tests.flows.learning import LEARN, OPEN_GATES, make_captures, set_params

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))
CONSOLE: list[str] = []  # every command's output, searched for the password at the end
CELLS: list[Path] = []  # every cell workspace made here, searched likewise
WORKER_LOGS: list[Path] = []  # every process worker's console, searched likewise


def _objreg(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    done = subprocess.run([OBJREG, *args], capture_output=True, text=True, timeout=timeout, env=_clean_env())
    CONSOLE.append(done.stdout + done.stderr)
    return done


def _clean_env() -> dict[str, str]:
    """No Prefect or MLflow address from the test session: the workspaces name their own."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("PREFECT_", "MLFLOW_TRACKING", "OBJREG_"))}


def _at_once(*commands: list[str]) -> list[subprocess.CompletedProcess]:
    procs = [subprocess.Popen([OBJREG, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env=_clean_env()) for args in commands]
    done = []
    for args, proc in zip(commands, procs, strict=True):
        output, _ = proc.communicate(timeout=600)
        CONSOLE.append(output)
        done.append(subprocess.CompletedProcess(args, proc.returncode, output, ""))
    return done


@pytest.fixture(scope="module")
def services(tmp_path_factory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("services")
    up = _objreg("services", "up", "--dir", str(folder))
    assert up.returncode == 0, up.stdout + up.stderr
    record = json.loads((folder / "services.json").read_text())
    yield folder, record
    _objreg("services", "down", "--dir", str(folder))


def _cell(initialised_template: Path, root: Path, cell: str, record: dict, own_model: bool,
          dvc_remote: Path | None = None, model: str = "objreg-detector") -> Path:
    shutil.copytree(initialised_template, root, symlinks=True)
    address = urls(record)
    remote = {"dvc_remote": str(dvc_remote)} if dvc_remote else {}
    set_params(root, {**LEARN, **OPEN_GATES,
                      "workspace": {"cell": cell, "mlflow_tracking_uri": address["MLFLOW_TRACKING_URI"],
                                    "prefect_api_url": address["PREFECT_API_URL"], "service_retries": 4,
                                    **remote},
                      "registry": {**OPEN_GATES["registry"], "model_per_cell": own_model,
                                   "detector_model_name": model}})
    CELLS.append(root)
    return root


def test_up_starts_three_servers_and_a_second_up_changes_nothing(services):
    folder, record = services
    rows = _objreg("services", "status", "--dir", str(folder))
    assert rows.returncode == 0 and rows.stdout.count(" up ") == 3, rows.stdout
    again = _objreg("services", "up", "--dir", str(folder))
    assert again.returncode == 0 and "starting" not in again.stdout
    assert json.loads((folder / "services.json").read_text())["pids"] == record["pids"]
    assert stat.S_IMODE(ServicesFolder(folder).pgpass.stat().st_mode) == 0o600
    with urllib.request.urlopen(urls(record)["MLFLOW_TRACKING_URI"] + "/health", timeout=5) as reply:
        assert reply.status == 200


def test_two_cells_train_at_once_each_into_its_own_model(services, initialised_template, tmp_path):
    _, record = services
    cells = {name: _cell(initialised_template, tmp_path / name, name, record, own_model=True)
             for name in ("a", "b")}
    for done in _at_once(*(["train-base", "--time-budget", "3", "-w", str(ws)] for ws in cells.values())):
        assert done.returncode == 0, done.stdout[-2000:]
        assert "taking the slot" not in done.stdout  # nothing shared: no slot, no data followed
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    for name in cells:
        champion = get_version(client, f"objreg-detector-{name}", CHAMPION)
        assert champion.version == "1" and champion.tags[CELL_TAG] == name
        assert client.get_run(champion.run_id).data.tags[CELL_TAG] == name
        assert champion.source.startswith("mlflow-artifacts:")  # kept by the server, not the cell


def test_two_cells_sharing_one_model_take_turns_and_the_champion_knows_both_new_classes(
        services, initialised_template, tmp_path):
    _, record = services
    remote = tmp_path / "plant-dvc-remote"  # the DVC remote both cells push to and pull from
    cells = {name: _cell(initialised_template, tmp_path / name, name, record, own_model=False,
                         dvc_remote=remote) for name in ("c", "d")}
    for done in _at_once(*(["init", str(ws)] for ws in cells.values())):  # DVC to the shared remote
        assert done.returncode == 0, done.stdout[-2000:]
    base = _objreg("train-base", "--time-budget", "3", "-w", str(cells["c"]))  # the plant's base: v1
    assert base.returncode == 0, base.stdout[-2000:]

    kinds = {"c": "kiwi", "d": "plum"}
    captures = {name: make_captures(ws, tmp_path / f"{kinds[name]}-views", kinds[name])
                for name, ws in cells.items()}
    runs = _at_once(*(["learn", "--label", kinds[name], "--captures", str(captures[name] / "front"),
                       "--captures-back", str(captures[name] / "back"), "-w", str(ws)]
                      for name, ws in cells.items()))
    for done in runs:
        assert done.returncode == 0, done.stdout[-2000:]
    assert all("taking the slot of shared model objreg-detector" in done.stdout for done in runs)
    assert sum("checking it out" in done.stdout for done in runs) == 1  # the second on the first's data
    flow_runs = _prefect_flow_runs(urls(record)["PREFECT_API_URL"])
    assert sum(run["state_type"] == "COMPLETED" and run["name"] in ("learn-kiwi", "learn-plum")
               for run in flow_runs) == 2, [run["name"] for run in flow_runs]
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    versions = list_versions(client, "objreg-detector")
    cells_of = [v.tags[CELL_TAG] for v in versions]  # newest first: the two registrations, the base
    assert sorted(cells_of[:2]) == ["c", "d"] and cells_of[2:] == ["c"]
    champion = get_version(client, "objreg-detector", CHAMPION)
    assert champion.version == "3"
    assert sorted(champion.tags["classes"].split(",")) == ["apple", "kiwi", "lime", "plum"]
    for ws in cells.values():
        status = _objreg("data", "status", "-w", str(ws))
        assert status.returncode == 0 and status.stdout.startswith("clean at "), status.stdout
    last = cells[champion.tags[CELL_TAG]]  # the cell that registered last is on the champion's data
    assert _objreg("data", "status", "-w", str(last)).stdout.startswith(
        f"clean at {champion.tags['data_version']}")


def test_a_cell_worker_killed_mid_registration_loses_nothing_and_a_rerun_finishes_it(
        services, tmp_path):
    _, record = services
    ws = CELLS[0]  # cell a, own model, its base champion v1
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    deployed = _objreg("deploy", "--pool", "cells", "-w", str(ws))
    assert deployed.returncode == 0 and "prefect worker start --pool cells --work-queue a" in deployed.stdout
    views = make_captures(ws, tmp_path / "pear-views", "pear")
    api = urls(record)["PREFECT_API_URL"]
    first = _flow_run(api, "learn-object/learn-object-a", {"label": "pear", "captures": str(views / "front"),
                                                          "captures_back": str(views / "back")})
    worker = _worker(api, tmp_path / "worker-1.log")
    _wait(lambda: _last_commit(ws).startswith("data: learn pear"), 180, "the views to be committed")
    _kill_with_children(worker)  # as a power cut would: the worker and the flow run it started
    assert get_version(client, "objreg-detector-a", CHAMPION).version == "1"
    assert _objreg("data", "status", "-w", str(ws)).returncode == 0

    # the operator asks again from the cell's terminal: the same session continues
    again = _objreg("learn", "--label", "pear", "--captures", str(views / "front"), "--captures-back",
                    str(views / "back"), "-w", str(ws))
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert "already in the data: continuing its registration" in again.stdout + again.stderr
    assert _state(api, first) != "COMPLETED"
    champion = get_version(client, "objreg-detector-a", CHAMPION)
    assert champion.version == "2" and champion.tags[CELL_TAG] == "a"
    assert champion.tags["classes"].split(",") == ["apple", "lime", "pear"]
    assert champion.tags["data_version"] in (ws / "data.dvc").read_text()

    # the engineer's commands against the server: detect downloads the champion through it
    detected = _objreg("detect", str(views / "front"), "--out", str(tmp_path / "preds.json"),
                       "--score-threshold", "0", "-w", str(ws))
    assert detected.returncode == 0 and "detections in" in detected.stdout, detected.stderr[-2000:]
    # what is checked is the champion's path through the server, not the tiny model: trained 4 s
    # beside a busy neighbour it found nothing on the views at all in 2 of 3 suite runs
    named = {entry["file_name"] for entry in json.loads((tmp_path / "preds.json").read_text())}
    assert named <= {str(path) for path in (views / "front").iterdir()}
    rolled = _objreg("rollback", "-w", str(ws))
    assert rolled.returncode == 0 and "champion: v2 -> v1" in rolled.stdout
    assert get_version(client, "objreg-detector-a", CHAMPION).version == "1"


def test_two_cell_workers_register_into_one_model_at_once_and_a_killed_one_loses_nothing(
        services, initialised_template, tmp_path):
    """Two cells of one shared model, each with its own process worker, are sent a request at the
    same moment. Cell f's worker is killed once f holds the model's slot and has committed its
    views; cell e's registration still lands (after the slot's lease runs out, if f held it
    first), and f's rerun from the terminal finishes f's."""
    _, record = services
    api = urls(record)["PREFECT_API_URL"]
    model = "objreg-plant"  # a model of its own: the other tests' versions do not move
    remote = tmp_path / "plant-dvc-remote"
    cells = {name: _cell(initialised_template, tmp_path / name, name, record, own_model=False,
                         dvc_remote=remote, model=model) for name in ("e", "f")}
    for ws in cells.values():
        done = _objreg("init", str(ws))
        assert done.returncode == 0, done.stdout[-2000:]
        deployed = _objreg("deploy", "--pool", "cells", "-w", str(ws))
        assert deployed.returncode == 0, deployed.stdout[-2000:] + deployed.stderr[-2000:]
    base = _objreg("train-base", "--time-budget", "3", "-w", str(cells["e"]))  # the plant's base: v1
    assert base.returncode == 0, base.stdout[-2000:]
    kinds = {"e": "kiwi", "f": "plum"}
    views = {name: make_captures(ws, tmp_path / f"{kinds[name]}-views", kinds[name])
             for name, ws in cells.items()}
    workers = {name: _worker(api, tmp_path / f"worker-{name}.log", queue=name) for name in cells}
    runs = {name: _flow_run(api, f"learn-object/learn-object-{name}",
                            {"label": kinds[name], "captures": str(views[name] / "front"),
                             "captures_back": str(views[name] / "back")}) for name in cells}
    try:
        _wait(lambda: _last_commit(cells["f"]).startswith("data: learn plum"), 300,
              "cell f's views to be committed")
        _kill_with_children(workers["f"])  # a power cut on cell f, holding the model's slot
        _wait(lambda: _state(api, runs["e"]) in ("COMPLETED", "FAILED", "CRASHED"), 300,
              "cell e's registration")
    finally:
        for worker in workers.values():
            if worker.poll() is None:
                _kill_with_children(worker)
    assert _state(api, runs["e"]) == "COMPLETED", (tmp_path / "worker-e.log").read_text()[-3000:]
    assert _state(api, runs["f"]) != "COMPLETED"
    for ws in cells.values():  # f's data is whole: its commit, or none
        assert _objreg("data", "status", "-w", str(ws)).returncode == 0

    again = _objreg("learn", "--label", "plum", "--captures", str(views["f"] / "front"), "--captures-back",
                    str(views["f"] / "back"), "-w", str(cells["f"]))
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    # f's views stay in its data when e registered before f took the slot; when e registered
    # after, f first checks out e's data (which lacks them) and adds them again
    assert ("already in the data: continuing its registration" in again.stdout
            or "checking it out" in again.stdout), again.stdout[-2000:]
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    champion = get_version(client, model, CHAMPION)
    assert sorted(champion.tags["classes"].split(",")) == ["apple", "kiwi", "lime", "plum"]
    assert sorted(v.tags[CELL_TAG] for v in list_versions(client, model)) == ["e", "e", "f"]
    assert _objreg("data", "status", "-w", str(cells["f"])).stdout.startswith(
        f"clean at {champion.tags['data_version']}")


def test_a_cell_hands_its_training_to_a_trainer_that_pulls_the_views_from_the_dvc_remote(
        services, initialised_template, tmp_path):
    """Cell g ingests, labels and commits its views; trainer t1, a workspace of its own on another
    work pool, checks that data version out of the shared DVC remote, trains, judges and
    registers. The first time, the trainer cannot reach the remote: nothing is trained, the
    champion stays, and the cell's data goes back to the version before."""
    _, record = services
    api = urls(record)["PREFECT_API_URL"]
    remote = tmp_path / "plant-dvc-remote"
    cell = _cell(initialised_template, tmp_path / "g", "g", record, own_model=True, dvc_remote=remote)
    trainer = _cell(initialised_template, tmp_path / "trainer", "", record, own_model=False,
                    dvc_remote=remote)
    for ws in (cell, trainer):
        done = _objreg("init", str(ws))
        assert done.returncode == 0, done.stdout[-2000:]
    assert _objreg("train-base", "--time-budget", "3", "-w", str(cell)).returncode == 0  # g's v1
    deployed = _objreg("deploy", "--trainer", "t1", "--pool", "trainers", "-w", str(trainer))
    assert deployed.returncode == 0, deployed.stdout[-2000:] + deployed.stderr[-2000:]
    assert "prefect worker start --pool trainers --work-queue t1" in deployed.stdout
    set_params(cell, {"workspace": {"trainer": "t1"}})
    before = _objreg("data", "status", "-w", str(cell)).stdout
    views = make_captures(cell, tmp_path / "plum-views", "plum")
    learn = ["learn", "--label", "plum", "--captures", str(views / "front"), "--captures-back",
             str(views / "back"), "-w", str(cell)]
    unplugged = tmp_path / "unplugged"  # the trainer's mount of the remote, gone: a plain file
    unplugged.write_text("")
    remote_on_trainer = [str(Path(sys.executable).with_name("dvc")), "remote", "modify", "--local", "local"]
    subprocess.run([*remote_on_trainer, "url", str(unplugged)], cwd=trainer, check=True)
    worker = _worker(api, tmp_path / "trainer-worker.log", queue="t1", pool="trainers")
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    try:
        failed = _objreg(*learn)
        assert failed.returncode == 1, failed.stdout[-2000:] + failed.stderr[-2000:]
        said = failed.stdout + failed.stderr  # the flow's prints go to its log, on stderr
        assert "handing over to trainer t1" in said and "restoring data version" in said, said[-2000:]
        error = said.strip().splitlines()[-1]
        assert error.startswith("error: trainer t1, run ") and "could not be fetched" in error, error
        assert "Not a directory" in error  # DVC's own reason
        assert get_version(client, "objreg-detector-g", CHAMPION).version == "1"
        assert _objreg("data", "status", "-w", str(cell)).stdout.splitlines()[0] == before.splitlines()[0]

        subprocess.run([*remote_on_trainer, "--unset", "url"], cwd=trainer, check=True)  # plugged in again
        again = _objreg(*learn)
        assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
        assert "trainer t1 registered objreg-detector-g v2" in again.stdout + again.stderr
        champion = get_version(client, "objreg-detector-g", CHAMPION)
        trained = _flow_run_record(api, client.get_run(champion.run_id).data.tags["prefect.flow_run_id"])

        # the same request reaches the trainer a second time (a cell's retry): it is not trained twice
        duplicate = _flow_run(api, "train-registration/train-t1", trained["parameters"])
        _wait(lambda: _state(api, duplicate) in ("COMPLETED", "FAILED", "CRASHED"), 120, "the duplicate run")
        assert _state(api, duplicate) == "COMPLETED", (tmp_path / "trainer-worker.log").read_text()[-3000:]
    finally:
        _kill_with_children(worker)
    assert "is already registered as objreg-detector-g v2: not training it again" in (
        tmp_path / "trainer-worker.log").read_text()
    assert [v.version for v in list_versions(client, "objreg-detector-g")] == ["2", "1"]
    assert champion.version == "2" and champion.tags[CELL_TAG] == "g"
    assert champion.tags["classes"].split(",") == ["apple", "lime", "plum"]
    with urllib.request.urlopen(f"{api}/deployments/{trained['deployment_id']}", timeout=10) as reply:
        assert json.loads(reply.read())["name"] == "train-t1"  # trained by the trainer's worker
    for ws in (cell, trainer):  # both on the champion's data: pushed by g, pulled by t1
        assert _objreg("data", "status", "-w", str(ws)).stdout.startswith(
            f"clean at {champion.tags['data_version']}")


def test_the_database_password_reaches_no_log_console_file_or_mlflow(services):
    folder, record = services
    password = ServicesFolder(folder).pgpass.read_text().strip().rsplit(":", 1)[1]
    assert len(password) >= 24
    assert not [text for text in CONSOLE if password in text]
    secret = ServicesFolder(folder).pgpass.parent
    holders = [path for path in folder.rglob("*") if path.is_file() and secret not in path.parents
               and password.encode() in path.read_bytes()]
    assert holders == []
    assert len(CELLS) == 8 and len(WORKER_LOGS) == 4  # every workspace and worker made above
    holders = [path for cell in CELLS for path in cell.rglob("*") if path.is_file() and not path.is_symlink()
               and password.encode() in path.read_bytes()]
    holders += [log for log in WORKER_LOGS if password in log.read_text()]
    assert holders == []  # the cells' workspaces: params, logs, Prefect and DVC state
    client = connect(urls(record)["MLFLOW_TRACKING_URI"])
    experiments = [e.experiment_id for e in client.search_experiments()]
    for run in client.search_runs(experiments, max_results=500):
        assert password not in json.dumps({**run.data.params, **run.data.tags})


def test_down_stops_everything_and_a_cell_then_gets_one_line_naming_mlflow(services, initialised_template,
                                                                          tmp_path):
    folder, record = services
    ws = _cell(initialised_template, tmp_path / "e", "e", record, own_model=True)
    stopped = _objreg("services", "down", "--dir", str(folder))
    assert stopped.returncode == 0
    for name in ("mlflow", "prefect", "postgres"):
        assert f"{name}: stopped" in stopped.stdout
    for port in record["ports"].values():
        with socket.socket() as probe:
            assert probe.connect_ex((record["host"], port)) != 0
    assert _objreg("services", "status", "--dir", str(folder)).returncode == 1
    set_params(ws, {"workspace": {"service_retries": 1}})
    models = _objreg("models", "-w", str(ws))
    lines = models.stderr.strip().splitlines()
    assert models.returncode == 1 and len(lines) == 1
    assert f"MLflow at {urls(record)['MLFLOW_TRACKING_URI']}" in lines[0] and "did not answer" in lines[0]


def test_status_of_a_folder_without_services_is_one_line(tmp_path):
    done = _objreg("services", "status", "--dir", str(tmp_path))
    assert done.returncode == 1 and done.stderr.strip().splitlines() == [
        f"error: {tmp_path}: no services here (run `objreg services up --dir {tmp_path}`)"]


def _prefect_flow_runs(api_url: str) -> list[dict]:
    request = urllib.request.Request(f"{api_url}/flow_runs/filter", data=b'{"limit": 200}',
                                     headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())


def _flow_run(api_url: str, deployment: str, parameters: dict) -> str:
    """A new run of ``deployment`` ("flow/deployment") with ``parameters``; its id."""
    with urllib.request.urlopen(f"{api_url}/deployments/name/{deployment}", timeout=10) as reply:
        deployment_id = json.loads(reply.read())["id"]
    body = json.dumps({"parameters": parameters}).encode()
    request = urllib.request.Request(f"{api_url}/deployments/{deployment_id}/create_flow_run", data=body,
                                     headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())["id"]


def _flow_run_record(api_url: str, flow_run_id: str) -> dict:
    with urllib.request.urlopen(f"{api_url}/flow_runs/{flow_run_id}", timeout=10) as reply:
        return json.loads(reply.read())


def _state(api_url: str, flow_run_id: str) -> str:
    return _flow_run_record(api_url, flow_run_id)["state_type"]


def _worker(api_url: str, log: Path, queue: str = "a", pool: str = "cells") -> subprocess.Popen:
    """``prefect worker start`` for a cell's queue (cell a's by default), in a process group of
    its own."""
    env = {**_clean_env(), "PREFECT_API_URL": api_url}
    WORKER_LOGS.append(log)
    with log.open("w") as out:
        return subprocess.Popen([str(Path(sys.executable).with_name("prefect")), "worker", "start",
                                 "--pool", pool, "--work-queue", queue, "--prefetch-seconds", "5"],
                                stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _kill_with_children(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` and every process under it (a worker starts each flow run in a process
    group of its own, which a signal to the worker's group would miss)."""
    import psutil

    family = [*psutil.Process(proc.pid).children(recursive=True), psutil.Process(proc.pid)]
    for member in family:
        member.kill()
    psutil.wait_procs(family, timeout=30)
    proc.wait()


def _last_commit(ws: Path) -> str:
    return subprocess.run(["git", "log", "-1", "--format=%s"], cwd=ws, capture_output=True, text=True).stdout


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s:g} s for {what}")
        time.sleep(0.2)


def test_a_cell_sharing_a_model_without_a_prefect_server_is_refused_in_one_line(workspace, tmp_path):
    set_params(workspace, {"workspace": {"cell": "f"}})
    views = make_captures(workspace, tmp_path / "kiwi-views")
    done = _objreg("learn", "--label", "kiwi", "--captures", str(views / "front"), "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: cell 'f' shares model 'objreg-detector': that needs the Prefect server all cells use "
        "(workspace.prefect_api_url)"]


def test_deploy_without_a_prefect_server_is_refused_in_one_line(workspace):
    done = _objreg("deploy", "--pool", "cells", "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: deploying to a work pool needs a Prefect server: set workspace.prefect_api_url "
        "(or PREFECT_API_URL)"]


def test_a_cell_training_on_a_trainer_without_a_prefect_server_is_refused_in_one_line(workspace, tmp_path):
    views = make_captures(workspace, tmp_path / "kiwi-views")
    set_params(workspace, {"workspace": {"trainer": "t1"}})
    done = _objreg("learn", "--label", "kiwi", "--captures", str(views / "front"), "-w", str(workspace))
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: training on trainer 't1' needs the Prefect server its worker polls "
        "(workspace.prefect_api_url)"]
