"""One ``objreg learn`` request as the operator made it (no Prefect, no torch).

The CLI builds it once from its options and hands it down unchanged: to the request checks
(:func:`flows.learn_request.check_request`), to the warm worker (as keyword arguments of its
task) or to the learn-object flow in this process. ``None`` means "the workspace's params
decide" (``learn.time_budget_s``, ``learn.replay``, ``learn.freeze``, ``export.enabled``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, kw_only=True)
class LearnRequest:
    """The learn-object flow's arguments (see :func:`flows.learn_object.learn_object`), by
    keyword only: the one description of a request that the CLI, the worker and the flow share."""

    workspace: str
    label: str
    captures: str | None = None
    captures_back: str | None = None
    time_budget_s: float | None = None
    update: bool = False
    review: bool = False
    camera: str | None = None
    replay: str | None = None
    freeze: str | None = None
    export: bool | None = None
    resume: bool = False
    triggered_at: float | None = None  # epoch seconds of the operator's ask (the CLI's start)
    queued_s: float = 0.0  # of the time since, spent waiting for another registration's turn

    def arguments(self) -> dict[str, Any]:
        """The flow's (and the worker task's) keyword arguments: plain JSON values."""
        return dataclasses.asdict(self)

    @property
    def folders(self) -> list[str]:
        """The capture folders given (front, then back)."""
        return [c for c in (self.captures, self.captures_back) if c]
