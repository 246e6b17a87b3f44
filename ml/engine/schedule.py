"""Learning-rate schedule fitted to a wall-clock budget.

Linear warm-up (torchvision references' factor 1/1000) then cosine down to
``lr * final_factor`` at ``total_steps``. ``total_steps`` is not known up front under a time
budget: the :class:`~ml.engine.hooks.TimeBudget` hook measures the step time and calls
:meth:`BudgetedCosineLR.set_total_steps` now and then so the cosine ends when the budget does
(ultralytics re-fits its scheduler per epoch the same way). The warm-up is capped to a fifth of
the estimated total so a short budget is not all warm-up.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

WARMUP_FACTOR = 1e-3
MAX_WARMUP_FRACTION = 0.2


class BudgetedCosineLR(LRScheduler):
    """Warm-up + cosine whose length can be re-set while training. Stepped once per step."""

    def __init__(
        self,
        optimizer: Optimizer,
        total_steps: int,
        warmup_steps: int,
        *,
        final_factor: float = 0.01,
        warmup_factor: float = WARMUP_FACTOR,
        last_epoch: int = -1,
    ) -> None:
        self.total_steps = max(1, int(total_steps))
        self.warmup_steps = max(0, int(warmup_steps))
        self.final_factor = float(final_factor)
        self.warmup_factor = float(warmup_factor)
        super().__init__(optimizer, last_epoch)

    def set_total_steps(self, total_steps: int) -> None:
        """Re-fit the schedule to end at ``total_steps``; applies from the next step."""
        self.total_steps = max(1, int(total_steps))

    def effective_warmup(self) -> int:
        return min(self.warmup_steps, int(MAX_WARMUP_FRACTION * self.total_steps))

    def factor(self, step: int) -> float:
        """LR multiplier for 0-based ``step``."""
        warmup = self.effective_warmup()
        if step < warmup:
            alpha = step / warmup
            return self.warmup_factor * (1 - alpha) + alpha
        span = max(1, self.total_steps - warmup)
        progress = min(1.0, max(0.0, (step - warmup) / span))
        cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.final_factor + (1.0 - self.final_factor) * cosine

    def get_lr(self) -> list[float]:
        f = self.factor(self.last_epoch)
        return [base * f for base in self.base_lrs]
