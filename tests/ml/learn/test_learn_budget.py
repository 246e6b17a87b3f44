"""The training's share of a registration's budget, and the measured judging speed it uses."""

from __future__ import annotations

import pytest

from ml.learn.budget import (
    GUESSED_BODY_S_PER_IMAGE,
    GUESSED_JUDGE_S_PER_IMAGE,
    JUDGE_SPEED_FILE,
    BudgetError,
    body_seconds_per_image,
    judge_seconds_per_image,
    judging_seconds,
    machine_probe_s,
    save_judge_seconds_per_image,
    save_registration_judge_speed,
    training_seconds,
)


def test_training_gets_what_is_left_after_the_judge_and_the_reserve():
    # 60 s budget, 14 s spent, 81 gate images at 0.05 s, 6 s kept for registering
    assert training_seconds(60.0, 14.0, 81, 0.05, 6.0) == pytest.approx(60 - 14 - 4.05 - 6)


def test_uncached_gate_images_cost_their_body_maps_besides():
    # 100 gate images at 0.05 s, 12 of them uncached at 0.2 s of body maps each
    assert judging_seconds(100, 0.05, 12, 0.2) == pytest.approx(100 * 0.05 + 12 * 0.2)
    assert training_seconds(60.0, 14.0, 100, 0.05, 3.0, uncached_images=12, body_s_per_image=0.2) \
        == pytest.approx(60 - 14 - judging_seconds(100, 0.05, 12, 0.2) - 3.0)


def test_a_budget_spent_before_training_says_what_took_it():
    with pytest.raises(BudgetError, match=r"time budget 20 s leaves 0\.0 s to train \(needs >= 5 s; "
                                          r"18\.0 s spent before training, about 10\.0 s needed "
                                          r"after it\): raise --time-budget"):
        training_seconds(20.0, 18.0, 40, 0.1, 6.0)
    with pytest.raises(BudgetError):  # 4 s left, under the 5 s minimum
        training_seconds(30.0, 20.0, 0, 0.1, 6.0)
    assert training_seconds(30.0, 20.0, 0, 0.1, 6.0, min_train_s=4.0) == pytest.approx(4.0)


def test_the_judging_speed_is_the_last_measurement_else_a_guess(tmp_path):
    assert judge_seconds_per_image(tmp_path) == GUESSED_JUDGE_S_PER_IMAGE
    save_judge_seconds_per_image(tmp_path, 0.051234)
    assert judge_seconds_per_image(tmp_path) == 0.0512
    (tmp_path / JUDGE_SPEED_FILE).write_text("{not json")  # a torn or edited file: the guess
    assert judge_seconds_per_image(tmp_path) == GUESSED_JUDGE_S_PER_IMAGE
    (tmp_path / JUDGE_SPEED_FILE).write_text('{"judge_s_per_image": "fast"}')
    assert judge_seconds_per_image(tmp_path) == GUESSED_JUDGE_S_PER_IMAGE


def test_training_seconds_leaves_room_for_judging():
    assert training_seconds(60, elapsed_s=10, eval_images=50, seconds_per_image=0.2,
                            reserve_s=10) == pytest.approx(30)
    with pytest.raises(BudgetError, match="raise --time-budget"):
        training_seconds(20, elapsed_s=10, eval_images=50, seconds_per_image=0.2, reserve_s=5)


def test_the_new_views_body_passes_are_budgeted_apart():
    # 100 gate images at 0.05 s with cached maps, 8 of them new views needing 0.1 s of body
    # maps (the candidate's; the champion does not run on them)
    assert training_seconds(40.0, 10.0, 100, 0.05, 3.0, uncached_images=8,
                            body_s_per_image=0.1) == pytest.approx(40 - 10 - 5 - 8 * 0.1 - 3)


def test_a_registration_keeps_the_body_speed_priming_measured(tmp_path):
    assert body_seconds_per_image(tmp_path) == GUESSED_BODY_S_PER_IMAGE
    save_judge_seconds_per_image(tmp_path, 0.06, body_s=0.04)  # priming: both
    save_judge_seconds_per_image(tmp_path, 0.05)  # a registration: the judging speed alone
    assert (judge_seconds_per_image(tmp_path), body_seconds_per_image(tmp_path)) == (0.05, 0.04)


def test_a_workspace_primed_with_a_whole_forwards_speed_counts_it_for_the_body(tmp_path):
    import json

    (tmp_path / JUDGE_SPEED_FILE).write_text(json.dumps({"judge_s_per_image": 0.06,
                                                         "forward_s_per_image": 0.1}))
    assert body_seconds_per_image(tmp_path) == 0.1  # an over-count, on the safe side
    save_judge_seconds_per_image(tmp_path, 0.05)
    saved = json.loads((tmp_path / JUDGE_SPEED_FILE).read_text())
    assert saved == {"judge_s_per_image": 0.05, "body_s_per_image": 0.1}


def test_a_registrations_judge_stage_is_saved_as_the_budget_counts_it(tmp_path):
    save_judge_seconds_per_image(tmp_path, 0.06, body_s=0.1)
    # 10 s for 100 gate images, 10 of them with body maps computed: 1 s of body maps, and
    # 100 heads passes in the other 9 s
    save_registration_judge_speed(tmp_path, 10.0, 100, 10)
    assert judge_seconds_per_image(tmp_path) == round(9.0 / 100, 4)
    assert training_seconds(40.0, 10.0, 100, judge_seconds_per_image(tmp_path), 0.0, uncached_images=10,
                            body_s_per_image=0.1) == pytest.approx(40 - 10 - 10, abs=0.01)


def test_a_busier_machine_scales_the_saved_speeds(tmp_path):
    from ml.learn.budget import load_factor

    save_judge_seconds_per_image(tmp_path, 0.05, body_s=0.1, probe_s=0.004)  # priming, quiet
    assert load_factor(tmp_path, 0.008) == pytest.approx(2.0)  # twice as slow now
    assert load_factor(tmp_path, 1.0) == 4.0  # bounded
    assert load_factor(tmp_path, 0.005) == 1.0 and load_factor(tmp_path, 0.0038) == 1.0  # noise
    assert load_factor(tmp_path, 0.003) == pytest.approx(0.75)  # faster than when measured
    assert load_factor(tmp_path, 0.0001) == 0.5  # bounded
    assert load_factor(tmp_path / "nothing-saved", 0.008) == 1.0
    # a registration judged on a busy machine saves its own probe: its speeds are read with it
    save_judge_seconds_per_image(tmp_path, 0.1, probe_s=0.008)
    assert judge_seconds_per_image(tmp_path) == pytest.approx(0.1)
    assert body_seconds_per_image(tmp_path) == pytest.approx(0.2)  # priming's, rescaled
    assert load_factor(tmp_path, 0.004) == pytest.approx(0.5)  # quiet again: twice as fast
    assert 0 < machine_probe_s() < 1.0


@pytest.fixture
def neighbour():
    """A CPU-bound process that is not this one's descendant (its parent exits at once), as a
    neighbour on the robot cell's computer would be: the pid, killed afterwards."""
    import os
    import signal
    import subprocess
    import sys

    spawn = ("import subprocess, sys; print(subprocess.Popen([sys.executable, '-c', "
             "'while True: pass'], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).pid)")
    pid = int(subprocess.run([sys.executable, "-c", spawn], capture_output=True, text=True,
                             check=True).stdout)
    yield pid
    os.kill(pid, signal.SIGKILL)


def test_the_machine_share_sees_a_neighbour_that_a_short_probe_can_miss(neighbour):
    import time

    from ml.learn.budget import MachineShare

    share = MachineShare()
    assert share.others_cores() is None and share.slowdown() == 1.0  # too soon to tell
    time.sleep(2.5)
    assert share.others_cores() >= 0.5  # the spinner's core, whatever else this machine runs
    assert share.slowdown() > 1.2


def test_this_processs_children_count_as_its_own_work():
    """A cold ``objreg learn``'s Prefect server is its child: not a neighbour."""
    import subprocess
    import sys
    import time

    import psutil

    from ml.learn.budget import _own_cpu_s

    me = psutil.Process()
    before = _own_cpu_s(me)
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(2.5)
        assert _own_cpu_s(me) - before >= 0.8
    finally:
        child.kill()
        child.wait()


def test_the_busy_machine_reserve_keeps_the_judges_extra_time(neighbour):
    import time

    from ml.learn.budget import MAX_SLOWDOWN, BusyMachineReserve

    reserve = BusyMachineReserve(judge_s=8.0, reserve_s=2.0, assumed=1.0)
    counted = BusyMachineReserve(judge_s=8.0, reserve_s=2.0, assumed=MAX_SLOWDOWN)  # counted it all
    time.sleep(2.5)
    for hook in (reserve, counted):
        hook.after_step()
    assert reserve.slowdown > 1.2
    assert reserve.end_reserve_s == pytest.approx(10.0 * (reserve.slowdown - 1.0))
    assert reserve.end_reserve_s > 2
    assert counted.end_reserve_s == 0.0


def test_the_reserve_hands_back_what_the_splits_probe_over_read():
    """The split's probe read the machine 4x slower than the judging speeds' own probe; probing
    again before the first step finds it less slow, and the judge's surplus goes to training."""
    from ml.learn.budget import BusyMachineReserve, load_between

    saved = min(machine_probe_s() for _ in range(3))  # the speeds measured on this machine now
    hook = BusyMachineReserve(judge_s=10.0, reserve_s=3.0, assumed=4.0, probe_s=4 * saved,
                              saved_probe_s=saved)
    hook.before_train()
    assert hook.probe_s < 4 * saved and hook.load == load_between(hook.probe_s, saved) < 4.0
    assert hook.end_reserve_s == pytest.approx(10.0 * (hook.load - 4.0))  # the 3 s reserve kept
    assert hook.end_reserve_s < 0
    unprobed = BusyMachineReserve(judge_s=10.0, reserve_s=3.0, assumed=4.0)  # no probe to redo
    unprobed.before_train()
    assert unprobed.load == 4.0 and unprobed.end_reserve_s == 0.0


def test_a_faster_machine_slowed_by_a_neighbour_counts_both():
    """The split counted a machine 0.7x as slow as when the speeds were saved; a neighbour the
    probe missed then slows the training 2x: the judge will take 1.4x the saved seconds."""
    from ml.learn.budget import BusyMachineReserve

    hook = BusyMachineReserve(judge_s=10.0, reserve_s=3.0, assumed=0.7)
    hook.slowdown = 2.0
    hook._update()
    assert hook.end_reserve_s == pytest.approx((10.0 + 3.0) * (1.4 - 0.7))
    hook.slowdown = 1.0  # no neighbour: what the split counted
    hook._update()
    assert hook.end_reserve_s == pytest.approx(0.0)


def test_a_busy_judge_is_saved_at_the_quiet_machines_speed(tmp_path):
    import json

    save_judge_seconds_per_image(tmp_path, 0.06, body_s=0.1, probe_s=0.004)  # priming
    # 20 s for 100 gate images while the judge ran twice as slow: saved as the 10 s of quiet
    save_registration_judge_speed(tmp_path, 20.0, 100, 10, probe_s=0.004, slowdown=2.0)
    assert judge_seconds_per_image(tmp_path) == round(9.0 / 100, 4)
    saved = json.loads((tmp_path / JUDGE_SPEED_FILE).read_text())
    assert saved["probe_s"] == 0.004 and saved["body_s_per_image"] == 0.1
