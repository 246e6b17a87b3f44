"""One registration at a time: waiting ones say their place in the queue, and it moves."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time

import pytest

from ml.learn import lock as lock_module
from ml.learn.lock import BusyError, describe_place, registration_lock


@pytest.fixture(autouse=True)
def fast_polls(monkeypatch):
    monkeypatch.setattr(lock_module, "POLL_S", 0.05)


def _waiter(lock_file, places: list[int], done: list[str], name: str) -> threading.Thread:
    def run():
        with registration_lock(lock_file, 30, name, places.append):
            done.append(name)
            time.sleep(0.2)
    thread = threading.Thread(target=run)
    thread.start()
    return thread


def _until(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def test_waiting_registrations_say_their_place_and_it_moves_up(tmp_path):
    lock_file = tmp_path / "learn.lock"
    first_places, second_places, done = [], [], []
    with registration_lock(lock_file, 5) as waited:
        assert waited < 1
        first = _waiter(lock_file, first_places, done, "kiwi")
        _until(lambda: first_places)
        second = _waiter(lock_file, second_places, done, "plum")
        _until(lambda: second_places)
        assert first_places == [1] and second_places == [2]
    first.join(10)
    second.join(10)
    assert sorted(done) == ["kiwi", "plum"]
    if done[0] == "kiwi":  # the lock went in arrival order: the second moved up while it waited
        assert second_places == [2, 1]
    assert not list((tmp_path / "learn.lock.queue").glob("*.json"))  # tickets removed


def test_tickets_of_dead_processes_do_not_count(tmp_path):
    lock_file = tmp_path / "learn.lock"
    queue = tmp_path / "learn.lock.queue"
    queue.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()
    (queue / f"{0:020d}-{dead.pid}-1.json").write_text(json.dumps(
        {"pid": dead.pid, "host": os.uname().nodename, "label": "ghost"}))
    places, done = [], []
    with registration_lock(lock_file, 5):
        waiter = _waiter(lock_file, places, done, "kiwi")
        _until(lambda: places)
    waiter.join(10)
    assert places == [1] and done == ["kiwi"]


def test_a_wait_longer_than_allowed_is_a_busy_error(tmp_path):
    lock_file = tmp_path / "learn.lock"
    places = []
    with registration_lock(lock_file, 5):
        with pytest.raises(BusyError, match="waited 0.2 s"):
            with registration_lock(lock_file, 0.2, "kiwi", places.append):
                pass
    assert places == [1]
    assert not list((tmp_path / "learn.lock.queue").glob("*.json"))


def test_the_place_reads_as_a_sentence():
    assert describe_place(1) == "queued behind the running registration (place 1 in the queue)"
    assert describe_place(3) == ("queued behind the running registration and 2 waiting before "
                                 "this one (place 3 in the queue)")
