"""What the flows' results look like to people: the terminal table of a registration, the
markdown and table artifacts the Prefect UI shows, the one-line verdicts the flows log.

The flows compute (:mod:`flows.learn_object`, :mod:`flows.base_training`); this module only
renders their JSON-able results (:class:`LearnSummary`, :class:`BaseTrainingSummary`). No torch
here, and Prefect only inside the ``publish_*`` functions: ``objreg learn`` prints a warm
worker's result without importing either.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypedDict


class LearnSummary(TypedDict, total=False):
    """The learn-object flow's result, also written as ``.objreg/runs/learn-<session>/summary.json``
    (JSON: a warm worker's client and the crash recovery read it back)."""

    label: str  # the class as stored
    session: str  # the capture session's id (label + a hash of the folders)
    champion: dict[str, str]  # the version trained from: model, version, run_id
    data_version_before: str
    data_version: str  # the version with the new views
    resumed: bool  # the session was already in the data: its registration continued
    ingest: dict[str, Any]  # accepted, quarantined, labelled, flagged, quarantine list, sheet
    views: dict[str, int]  # train / held-out views
    run_id: str  # the MLflow run
    classes: list[str]
    training: dict[str, Any]  # train_candidate's summary: steps, seconds, images, checkpoint ...
    train_budget_s: float  # the seconds the budget gave the first pass of training
    repair_budget_s: float  # the seconds kept back from it for a second pass (ml.learn.repair)
    judge_estimate_s: float  # the judge stage's seconds the budget expected (kept for it)
    gate_images: int
    table: list[dict[str, Any]]  # per class: status, champion/candidate AP50, drop, boxes
    judge_feature_cache: dict[str, int] | None
    new_ap50: float | None  # the weakest new class's
    old_map50: float | None
    old_map50_before: float | None
    worst_old_drop: float | None
    gate: str  # the verdict in words
    promoted: bool
    certainty: float | None  # the share of the gate's resampled draws that agree with the verdict
    spread: dict[str, dict[str, float]] | None  # per class: quantiles of its drop / AP50 over them
    confusions: list[dict[str, Any]]  # gate images of one class another fired on (with a new class)
    passes: list[dict[str, Any]]  # each pass of training and judging: aim, steps, verdict, kept
    verdict: dict[str, Any]  # certainty, and the operator's one line of advice when held back
    registered: dict[str, str]  # model, version, alias
    registered_at_s: float  # seconds from the operator's ask
    time_budget_s: float  # the registration's budget for that
    detections_sheet: dict[str, Any]  # path, images
    # promoted: the next registration primed (ml.learn.prime.prime_next_registration):
    # replay_classes, body_maps_computed, seconds; None when held back or when priming failed
    primed_next: dict[str, Any] | None
    score_threshold: float
    open_set: dict[str, float]  # A-OSE, unknown FPs, WI on the gate images
    unknown_fp_s80: dict[str, int] | None  # champion, candidate, objects
    unknown_rejection: dict[str, Any] | None  # the fitted unknown-object rule, without its arrays
    export: dict[str, Any] | None  # the FPGA bundle, when exported
    trainer: dict[str, str]  # where stages 5-8 ran, when not here: name, flow_run, flow_run_id
    stages_s: dict[str, float]
    seconds: float


class BaseTrainingSummary(TypedDict):
    """The base-training flow's result."""

    data_version: str
    run_id: str
    classes: list[str]
    training: dict[str, Any]  # TrainResult.summary()
    evaluation: dict[str, Any]  # summary, per_class, confusion on the test split
    gate: str
    registered: dict[str, str]  # model, version, alias
    seconds: float
    labeler: dict[str, Any] | None  # the rebuilt learned labeler, when one was
    unknown_rejection: dict[str, Any] | None


def _open_set_text(summary: dict[str, Any]) -> str:
    """A-OSE and unknown false positives (ml.openset.metrics) in one line."""
    keys = (("a_ose", "A-OSE"), ("unknown_fp_s80", "unknown FPs at score >= 0.8"),
            ("wi_r80", "WI@0.8"), ("n_unknown_gt", "unknown objects"))
    return ", ".join(f"{name} {summary[k]:.3g}" for k, name in keys if k in summary) or "-"


def _unknown_text(info: dict[str, Any]) -> str:
    """The unknown-object gate's counts and the fitted rule, in one line."""
    fp, rule = info.get("unknown_fp_s80"), info.get("unknown_rejection")
    parts = [f"false positives at score >= 0.8 on {fp['objects']} unknown objects: champion "
             f"{fp['champion']}, candidate {fp['candidate']}" if fp else "no unknown-object images"]
    parts.append(f"rule {rule.get('kind', 'norm')} at {rule['threshold']:.3g} ({rule['fitted_on']})"
                 if rule else "no unknown-object rule")
    return "; ".join(parts)


def _mistaken_text(info: LearnSummary) -> str:
    """What the champion took the new object for, and which classes were replayed more for it."""
    training = info.get("training", {})
    mistaken = training.get("mistaken_for")
    if mistaken is None:
        return "not looked at (learn.confused_replay_repeats 1)"
    if not mistaken:
        return "no old class"
    repeats = {c: r for c, r in training.get("repeats", {}).items() if c in mistaken}
    seen = ", ".join(f"{c} on {share:.0%} of the views" for c, share in mistaken.items())
    more = ", ".join(f"{c} x{r}" for c, r in repeats.items())
    return f"{seen}; replayed more: {more or 'none'}"


def bound_text(row: dict[str, Any]) -> str:
    """What the gate's spread bounds in a table row: an old class's drop from below
    ("drop >= +0.021"), a new class's AP50 from above ("AP50 <= 0.930"); "" where not measured."""
    if row["status"] == "new":
        high = row.get("ci_high")
        return "" if high is None or high != high else f"AP50 <= {high:.3f}"
    low = row.get("ci_low")
    return "" if low is None or low != low else f"drop >= {low:+.3f}"


def number(value: float | None, spec: str) -> str:
    """``value`` formatted by ``spec``; "" for None or NaN (a class the champion did not know)."""
    return "" if value is None or value != value else format(value, spec)


def table_cell(text: str) -> str:
    """``text`` safe inside a markdown table cell, where a bare "|" ends the cell (and the
    renderer drops whatever follows it in that row)."""
    return text.replace("|", "\\|")


def summary_markdown(info: LearnSummary) -> str:
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in info["stages_s"].items())
    rows = "\n".join(
        f"| {r['class']} | {r['status']} | {number(r['champion_ap50'], '.3f')} | "
        f"{r['candidate_ap50']:.3f} | {number(r['drop'], '+.3f')} | {bound_text(r)} | {r['n_gt']} |"
        for r in info["table"])
    ingest = info.get("ingest", {})
    quarantined = "\n".join(f"- `{q.get('source', q)}`: {q.get('reason', '')}"
                            for q in ingest.get("quarantine", [])) or "- none"
    reg = info["registered"]
    t = info["training"]
    return f"""# learn {info['label']}

| | |
|---|---|
| session | `{info['session']}` |
| registered | `{reg['model']}` v{reg['version']} as **{reg['alias']}** after {info['registered_at_s']} s\
{_of_budget(info)} |
| gates | {table_cell(info['gate'])}{_certainty_text(info)} |
| passes | {table_cell(_passes_text(info))} |
| advice | {table_cell(_advice_text(info))} |
| data version | `{info['data_version_before'][:8]}` -> `{info['data_version'][:8]}` |
| views | {ingest.get('accepted', '-')} accepted, {ingest.get('quarantined', '-')} quarantined, \
{ingest.get('labelled', '-')} labelled ({info.get('views', {})}) |
| training | {t['steps']} steps, {t['seconds']} s of {info['train_budget_s']} s, {t['train_images']} images \
({t['new_images']} new, repeats {t['repeats']}){_busy_text(t)} |
| stages | {stages} |
| open set (gate images) | {table_cell(_open_set_text(info.get('open_set', {})))} |
| unknown objects | {table_cell(_unknown_text(info))} |
| the champion took it for | {table_cell(_mistaken_text(info))} |

| class | status | champion AP50 | candidate AP50 | drop | beyond the gate's noise | boxes |
|---|---|---|---|---|---|---|
{rows}

Quarantined:
{quarantined}
"""


def _busy_text(training: dict[str, Any]) -> str:
    """'; the machine was busy: 2.1x slower, 19.9 s kept for the judge', or nothing on a quiet one."""
    slowdown = training.get("slowdown") or 1.0
    if slowdown <= 1.0:
        return ""
    kept = training.get("busy_reserve_s") or 0.0
    return f"; the machine was busy: {slowdown:.1f}x slower, {kept:.1f} s kept for the judge"


def _certainty_text(info: LearnSummary) -> str:
    """' (sure: 93 % of the resampled gates agree)', or nothing where not measured."""
    certainty = (info.get("verdict") or {}).get("certainty")
    return "" if certainty is None else f" (sure: {certainty:.0%} of the resampled gates agree)"


def _passes_text(info: LearnSummary) -> str:
    """Each pass in a few words: its aim, steps, verdict, and which one was registered."""
    passes = info.get("passes") or []
    if not passes:
        return "-"
    parts = []
    for p in passes:
        what = "promoted" if p["promoted"] else f"held back ({p['gate']})"
        aim = f" aimed at {p['aim']}" if p.get("aim") else ""
        kept = ", registered" if p.get("kept", True) and len(passes) > 1 else ""
        more = f"; {p['repair']}" if p.get("repair") else ""
        parts.append(f"{p['pass']}{aim}: {p['steps']} steps, {what}{kept}{more}")
    return " / ".join(parts)


def _advice_text(info: LearnSummary) -> str:
    advice = (info.get("verdict") or {}).get("advice")
    if not advice:
        return "-"
    return f"{advice} (or put it into service knowingly: {promote_hint(info)})"


def promote_hint(info: LearnSummary) -> str:
    return f'objreg promote {info["registered"]["version"]} --reason "..."'


def _of_budget(info: LearnSummary) -> str:
    """' of a 45 s budget', or nothing for a summary written before the budget was recorded."""
    budget = info.get("time_budget_s")
    return f" of a {budget:g} s budget" if budget else ""


def result_table(info: LearnSummary):
    """A rich table of the registration for the terminal: classes, stage times, the verdict."""
    from rich.console import Group
    from rich.table import Table

    table = Table(title=f"learn {info['label']}: champion vs candidate on {info['gate_images']} "
                        "gate images")
    for col in ("class", "status", "champion AP50", "candidate AP50", "drop", "beyond noise", "boxes"):
        table.add_column(col, justify="left" if col in ("class", "status") else "right")
    for r in info["table"]:
        table.add_row(r["class"], r["status"], number(r["champion_ap50"], ".3f"),
                      f"{r['candidate_ap50']:.3f}", number(r["drop"], "+.3f"), bound_text(r),
                      str(r["n_gt"]))
    stages = Table(title="stage times (s)")
    for name in info["stages_s"]:
        stages.add_column(name, justify="right")
    stages.add_row(*(f"{v:.1f}" for v in info["stages_s"].values()))
    reg = info["registered"]
    verdict = (f"{reg['model']} v{reg['version']} is [bold]{reg['alias']}[/bold], registered "
               f"{info['registered_at_s']} s after the start{_of_budget(info)} ({info['gate']})"
               f"{_certainty_text(info)}\n"
               f"passes: {_passes_text(info)}\n"
               f"open set on the gate images: {_open_set_text(info.get('open_set', {}))}\n"
               f"unknown objects: {_unknown_text(info)}\n"
               f"the champion took {info['label']} for: {_mistaken_text(info)}")
    advice = (info.get("verdict") or {}).get("advice")
    if advice:
        verdict += (f"\n[bold]what to do:[/bold] {advice}\n"
                    f"[dim]to put it into service anyway: {promote_hint(info)}[/dim]")
    return Group(table, stages, verdict)


def base_training_markdown(info: BaseTrainingSummary) -> str:
    """The base-training artifact: data, training, test mAP, registration, per-class table."""
    per_class = info["evaluation"]["per_class"]
    rows = "\n".join(
        f"| {r['class']} | {r['ap50']:.3f} | {r['ap50_95']:.3f} | {r['precision']:.3f} | "
        f"{r['recall']:.3f} | {r['n_gt']} |" for r in per_class
    )
    s = info["evaluation"]["summary"]
    t = info["training"]
    return f"""# Base training

| | |
|---|---|
| data version | `{info['data_version']}` |
| classes | {', '.join(info['classes'])} |
| training | {t['steps']} steps, {t['epochs']} epochs, {t['seconds']} s ({t['stop_reason']}) |
| test mAP50 / mAP50:95 | {s['map50']:.3f} / {s['map50_95']:.3f} |
| registered | `{info['registered']['model']}` v{info['registered']['version']} \
as **{info['registered']['alias']}** |
| gates | {table_cell(info['gate'])} |
| MLflow run | `{info['run_id']}` |

| class | AP50 | AP50:95 | precision | recall | boxes |
|---|---|---|---|---|---|
{rows}
"""


def base_training_line(info: BaseTrainingSummary) -> str:
    reg = info["registered"]
    return (f"{reg['model']} v{reg['version']} -> {reg['alias']} (test mAP50 "
            f"{info['evaluation']['summary']['map50']:.3f}; {info['gate']})")


def learn_line(info: LearnSummary) -> str:
    reg = info["registered"]
    advice = (info.get("verdict") or {}).get("advice")
    return (f"{reg['model']} v{reg['version']} -> {reg['alias']} in {info['registered_at_s']} s "
            f"(new AP50 {number(info['new_ap50'], '.3f')}, old mAP50 "
            f"{number(info['old_map50'], '.3f')}; {info['gate']}{_certainty_text(info)})"
            + (f"; what to do: {advice}" if advice else ""))


def publish_base_training(info: BaseTrainingSummary) -> None:
    """The base-training run's Prefect artifact."""
    from prefect.artifacts import create_markdown_artifact

    create_markdown_artifact(key="base-training", markdown=base_training_markdown(info),
                             description="Base training summary")


def publish_learning(info: LearnSummary, detections: bool = True) -> None:
    """The registration's Prefect artifacts: the forgetting table, a markdown summary and, with
    ``detections``, the candidate's detections sheet (a trainer publishes its own: the sheet is
    on its disk)."""
    from prefect.artifacts import create_markdown_artifact, create_table_artifact

    create_table_artifact(key="learn-forgetting", table=info["table"],
                          description=f"learn {info['label']}: new and old classes, champion vs candidate")
    create_markdown_artifact(key="learn-object", markdown=summary_markdown(info),
                             description=f"learn {info['label']}")
    if detections:
        publish_detections(info)


def publish_detections(info: LearnSummary) -> None:
    """The registration's detections-sheet artifact (the picture inline)."""
    from prefect.artifacts import create_markdown_artifact

    from tasks.artifacts import detections_markdown

    title = f"learn {info['label']}: the candidate on its held-out views and on gate images"
    sheet = info["detections_sheet"]
    create_markdown_artifact(detections_markdown(Path(sheet["path"]), title, sheet["images"],
                                                 info["score_threshold"]),
                             key="learn-detections", description=title)
