"""What a registration's summary (the learn flow's JSON-able result) looks like to people: the
terminal table, the Prefect markdown artifact. No torch and no Prefect here: ``objreg learn``
prints a warm worker's result without importing either."""

from __future__ import annotations

from typing import Any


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
    parts.append(f"||F|| rule {rule['threshold']:.3g} ({rule['fitted_on']})" if rule else "no ||F|| rule")
    return "; ".join(parts)


def number(value: float | None, spec: str) -> str:
    """``value`` formatted by ``spec``; "" for None or NaN (a class the champion did not know)."""
    return "" if value is None or value != value else format(value, spec)


def summary_markdown(info: dict[str, Any]) -> str:
    stages = " | ".join(f"{k} {v:.1f} s" for k, v in info["stages_s"].items())
    rows = "\n".join(
        f"| {r['class']} | {r['status']} | {number(r['champion_ap50'], '.3f')} | "
        f"{r['candidate_ap50']:.3f} | {number(r['drop'], '+.3f')} | {r['n_gt']} |" for r in info["table"])
    ingest = info.get("ingest", {})
    quarantined = "\n".join(f"- `{q.get('source', q)}`: {q.get('reason', '')}"
                            for q in ingest.get("quarantine", [])) or "- none"
    reg = info["registered"]
    t = info["training"]
    return f"""# learn {info['label']}

| | |
|---|---|
| session | `{info['session']}` |
| registered | `{reg['model']}` v{reg['version']} as **{reg['alias']}** after {info['registered_at_s']} s |
| gates | {info['gate']} |
| data version | `{info['data_version_before'][:8]}` -> `{info['data_version'][:8]}` |
| views | {ingest.get('accepted', '-')} accepted, {ingest.get('quarantined', '-')} quarantined, \
{ingest.get('labelled', '-')} labelled ({info.get('views', {})}) |
| training | {t['steps']} steps, {t['seconds']} s of {info['train_budget_s']} s, {t['train_images']} images \
({t['new_images']} new, repeats {t['repeats']}) |
| stages | {stages} |
| open set (gate images) | {_open_set_text(info.get('open_set', {}))} |
| unknown objects | {_unknown_text(info)} |

| class | status | champion AP50 | candidate AP50 | drop | boxes |
|---|---|---|---|---|---|
{rows}

Quarantined:
{quarantined}
"""


def result_table(info: dict[str, Any]):
    """A rich table of the registration for the terminal: classes, stage times, the verdict."""
    from rich.console import Group
    from rich.table import Table

    table = Table(title=f"learn {info['label']}: champion vs candidate on {info['gate_images']} "
                        "gate images")
    for col in ("class", "status", "champion AP50", "candidate AP50", "drop", "boxes"):
        table.add_column(col, justify="left" if col in ("class", "status") else "right")
    for r in info["table"]:
        table.add_row(r["class"], r["status"], number(r["champion_ap50"], ".3f"),
                      f"{r['candidate_ap50']:.3f}", number(r["drop"], "+.3f"), str(r["n_gt"]))
    stages = Table(title="stage times (s)")
    for name in info["stages_s"]:
        stages.add_column(name, justify="right")
    stages.add_row(*(f"{v:.1f}" for v in info["stages_s"].values()))
    reg = info["registered"]
    verdict = (f"{reg['model']} v{reg['version']} is [bold]{reg['alias']}[/bold], registered "
               f"{info['registered_at_s']} s after the start ({info['gate']})\n"
               f"open set on the gate images: {_open_set_text(info.get('open_set', {}))}\n"
               f"unknown objects: {_unknown_text(info)}")
    return Group(table, stages, verdict)
