"""The loop and its hooks, on a tiny detector and tiny synthetic images."""

from __future__ import annotations

import math
import statistics
import time
from types import SimpleNamespace

import pytest
import torch
from engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params

from ml.detector import build_detector, load_checkpoint
from ml.engine import EarlyStopping, HookBase, train_detector


def _tiny(**overrides):
    return tiny_model_params(min_size=64, max_size=64, **overrides)


@pytest.fixture
def small(tmp_path):
    root = tmp_path / "data"
    return root, make_shapes(root, per_class=4, size=(64, 64), backgrounds=1)


class _StepClock(HookBase):
    """Records each step's wall time, and when each ended."""

    def __init__(self):
        self.times = []
        self.ends = []

    def before_step(self):
        self._t0 = time.perf_counter()

    def after_step(self):
        self.ends.append(time.perf_counter())
        self.times.append(self.ends[-1] - self._t0)


def test_time_budget_is_respected_within_5_percent(small, tmp_path):
    root, manifest = small
    # a 5% bound must be wider than a step: size the budget to the steps this machine takes now
    # (~0.2 s on two idle cores, 3-4x that beside another test process). 40 steps make it two
    # steps wide: with 25, a loaded fresh-clone CI run (2026-12-19) ended 1.4 s late, 1.8 steps.
    # One thread: two threads on two cores that the other test worker also uses stall.
    probe = _StepClock()
    train_detector(build_detector(CLASSES, _tiny()), manifest, root,
                   tiny_train_params(max_steps=3, time_budget_s=60.0, batch_size=2, num_threads=1),
                   out_dir=tmp_path / "probe", hooks=[probe])
    budget = max(6.0, 40 * statistics.median(probe.times))
    model = build_detector(CLASSES, _tiny())
    clock = _StepClock()
    t0 = time.perf_counter()
    params = tiny_train_params(time_budget_s=budget, batch_size=2, num_threads=1)
    result = train_detector(model, manifest, root, params, out_dir=tmp_path / "out", hooks=[clock])
    took = time.perf_counter() - t0
    assert result.stop_reason == "time_budget"
    step = statistics.median(clock.times)
    if step > 0.05 * budget:  # the load rose sharply between the probe and the run
        pytest.skip(f"steps of {step:.2f} s cannot resolve a 5% bound of a {budget} s budget")
    assert took <= 1.05 * budget, (took, result.steps)
    # Early only by the step it expected next: the median of the last five, end to end (a loaded
    # run, 2026-12-24, saw its last steps slow beside the other test worker and stopped 2.4 s
    # early, rightly: another step would have run late).
    last = [b - a for a, b in zip(clock.ends[-6:-1], clock.ends[-5:], strict=True)]
    expected_next = statistics.median(last)
    assert budget - took <= expected_next + 0.05 * budget, (took, last)
    # the cosine was fitted to the budget: training ended near the end of the schedule
    assert result.final_lr < 0.25 * params.lr, result.final_lr
    assert result.checkpoint_path is not None and result.checkpoint_path.is_file()
    assert load_checkpoint(result.checkpoint_path).classes == CLASSES


def _run(root, manifest, out, steps=4, hooks=(), resume=None, seed=0):
    torch.manual_seed(123)
    model = build_detector(CLASSES, _tiny())
    params = tiny_train_params(max_steps=steps, time_budget_s=300.0, batch_size=2, seed=seed,
                               color_jitter=0.2, scale_min=0.9, scale_max=1.1)
    return train_detector(model, manifest, root, params, out_dir=out, hooks=hooks, resume_from=resume)


class _StopAt(HookBase):
    """Interrupts a run after ``step`` steps (as a crash or a kill would, minus the crash)."""

    def __init__(self, step):
        self.step = step

    def after_step(self):
        if self.trainer.step >= self.step:
            self.trainer.request_stop("interrupted")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted 4-step run, and the same run (same seed) interrupted after 2 steps."""
    base = tmp_path_factory.mktemp("runs")
    root = base / "data"
    manifest = make_shapes(root, per_class=4, size=(64, 64), backgrounds=1)
    full = _run(root, manifest, base / "full")
    first = _run(root, manifest, base / "resumed", hooks=[_StopAt(2)])
    return root, manifest, full, first, base / "resumed"


def test_same_seed_same_loss_sequence(runs, tmp_path):
    root, manifest, full, first, _ = runs
    assert full.stop_reason == "max_steps" and full.steps == 4
    assert first.stop_reason == "interrupted" and first.steps == 2
    assert first.loss_history == full.loss_history[:2]  # two runs, same seed: same losses
    other = _run(root, manifest, tmp_path / "other", hooks=[_StopAt(1)], seed=1)
    assert other.loss_history[0] != full.loss_history[0]


def test_resume_continues_exactly(runs):
    root, manifest, full, _, folder = runs
    assert (folder / "last.state.pt").is_file()
    second = _run(root, manifest, folder, resume=folder)
    assert second.steps == 4 and second.stop_reason == "max_steps"
    assert second.loss_history == full.loss_history  # steps 3-4 as if never interrupted


def test_max_epochs_stops_and_the_bar_draws_when_asked(small, tmp_path, capsys):
    root, manifest = small
    torch.manual_seed(0)
    params = tiny_train_params(max_epochs=1, batch_size=4, time_budget_s=300.0)
    result = train_detector(build_detector(CLASSES, _tiny()), manifest, root, params,
                            out_dir=tmp_path / "o", progress=True)
    assert "loss" in capsys.readouterr().err  # the rich bar (off by default when not a TTY)
    assert result.stop_reason == "max_epochs" and result.epochs == 1.0
    assert result.steps == math.ceil(len(manifest) / 4)  # 10 single-object images


def _early(patience=2, min_delta=0.01, new=("square",)):
    hook = EarlyStopping(dataset=None, new_classes=new, every_s=1.0, patience=patience, min_delta=min_delta)
    hook.trainer = SimpleNamespace(step=0, epoch_float=0.0, elapsed_s=lambda: 0.0,
                                   model=SimpleNamespace(classes=CLASSES))
    return hook


def test_early_stopping_waits_for_old_and_new_classes_to_stall():
    hook = _early()
    seq = [(0.5, 0.1), (0.5, 0.3), (0.5, 0.5), (0.5, 0.5), (0.5, 0.5)]
    stops = []
    for old, new in seq:
        record = hook.update({"disc": old, "square": new})
        stops.append(hook.should_stop())
    assert record["old"] == 0.5 and record["new"] == 0.5
    # old stalls from the 2nd evaluation on, but new still improves until the 3rd
    assert stops == [False, False, False, False, True]


def test_early_stopping_watches_old_only_in_base_training():
    hook = _early(new=())
    assert list(hook.groups()) == ["old"]
    for value in (0.2, 0.4, 0.4, 0.405):
        hook.update({"disc": value, "square": value})
    assert hook.should_stop()
    assert hook.update({"disc": 0.9, "square": 0.9})["is_best"] and not hook.should_stop()


def test_early_stopping_never_before_its_share_of_the_budget():
    hook = _early(new=())
    hook.min_fraction = 0.5
    clock = {"now": 10.0}
    hook.trainer.time_budget_s = 100.0
    hook.trainer.elapsed_s = lambda: clock["now"]
    for _ in range(4):
        hook.update({"disc": 0.0, "square": 0.0})  # a model from scratch, still at AP 0
    assert not hook.should_stop()
    clock["now"] = 60.0
    assert not hook.should_stop()  # past its share, but it has never scored: the budget decides
    for value in (0.3, 0.3, 0.3):
        hook.update({"disc": value, "square": value})
    assert hook.should_stop()


class FakeMlflow:
    """Records what the MLflow hook sends (the real client needs a store: seconds to set up)."""

    def __init__(self):
        self.params, self.metrics, self.tags, self.figures, self.images = {}, [], {}, [], []

    def log_batch(self, run_id, metrics=(), params=(), tags=()):
        assert run_id == "run-1"
        self.params.update({p.key: p.value for p in params})
        self.metrics.extend(metrics)

    def set_tag(self, run_id, key, value):
        self.tags[key] = value

    def log_figure(self, run_id, figure, artifact_file):
        self.figures.append(artifact_file)

    def log_image(self, run_id, image, artifact_file):
        assert image.dtype.name == "uint8" and image.ndim == 3
        self.images.append(artifact_file)


def test_early_stopping_and_mlflow_logging_in_a_run(tmp_path):
    root = tmp_path / "data"
    manifest = make_shapes(root, per_class=3, size=(64, 64), splits=("train", "val"), backgrounds=0)
    torch.manual_seed(0)
    model = build_detector(CLASSES, _tiny())
    client = FakeMlflow()
    # min_delta > 1: nothing improves after the first evaluation -> stops after 1 + patience
    params = tiny_train_params(batch_size=2, eval_every_s=1e-6, early_stop_patience=1,
                               early_stop_min_delta=2.0, log_every_steps=1, time_budget_s=120.0,
                               early_stop_min_fraction=0.0)
    result = train_detector(model, manifest, root, params, out_dir=tmp_path / "o",
                            new_classes=["square"], mlflow_client=client, run_id="run-1")
    assert result.stop_reason == "early_stopping"
    assert len(result.evals) == 2 and result.steps == 2
    assert {"old", "new", "per_class"} <= set(result.evals[0])
    assert result.best_checkpoint_path is not None and result.best_checkpoint_path.is_file()
    assert result.best_metrics["step"] == 1
    # MLflow: params flattened, per-step losses, per-class metrics, curve, samples
    assert client.params["train.lr"] == str(params.lr)
    assert client.params["model.backbone"] == "mobilenet_v3_large_fpn"
    keys = {(m.key, m.step) for m in client.metrics}
    assert {("train/loss", 1), ("train/loss", 2), ("train/lr", 2)} <= keys
    assert ("val/ap50/disc", 1) in keys or ("val/old_ap50", 1) in keys
    assert client.tags["stop_reason"] == "early_stopping"
    assert client.figures == ["plots/learning_curve.png"]
    assert len(client.images) == 4 and client.images[0].startswith("samples/")


def test_non_finite_loss_stops_with_the_loss_dict(small, tmp_path, monkeypatch):
    root, manifest = small
    model = build_detector(CLASSES, _tiny())
    monkeypatch.setattr(model.roi_heads, "box_loss",
                        lambda *a, **k: {"loss_classifier": torch.tensor(float("nan"), requires_grad=True)})
    with pytest.raises(FloatingPointError, match="loss_classifier"):
        train_detector(model, manifest, root, tiny_train_params(max_steps=2), out_dir=tmp_path / "o")
