"""The hooks the engine ships (see :mod:`ml.engine.trainer` for the interface).

Register them in this order (``ml.engine.runner`` does): :class:`TimeBudget`,
:class:`EarlyStopping`, :class:`Checkpointer`, :class:`ProgressBar`, :class:`MlflowLogger`:
a hook sees what the ones before it did in the same step (a new evaluation, a stop request).
"""

from __future__ import annotations

import io
import logging
import math
import re
import statistics
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ml.detector.checkpoint import save_checkpoint
from ml.engine.data import DetectionDataset
from ml.engine.schedule import BudgetedCosineLR
from ml.engine.trainer import STOP_EARLY, STOP_TIME_BUDGET, HookBase
from ml.faults import failpoint

log = logging.getLogger(__name__)


class TimeBudget(HookBase):
    """Stops before the budget runs out and fits the LR schedule's length to it.

    After each step, the next step's time is predicted as the median of the last ``window``
    steps' wall time (hooks included; a median ignores the odd step that also evaluated). Training
    stops when that step plus every hook's ``end_reserve_s`` would pass the budget, so the run
    ends within about one step of it. Every ``refit_every`` steps (and after steps 1, 2, 3, 5)
    the schedule's total is re-estimated as ``steps done + time left / step time`` (time left
    less the hooks' ``end_reserve_s``, which may grow mid-run), capped by
    ``max_steps`` / ``max_epochs``. The step time is the slower of the mean since the first step
    (evaluations amortised) and the recent median: when the machine gets busier mid-run, the
    cosine still ends with the budget instead of stopping half-way down (a loaded 2-core CI run
    ended at 64 % of the peak LR with the mean alone and a refit every 10 steps).
    """

    def __init__(self, budget_s: float, *, window: int = 5, refit_every: int = 1) -> None:
        self.budget_s = float(budget_s)
        self.window = window
        self.refit_every = refit_every
        self._recent: deque[float] = deque(maxlen=window)
        self._last: float | None = None
        self._first_step_end: tuple[float, int] | None = None
        self.total_steps_estimate: int | None = None

    def before_train(self) -> None:
        self.trainer.time_budget_s = self.budget_s
        self._last = self.trainer.elapsed_s()
        self._refit_cap_only()

    def _cap(self) -> int | None:
        t = self.trainer
        caps = []
        if t.max_steps is not None:
            caps.append(t.max_steps)
        if t.max_epochs is not None:
            caps.append(t.max_epochs * t.steps_per_epoch)
        return min(caps) if caps else None

    def _refit_cap_only(self) -> None:
        cap = self._cap()
        if cap is not None:
            self._set_total(cap)

    def _set_total(self, total: int) -> None:
        self.total_steps_estimate = int(total)
        scheduler = self.trainer.scheduler
        if isinstance(scheduler, BudgetedCosineLR):
            scheduler.set_total_steps(total)

    def after_step(self) -> None:
        t = self.trainer
        now = t.elapsed_s()
        assert self._last is not None
        self._recent.append(now - self._last)
        self._last = now
        if self._first_step_end is None:
            self._first_step_end = (now, t.step)
        if t.step in (1, 2, 3, 5) or t.step % self.refit_every == 0:
            self._refit(now)
        next_step = statistics.median(self._recent)
        reserve = sum(h.end_reserve_s for h in t.hooks)
        if now + next_step + reserve >= self.budget_s:
            t.request_stop(STOP_TIME_BUDGET)

    def _refit(self, now: float) -> None:
        t = self.trainer
        t_first, s_first = self._first_step_end
        steps_since = t.step - s_first
        mean = (now - t_first) / steps_since if steps_since > 0 else self._recent[-1]
        per_step = max(mean, statistics.median(self._recent))
        reserve = sum(h.end_reserve_s for h in t.hooks)
        left = max(0.0, self.budget_s - now - reserve)  # the cosine ends where the run will
        total = t.step + int(left / max(per_step, 1e-6))
        cap = self._cap()
        self._set_total(min(total, cap) if cap is not None else total)

    def state_dict(self) -> dict[str, Any]:
        return {"total_steps_estimate": self.total_steps_estimate}


class Checkpointer(HookBase):
    """Writes ``last.pt`` (+ ``last.json`` sidecar, + ``last.state.pt`` trainer state) every
    ``every_s`` seconds and at the end, and ``best.pt`` whenever an evaluation hook marks a new
    best (``trainer.evals[-1]["is_best"]``). Resume with :func:`ml.engine.runner.train_detector`
    ``resume_from=directory``.
    """

    def __init__(
        self, directory: str | Path, *, every_s: float, extra: Mapping[str, Any] | None = None
    ) -> None:
        self.directory = Path(directory)
        self.every_s = float(every_s)
        self.extra = dict(extra or {})
        self._last_save: float = 0.0
        self._seen_evals = 0
        self.end_reserve_s = 0.0
        self.last_path: Path | None = None
        self.best_path: Path | None = None

    @property
    def last_weights(self) -> Path:
        return self.directory / "last.pt"

    @property
    def last_state(self) -> Path:
        return self.directory / "last.state.pt"

    @property
    def best_weights(self) -> Path:
        return self.directory / "best.pt"

    def before_train(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._last_save = self.trainer.elapsed_s()
        self._seen_evals = len(self.trainer.evals)
        # Until a save is measured: time serialising the weights once in memory, times the
        # optimizer state that goes with them (momentum: 1x, Adam: 2x), with some slack.
        t = self.trainer
        probe = time.perf_counter()
        torch.save(t.model.state_dict(), io.BytesIO())
        probe = time.perf_counter() - probe
        states = 2 if isinstance(t.optimizer, torch.optim.Adam | torch.optim.AdamW) else 1
        self.end_reserve_s = 0.02 + 1.5 * probe * (1 + states)

    def _extra(self) -> dict[str, Any]:
        t = self.trainer
        return {**self.extra, "step": t.step, "epoch": round(t.epoch_float, 4), "losses": t.losses}

    def save_last(self) -> Path:
        t0 = time.perf_counter()
        t = self.trainer
        save_checkpoint(t.model, self.last_weights, self._extra())
        tmp = self.last_state.with_suffix(".tmp")
        torch.save(t.state_dict(), tmp)
        tmp.replace(self.last_state)
        self.last_path = self.last_weights
        self.end_reserve_s = time.perf_counter() - t0
        self._last_save = t.elapsed_s()
        failpoint("train")
        return self.last_weights

    def after_step(self) -> None:
        t = self.trainer
        if len(t.evals) > self._seen_evals:
            self._seen_evals = len(t.evals)
            if t.evals[-1].get("is_best"):
                extra = {**self._extra(), "metrics": t.evals[-1]}
                save_checkpoint(t.model, self.best_weights, extra)
                self.best_path = self.best_weights
        if t.stop_reason is None and t.elapsed_s() - self._last_save >= self.every_s:
            self.save_last()

    def after_train(self) -> None:
        if self.trainer.stop_reason and self.trainer.stop_reason.startswith("error"):
            return  # keep the last good periodic checkpoint
        self.save_last()

    @staticmethod
    def load_state(directory: str | Path) -> dict[str, Any]:
        """The trainer state saved in ``directory`` (weights-only load, never unpickles)."""
        path = Path(directory) / "last.state.pt"
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no trainer state to resume from") from None


def group_score(per_class: Mapping[str, float], names: Sequence[str]) -> float:
    """Mean AP50 over the classes in ``names`` that have a finite value (NaN when none)."""
    values = [per_class[n] for n in names if n in per_class and math.isfinite(per_class[n])]
    return float(sum(values) / len(values)) if values else math.nan


class EarlyStopping(HookBase):
    """Evaluates AP50 on a held-out set every ``every_s`` s; watches old and new classes apart.

    ``new_classes`` are the classes being learned now; the rest of ``model.classes`` are old.
    A group *improves* when its mean AP50 beats its best by more than ``min_delta``. Training
    stops when every watched group (old, and new when there is one) has gone ``patience``
    evaluations without improving: new-object learning must neither stall on the new class nor
    keep eroding the old ones; never before ``min_fraction`` of the time budget. An evaluation
    that would not finish inside the time budget is skipped. Each evaluation is appended to
    ``trainer.evals`` as ``{"step", "epoch", "elapsed_s", "seconds", "per_class": {class:
    ap50}, "old", "new", "score", "is_best"}``
    (``score``: mean of the watched groups; ``is_best``: ``score`` is the best so far).
    """

    def __init__(
        self,
        dataset: DetectionDataset,
        *,
        new_classes: Sequence[str] = (),
        every_s: float,
        patience: int,
        min_delta: float,
        batch_size: int = 4,
        max_images: int | None = None,
        backend: str = "auto",
        min_fraction: float = 0.0,
    ) -> None:
        self.dataset = dataset
        self.min_fraction = float(min_fraction)
        self.new_classes = list(new_classes)
        self.every_s = float(every_s)
        self.patience = int(patience)
        self.min_delta = float(min_delta)
        self.batch_size = batch_size
        self.max_images = max_images
        self.backend = backend
        self._last_eval = 0.0
        self._eval_s = 0.0
        self.best: dict[str, float] = {}
        self.bad: dict[str, int] = {}
        self.best_score = -math.inf

    def before_train(self) -> None:
        self._last_eval = self.trainer.elapsed_s()
        unknown = set(self.new_classes) - set(self.trainer.model.classes)
        if unknown:
            raise ValueError(f"new classes {sorted(unknown)} are not classes of the model")

    def groups(self) -> dict[str, list[str]]:
        old = [c for c in self.trainer.model.classes if c not in self.new_classes]
        groups = {"old": old} if old else {}
        if self.new_classes:
            groups["new"] = list(self.new_classes)
        return groups

    def after_step(self) -> None:
        t = self.trainer
        if t.stop_reason is not None or t.elapsed_s() - self._last_eval < self.every_s:
            return
        if t.time_left_s() < 1.5 * self._eval_s:
            return
        self.evaluate()

    def evaluate(self) -> dict[str, Any]:
        """Evaluate now, record the result in ``trainer.evals`` and maybe request the stop."""
        from ml.evaluation import evaluate_predictions, predict_dataset

        t = self.trainer
        t0 = time.perf_counter()
        preds, targets, _ = predict_dataset(
            t.model, self.dataset, batch_size=self.batch_size, device=t.device,
            max_images=self.max_images,
        )
        report = evaluate_predictions(
            preds, targets, t.model.classes, score_threshold=0.5, backend=self.backend
        )
        per_class = {r["class"]: float(r["ap50"]) for _, r in report.per_class.iterrows()}
        self._eval_s = time.perf_counter() - t0
        self._last_eval = t.elapsed_s()
        record = self.update(per_class)
        record["seconds"] = round(self._eval_s, 3)
        t.evals.append(record)
        if self.should_stop():
            t.request_stop(STOP_EARLY)
        return record

    def update(self, per_class: Mapping[str, float]) -> dict[str, Any]:
        """Fold one evaluation's per-class AP50 into the old/new bookkeeping; its record."""
        t = self.trainer
        record: dict[str, Any] = {
            "step": t.step,
            "epoch": round(t.epoch_float, 4),
            "elapsed_s": round(t.elapsed_s(), 3),
            "per_class": dict(per_class),
        }
        watched = []
        for name, members in self.groups().items():
            value = group_score(per_class, members)
            record[name] = value
            if not math.isfinite(value):
                continue
            watched.append(value)
            if value > self.best.get(name, -math.inf) + self.min_delta:
                self.best[name] = value
                self.bad[name] = 0
            else:
                self.bad[name] = self.bad.get(name, 0) + 1
        score = sum(watched) / len(watched) if watched else math.nan
        record["score"] = score
        record["is_best"] = bool(watched) and score > self.best_score
        if record["is_best"]:
            self.best_score = score
        return record

    def should_stop(self) -> bool:
        """Every watched group has gone ``patience`` evaluations without improving, and at least
        ``min_fraction`` of the time budget is spent (a model from scratch can sit at AP 0 for
        minutes before it takes off: stopping there would keep a useless model). With
        ``min_fraction`` > 0 a run that has never scored above 0 is not stopped either."""
        t = self.trainer
        budget = getattr(t, "time_budget_s", None)
        if budget and t.elapsed_s() < self.min_fraction * budget:
            return False
        if self.best_score <= 0 and self.min_fraction > 0:
            return False  # nothing learned yet: only the budget ends such a run
        watched = [g for g in self.groups() if g in self.bad]
        return bool(watched) and all(self.bad[g] >= self.patience for g in watched)

    def state_dict(self) -> dict[str, Any]:
        return {"best": dict(self.best), "bad": dict(self.bad), "best_score": self.best_score}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best = dict(state.get("best", {}))
        self.bad = dict(state.get("bad", {}))
        self.best_score = float(state.get("best_score", -math.inf))


class ProgressBar(HookBase):
    """A rich bar (steps of the estimated total, loss, lr, ETA); silent when nobody watches."""

    def __init__(self, description: str = "train", enabled: bool | None = None, every: int = 1) -> None:
        self.description = description
        self.enabled = enabled
        self.every = every
        self._progress = None
        self._task = None

    def _total(self) -> int | None:
        for hook in self.trainer.hooks:
            if isinstance(hook, TimeBudget) and hook.total_steps_estimate:
                return hook.total_steps_estimate
        return self.trainer.max_steps

    def before_train(self) -> None:
        from ml.progress import interactive, make_progress

        if not (interactive() if self.enabled is None else self.enabled):
            return
        self._progress = make_progress()
        self._progress.start()
        self._task = self._progress.add_task(
            self.description, total=self._total(), completed=self.trainer.step
        )

    def after_step(self) -> None:
        if self._progress is None or self.trainer.step % self.every:
            return
        t = self.trainer
        loss = t.losses.get("loss", math.nan)
        self._progress.update(
            self._task,
            completed=t.step,
            total=max(self._total() or t.step, t.step),
            description=f"{self.description} ep {t.epoch_float:.1f} loss {loss:.3f} lr {t.lr:.2g}",
        )

    def after_train(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


_METRIC_KEY = re.compile(r"[^0-9A-Za-z_\-./ ]")


def metric_key(name: str) -> str:
    """An MLflow-safe metric name (letters, digits, ``_ - . / space``)."""
    return _METRIC_KEY.sub("_", name)


def log_learning_curve(client: Any, run_id: str, loss_history: Sequence[tuple[int, Mapping[str, float]]],
                       evals: Sequence[Mapping[str, Any]] = ()) -> None:
    """Draw the losses of ``loss_history`` (``(step, {loss name: value})``, a trainer's) on a log
    scale, and the old and new classes' AP50 of ``evals`` (a trainer's evaluation records) beside
    them, into the MLflow run as ``plots/learning_curve.png``. Nothing without a history. The
    first drawing in a process costs ~1.7 s (matplotlib's import, the layout)."""
    if not loss_history:
        return
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [s for s, _ in loss_history]
    for key in loss_history[-1][1]:
        ax.plot(steps, [d.get(key, math.nan) for _, d in loss_history], label=key,
                linewidth=2 if key == "loss" else 1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    if evals:
        ax2 = ax.twinx()
        for group in ("old", "new"):
            pts = [(e["step"], e[group]) for e in evals if group in e]
            if pts:
                ax2.plot(*zip(*pts, strict=True), "o--", label=f"val {group} AP50")
        ax2.set_ylabel("AP50")
        ax2.set_ylim(0, 1)
        ax2.legend(loc="upper center", fontsize=8)
    fig.tight_layout()
    client.log_figure(run_id, fig, "plots/learning_curve.png")
    plt.close(fig)


class MlflowLogger(HookBase):
    """Logs to one MLflow run through an explicit client (no fluent active run: Prefect tasks
    run in threads).

    * ``before_train``: ``params`` flattened (``train.lr``, ``model.backbone`` ...);
    * every ``every_steps`` steps: the losses (``train/loss``, ``train/loss_classifier`` ...)
      and ``train/lr`` at ``step``;
    * each new evaluation: ``val/ap50/<class>``, ``val/old_ap50``, ``val/new_ap50``;
    * ``after_train``: ``train/seconds``, ``train/steps``, ``train/epochs``, a ``stop_reason``
      tag, the learning curve ``plots/learning_curve.png`` (unless ``learning_curve`` is
      False: a caller on a clock draws it later, :func:`log_learning_curve`) and
      ``samples/<i>.png``, detections drawn on ``sample_images`` (a few held-out images).
    """

    def __init__(
        self,
        client: Any,
        run_id: str,
        *,
        params: Mapping[str, Any] | None = None,
        every_steps: int = 10,
        sample_images: Sequence[torch.Tensor] = (),
        score_threshold: float = 0.5,
        learning_curve: bool = True,
    ) -> None:
        self.client = client
        self.learning_curve = learning_curve
        self.run_id = run_id
        self.params = dict(params or {})
        self.every_steps = every_steps
        self.sample_images = list(sample_images)
        self.score_threshold = score_threshold
        self._seen_evals = 0
        self._pending: list[tuple[str, float, int]] = []

    def before_train(self) -> None:
        from ml.tracking import log_params

        if self.params:
            log_params(self.client, self.run_id, self.params)
        self._seen_evals = len(self.trainer.evals)

    def _flush(self) -> None:
        from mlflow.entities import Metric

        if not self._pending:
            return
        stamp = int(time.time() * 1000)
        metrics = [Metric(metric_key(k), float(v), stamp, int(s)) for k, v, s in self._pending
                   if math.isfinite(v)]
        for start in range(0, len(metrics), 1000):
            self.client.log_batch(self.run_id, metrics=metrics[start : start + 1000])
        self._pending = []

    def after_step(self) -> None:
        t = self.trainer
        if t.step % self.every_steps == 0 or t.stop_reason is not None:
            self._pending.extend((f"train/{k}", v, t.step) for k, v in t.losses.items())
            self._pending.append(("train/lr", t.lr, t.step))
        while self._seen_evals < len(t.evals):
            record = t.evals[self._seen_evals]
            self._seen_evals += 1
            step = int(record["step"])
            for name, value in record["per_class"].items():
                self._pending.append((f"val/ap50/{name}", value, step))
            for group in ("old", "new"):
                if group in record:
                    self._pending.append((f"val/{group}_ap50", record[group], step))
        if self._pending and (t.step % self.every_steps == 0 or t.stop_reason is not None):
            self._flush()

    def after_train(self) -> None:
        t = self.trainer
        try:
            self._pending.extend(
                [("train/seconds", t.elapsed_s(), t.step), ("train/steps", t.step, t.step),
                 ("train/epochs", t.epoch_float, t.step)]
            )
            self._flush()
            self.client.set_tag(self.run_id, "stop_reason", t.stop_reason or "")
            self._log_learning_curve()
            self._log_samples()
        except Exception:  # noqa: BLE001 - logging must never lose a trained model
            log.exception("MLflow logging after training failed")

    def _log_learning_curve(self) -> None:
        if self.learning_curve:
            log_learning_curve(self.client, self.run_id, self.trainer.loss_history, self.trainer.evals)

    def _log_samples(self) -> None:
        if not self.sample_images:
            return
        from ml.evaluation import draw_detections, predict

        model = self.trainer.model
        predictions = predict(model, self.sample_images, self.score_threshold, device=self.trainer.device)
        for i, (image, pred) in enumerate(zip(self.sample_images, predictions, strict=True)):
            drawn = draw_detections(image, pred, model.classes)
            self.client.log_image(self.run_id, drawn, artifact_file=f"samples/{i:02d}.png")


__all__ = [
    "Checkpointer",
    "EarlyStopping",
    "MlflowLogger",
    "ProgressBar",
    "TimeBudget",
    "group_score",
    "metric_key",
]
