"""The gates that decide whether ``champion`` moves, and the one line a version carries.

- A base model: :func:`base_gate` (test mAP50 at least ``registry.base_min_map50``).
- A registration: :func:`learn_gate` on the :func:`forgetting_table` of candidate against
  champion on the same gate images (:mod:`ml.learn.gate_selection`): every new class at
  ``new_class_min_ap50``, no old class dropping more than ``max_old_class_drop``, and no more
  unknown false positives than ``max_unknown_fp_increase`` allows. Where the table carries a
  figure's bounds (``ci_low`` / ``ci_high``: one-sided, at ``registry.gate_confidence``, from
  the paired bootstrap of :mod:`ml.learn.judge`), a bar fails only when its bound does: the
  drop is larger than allowed, or the new class weaker than asked, *with that confidence*.

A new class and an old one taken for each other at the operating score on more than
``max_confused_share`` of the gate images showing one of them (with that confidence) fail too.

Pure pandas, numpy and scipy: the CLI and the registry import it without torch.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ml.config import RegistryParams, unknown_fp_allowance

TABLE_COLUMNS = ("class", "status", "champion_ap50", "candidate_ap50", "drop", "n_gt")


@dataclass(frozen=True)
class GateResult:
    """Whether a candidate may become champion, and why (one reason per failed gate).
    ``certainty``: the share of the bootstrap's draws of the gate that agree with the verdict
    (None: not measured)."""

    passed: bool
    reasons: tuple[str, ...]
    certainty: float | None = None

    def describe(self) -> str:
        return "all gates passed" if self.passed else "; ".join(self.reasons)


def base_description(summary: dict[str, float], gate: GateResult, data_version: str) -> str:
    """The one line a base version (and its run) carries in MLflow."""
    verdict = "promoted" if gate.passed else f"held back: {gate.describe()}"
    return (f"base training: test mAP50 {float(summary.get('map50', 0.0)):.3f}; {verdict}; "
            f"data {data_version[:8]}")


def base_gate(summary: dict[str, float], gates: RegistryParams) -> GateResult:
    """A base model must reach ``base_min_map50`` mAP50 on the base test split."""
    map50 = float(summary.get("map50", 0.0))
    if map50 >= gates.base_min_map50:
        return GateResult(True, ())
    return GateResult(False, (f"test mAP50 {map50:.3f} < gate {gates.base_min_map50:.3f}",))


def forgetting_table(
    candidate: Mapping[str, float],
    champion: Mapping[str, float],
    new_classes: Iterable[str],
    n_gt: Mapping[str, int] | None = None,
) -> pd.DataFrame:
    """One row per candidate class: status (new/old), champion and candidate AP50, the drop
    (champion - candidate, old classes only) and the ground-truth box count."""
    new = set(new_classes)
    rows = []
    for name, ap in candidate.items():
        before = None if name in new else champion.get(name)
        rows.append({
            "class": name, "status": "new" if name in new else "old",
            "champion_ap50": before, "candidate_ap50": float(ap),
            "drop": None if before is None else round(float(before) - float(ap), 4),
            "n_gt": int((n_gt or {}).get(name, 0)),
        })
    return pd.DataFrame(rows, columns=list(TABLE_COLUMNS))


def learn_description(table: pd.DataFrame, gate: GateResult, data_version: str) -> str:
    """The one line a registration's version (and its run) carries in MLflow: the classes
    added, the verdict, their AP50, the worst old drop and the data version, e.g. ``added
    tomato: held back (old class cow ...); tomato AP50 0.97; worst old drop cow -12.5 points;
    data 3f2a9c01``."""
    new = table[table["status"] == "new"]
    old = table[(table["status"] == "old") & table["drop"].notna()]
    verdict = "promoted" if gate.passed else f"held back ({gate.describe()})"
    if gate.certainty is not None:
        verdict += f", sure: {gate.certainty:.0%}"
    aps = ", ".join(f"{r['class']} AP50 {r['candidate_ap50']:.2f}" for _, r in new.iterrows())
    worst = (f"worst old drop {old.loc[old['drop'].idxmax(), 'class']} "
             f"{-100 * old['drop'].max():+.1f} points" if len(old) else "no old class")
    added = ", ".join(new["class"]) or "no class"
    return f"added {added}: {verdict}; {aps or 'no new class'}; {worst}; data {data_version[:8]}"


def learn_gate(table: pd.DataFrame, gates: RegistryParams,
               unknown_fp: tuple[int, int, int] | None = None,
               pass_share: float | None = None,
               confusions: Sequence[Mapping[str, Any]] = ()) -> GateResult:
    """Every new class reaches ``new_class_min_ap50``; no old class drops more than
    ``max_old_class_drop`` AP50 (with ``ci_low`` / ``ci_high`` in the table: beyond that bound,
    with ``gate_confidence``); with ``unknown_fp`` = (champion's, candidate's unknown false
    positives at score >= 0.8, unknown objects judged), the candidate makes at most
    ``max_unknown_fp_increase`` more; a new class and an old one are taken for each other at
    the operating score on at most ``max_confused_share`` of the gate images showing one of them
    (``confusions``: :func:`ml.learn.judge.confused_pairs`; the share's lower bound with
    ``gate_confidence``, a Wilson interval, decides). AP50 alone misses that: a new class that
    fires on every cup below the scores of its own views keeps its AP50 and the cup's, yet calls
    cups by its name in service. ``pass_share``: the share of the gate's draws in which every
    AP50 bar is met (the verdict's certainty is it, or one minus it); a candidate that meets
    every bar in fewer than ``min_pass_share`` of them is held back too. One reason per failed
    gate."""
    reasons = []
    confused_sure = [_confused_reason(c, gates) for c in confusions]
    confused_sure = [r for r in confused_sure if r is not None]
    reasons += [text for text, _ in confused_sure]
    if unknown_fp is not None:
        before, after, n_objects = unknown_fp
        allowed = unknown_fp_allowance(gates.max_unknown_fp_increase, n_objects)
        if after - before > allowed:
            reasons.append(f"unknown objects: {after} false positives at score >= 0.8 on "
                           f"{n_objects} (champion {before}; allowed +{allowed:g})")
    sure = f" with {gates.gate_confidence:.0%} confidence"
    for row in table.to_dict("records"):
        name, ap, drop = row["class"], row["candidate_ap50"], row["drop"]
        if row["status"] == "new":
            high = _bound(row, "ci_high", ap)
            if high < gates.new_class_min_ap50:
                within = f", at most {high:.3f}{sure}" if high != ap else ""
                reasons.append(f"new class {name}: AP50 {ap:.3f}{within} < gate "
                               f"{gates.new_class_min_ap50:.3f}")
        elif row["status"] == "old" and drop is not None and not pd.isna(drop):
            low = _bound(row, "ci_low", drop)
            if low > gates.max_old_class_drop:
                within = f", at least {low:.3f}{sure}" if low != drop else ""
                reasons.append(f"old class {name}: AP50 fell {drop:.3f} ({row['champion_ap50']:.3f} -> "
                               f"{ap:.3f}{within}) > allowed {gates.max_old_class_drop:.3f}")
    if not reasons and pass_share is not None and pass_share < gates.min_pass_share:
        reasons.append(f"every bar met, but only in {pass_share:.0%} of the resampled gates "
                       f"(at least {gates.min_pass_share:.0%} needed)")
    passed = not reasons
    certainty = None if pass_share is None else round(pass_share if passed else 1.0 - pass_share, 3)
    if confused_sure and certainty is not None:
        certainty = max(certainty, *(sure for _, sure in confused_sure))
    return GateResult(passed, tuple(reasons), certainty)


def _confused_reason(row: Mapping[str, Any], gates: RegistryParams) -> tuple[str, float] | None:
    """``(reason, how sure)`` when ``row`` (shown, called, images, count) is a confusion beyond
    ``max_confused_share`` with ``gate_confidence``; how sure: the chance of fewer such images,
    were the true share at the bar."""
    from scipy.stats import binom, binomtest  # 0.3 s to import: only where a pair is confused

    images = int(row["images"])
    count = int(row["count"]) if "count" in row else round(float(row["share"]) * images)
    if not images or count / images <= gates.max_confused_share:
        return None
    low = binomtest(count, images).proportion_ci(2 * gates.gate_confidence - 1, method="wilson").low
    if low <= gates.max_confused_share:
        return None
    sure = float(binom.cdf(count - 1, images, gates.max_confused_share))
    return (f"{row['called']} fires on {count} of {images} {row['shown']} gate images "
            f"({count / images:.0%}, at least {low:.0%} with {gates.gate_confidence:.0%} confidence) > "
            f"allowed {gates.max_confused_share:.0%}", round(sure, 3))


def _bound(row: dict, key: str, point: float) -> float:
    """The row's bound ``key``, or the point figure where the table has none."""
    value = row.get(key)
    return point if value is None or pd.isna(value) else float(value)


def meets_bars(table: pd.DataFrame, draws: dict[str, np.ndarray], gates: RegistryParams) -> np.ndarray:
    """Per draw of the gate (``draws``: class -> its figure in each draw, an old class's drop or
    a new class's AP50), whether every class meets its bar; a class not measured in a draw
    (NaN) does not fail it."""
    ok = None
    for row in table.to_dict("records"):
        values = draws.get(row["class"])
        if values is None:
            continue
        if row["status"] == "new":
            met = ~(values < gates.new_class_min_ap50)
        else:
            met = ~(values > gates.max_old_class_drop)
        ok = met if ok is None else ok & met
    return np.ones(1, bool) if ok is None else ok
