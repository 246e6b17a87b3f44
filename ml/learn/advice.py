"""One line for the operator of a held-back registration: what to do, from what was measured.

The first rule that applies speaks:

1. few views: the labeller kept fewer than twice ``ingest.min_images`` of the captured views,
   and the new class is under its bar: "new views too few: 12 of 60 accepted: ...";
2. a busy machine: other processes slowed the training at least :data:`BUSY_SLOWDOWN` times
   (``ml.learn.budget.MachineShare``): "this computer was busy ...: retry when it is free";
3. a confusion: on at least :data:`CONFUSED_SHARE` of the gate images showing the new object
   an old class fires on it (or the new class on an old one's): "looks like cow on 40 % of its
   views: capture the parts that differ";
4. unknown objects alone: "it calls unknown objects by known names: ...";
5. an unsure verdict (fewer than :data:`UNSURE` of the gate's draws agree): more test pictures;
6. otherwise the training was short: "retry with --time-budget 90" (twice the budget).

Pure Python: the CLI and the reports use it without torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

CONFUSED_SHARE = 0.25  # of the gate images showing one class, the other fired on it
UNSURE = 0.7  # the verdict's certainty under which the gate says it is unsure
BUSY_SLOWDOWN = 1.5  # a training this much slower for other processes' work had a busy machine


def advice_line(info: Mapping[str, Any], min_images: int, new_class_min_ap50: float) -> str | None:
    """The advice for a registration summary ``info`` (:class:`flows.reports.LearnSummary`:
    ``promoted``, ``table``, ``confusions``, ``ingest``, ``label``, ``time_budget_s``,
    ``verdict``, ``training``), with ``ingest.min_images`` and ``registry.new_class_min_ap50``;
    None when it was promoted."""
    if info.get("promoted", True):
        return None
    label = str(info.get("label", "the new object"))
    table = info.get("table") or []
    weak = any(r["status"] == "new" and r["candidate_ap50"] < new_class_min_ap50 for r in table)
    ingest = info.get("ingest") or {}
    labelled, captured = ingest.get("labelled"), _captured(ingest)
    if weak and labelled is not None and labelled < 2 * min_images:
        return (f"new views too few: {labelled} of {captured} accepted: capture again with the "
                f"whole {label} in view on the plain work area")
    training = info.get("training") or {}
    slowdown, steps = training.get("slowdown") or 1.0, training.get("steps")
    if slowdown >= BUSY_SLOWDOWN:
        return (f"this computer was busy: other programs made the training {slowdown:.1f}x slower"
                f"{f' ({steps} steps)' if steps is not None else ''}: retry when it is free")
    confused = _worst_confusion(info.get("confusions") or [], label)
    if confused is not None:
        return confused
    if _only_unknowns(str(info.get("gate", ""))):
        return ("it calls unknown objects by known names: add pictures of such objects with "
                "`objreg data import DIR --role unknown`, then retry")
    certainty = (info.get("verdict") or {}).get("certainty")
    if certainty is not None and certainty < UNSURE:
        worst = _worst_old(table)
        which = f" of {worst}" if worst else ""
        return (f"the gate is unsure ({certainty:.0%} of its resampled gates agree): more test "
                f"pictures{which} (`objreg data import ... --split test`) would settle it")
    budget = float(info.get("time_budget_s") or 45.0)
    return f"retry with --time-budget {15 * math.ceil(2 * budget / 15):.0f}"


def _captured(ingest: Mapping[str, Any]) -> int | str:
    accepted, quarantined = ingest.get("accepted"), ingest.get("quarantined")
    if accepted is None or quarantined is None:
        return "?"
    return int(accepted) + int(quarantined) - int(ingest.get("flagged", 0))


def _worst_confusion(confusions: Sequence[Mapping[str, Any]], label: str) -> str | None:
    for c in confusions:  # worst share first
        if c["share"] < CONFUSED_SHARE:
            return None
        if c["shown"] == label:
            return (f"looks like {c['called']} on {c['share']:.0%} of its views: capture the parts "
                    f"that differ")
        if c["called"] == label:
            return (f"{label} is seen on {c['share']:.0%} of the {c['shown']} pictures: capture the "
                    f"parts of {label} that differ from {c['shown']}")
    return None


def _only_unknowns(gate: str) -> bool:
    reasons = [r.strip() for r in gate.split(";") if r.strip()]
    return bool(reasons) and all(r.startswith("unknown objects") for r in reasons)


def _worst_old(table: Sequence[Mapping[str, Any]]) -> str | None:
    old = [r for r in table if r["status"] == "old" and r.get("drop") is not None
           and r["drop"] == r["drop"]]
    return max(old, key=lambda r: r["drop"])["class"] if old else None
