"""The training loop: small, and extended by hooks (detectron2's ``HookBase`` pattern).

One loop serves base training and new-object learning. What varies (time budget, schedule
fitting, checkpoints, early stopping, progress, MLflow) lives in hooks (:mod:`ml.engine.hooks`),
called in registration order:

* ``before_train()`` once; ``after_train()`` once, also when training raised;
* ``before_step()`` / ``after_step()`` around every optimizer step (``before_step`` must stay
  cheap: it is on the step's clock);
* ``state_dict()`` / ``load_state_dict()`` for what a resumed run needs back;
* ``end_reserve_s``: seconds the hook needs after the last step (e.g. the final checkpoint),
  which the time budget leaves free.

A hook reads and steers the run through ``self.trainer``: ``step``, ``epoch``,
``batch_in_epoch``, ``steps_per_epoch``, ``losses`` (last step), ``loss_history``, ``evals``,
``elapsed_s()``, ``time_left_s()``, ``request_stop(reason)``, ``model``, ``optimizer``,
``scheduler``, ``device``.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Iterable, Sequence
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from ml.engine.data import DetectionDataset, EpochSampler

STOP_MAX_STEPS = "max_steps"
STOP_MAX_EPOCHS = "max_epochs"
STOP_TIME_BUDGET = "time_budget"
STOP_EARLY = "early_stopping"


class HookBase:
    """Base of all hooks; override what you need. ``trainer`` is set by ``register_hooks``."""

    trainer: Trainer
    end_reserve_s: float = 0.0

    def before_train(self) -> None:
        pass

    def after_train(self) -> None:
        pass

    def before_step(self) -> None:
        pass

    def after_step(self) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class Trainer:
    """Runs optimizer steps over ``loader`` until a limit or a hook stops it.

    Args:
        model: a detector in torchvision's calling convention (losses dict in train mode).
        optimizer: over the trainable parameters.
        loader: a ``DataLoader`` over a :class:`DetectionDataset` with an :class:`EpochSampler`.
        device: where the model lives; batches are moved there.
        scheduler: stepped after every optimizer step (optional).
        max_steps / max_epochs: limits (None: none).
        time_budget_s: the wall-clock budget hooks enforce (the trainer only reports it).
        grad_clip_norm: clip the gradient norm (None: no clipping).
        started_at: ``time.perf_counter()`` value the budget counts from (default: ``train()``).
    """

    def __init__(
        self,
        model: nn.Module,
        optimizer: torch.optim.Optimizer,
        loader: DataLoader,
        device: torch.device,
        *,
        scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
        max_steps: int | None = None,
        max_epochs: int | None = None,
        time_budget_s: float | None = None,
        grad_clip_norm: float | None = None,
        started_at: float | None = None,
    ) -> None:
        if not isinstance(loader.sampler, EpochSampler):
            raise TypeError("the loader must use an EpochSampler")
        if len(loader.dataset) == 0:
            raise ValueError("no training images")
        self.model = model
        self.optimizer = optimizer
        self.loader = loader
        self.device = device
        self.scheduler = scheduler
        self.max_steps = max_steps
        self.max_epochs = max_epochs
        self.time_budget_s = time_budget_s
        self.grad_clip_norm = grad_clip_norm
        self.hooks: list[HookBase] = []

        self.step = 0  # optimizer steps done
        self.epoch = 0  # full passes done
        self.batch_in_epoch = 0  # batches of the current epoch done
        self.losses: dict[str, float] = {}
        self.loss_history: list[tuple[int, dict[str, float]]] = []
        self.evals: list[dict[str, Any]] = []  # appended by evaluation hooks
        self.stop_reason: str | None = None
        self._elapsed_before = 0.0  # seconds spent in earlier (resumed-from) runs
        self._started_at = started_at
        self._t0: float | None = None

    # -- hooks -------------------------------------------------------------------------------
    def register_hooks(self, hooks: Iterable[HookBase | None]) -> None:
        for hook in hooks:
            if hook is None:
                continue
            hook.trainer = weakref.proxy(self)  # no reference cycle
            self.hooks.append(hook)

    # -- clock -------------------------------------------------------------------------------
    def elapsed_s(self) -> float:
        """Seconds of training so far (including earlier runs when resumed)."""
        if self._t0 is None:
            return self._elapsed_before
        return self._elapsed_before + time.perf_counter() - self._t0

    def time_left_s(self) -> float:
        if self.time_budget_s is None:
            return math.inf
        return self.time_budget_s - self.elapsed_s()

    @property
    def steps_per_epoch(self) -> int:
        return math.ceil(len(self.loader.dataset) / self.loader.batch_size)

    @property
    def epoch_float(self) -> float:
        return self.epoch + self.batch_in_epoch / self.steps_per_epoch

    def request_stop(self, reason: str) -> None:
        """Stop after the current step (the first reason given wins)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    # -- loop --------------------------------------------------------------------------------
    def train(self) -> None:
        """Run until a limit or a hook stops training; ``after_train`` always runs."""
        self._t0 = self._started_at if self._started_at is not None else time.perf_counter()
        self.model.train()
        try:
            for hook in self.hooks:
                hook.before_train()
            self._check_limits()
            while self.stop_reason is None:
                self._run_epoch()
        except BaseException as err:
            self.request_stop(f"error: {type(err).__name__}")
            raise
        finally:
            for hook in self.hooks:
                hook.after_train()

    def _check_limits(self) -> None:
        if self.max_steps is not None and self.step >= self.max_steps:
            self.request_stop(STOP_MAX_STEPS)
        if self.max_epochs is not None and self.epoch >= self.max_epochs:
            self.request_stop(STOP_MAX_EPOCHS)

    def _run_epoch(self) -> None:
        sampler: EpochSampler = self.loader.sampler
        sampler.set_epoch(self.epoch, start=self.batch_in_epoch * self.loader.batch_size)
        dataset = self.loader.dataset
        if isinstance(dataset, DetectionDataset):
            dataset.set_epoch(self.epoch)
        for batch in self.loader:
            for hook in self.hooks:
                hook.before_step()
            self.run_step(batch)
            self.step += 1
            self.batch_in_epoch += 1
            if self.batch_in_epoch >= self.steps_per_epoch:
                self.epoch += 1
                self.batch_in_epoch = 0
            for hook in self.hooks:
                hook.after_step()
            self._check_limits()
            if self.stop_reason is not None:
                return

    def run_step(self, batch: tuple[Sequence[torch.Tensor], Sequence[dict]]) -> None:
        images, targets = batch
        images = [im.to(self.device, non_blocking=True) for im in images]
        targets = [{k: v.to(self.device, non_blocking=True) for k, v in t.items()} for t in targets]
        loss_dict = self.model(images, targets)
        loss = sum(loss_dict.values())
        if not torch.isfinite(loss):
            values = {k: float(v.detach()) for k, v in loss_dict.items()}
            raise FloatingPointError(f"loss is {float(loss.detach())} at step {self.step}: {values}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip_norm is not None:
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        self.losses = {k: float(v.detach()) for k, v in loss_dict.items()}
        self.losses["loss"] = float(loss.detach())
        self.loss_history.append((self.step + 1, dict(self.losses)))

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    # -- state -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs besides the model weights (tensors and plain types)."""
        rng: dict[str, Any] = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "elapsed_s": self.elapsed_s(),
            "loss_history": [[s, d] for s, d in self.loss_history],
            "evals": list(self.evals),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
            "rng": rng,
            "hooks": {f"{i}:{type(h).__name__}": h.state_dict() for i, h in enumerate(self.hooks)},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step = int(state["step"])
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])
        self._elapsed_before = float(state["elapsed_s"])
        self.loss_history = [(int(s), dict(d)) for s, d in state["loss_history"]]
        self.losses = dict(self.loss_history[-1][1]) if self.loss_history else {}
        self.evals = list(state["evals"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None and state["scheduler"] is not None:
            self.scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"]["torch"])
        if "cuda" in state["rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        saved = state.get("hooks", {})
        for i, hook in enumerate(self.hooks):
            key = f"{i}:{type(hook).__name__}"
            if key in saved:
                hook.load_state_dict(saved[key])
