"""``python -m benchmarks.ui_check [--workspace .objreg/demo] [--out docs/ui]``: both UIs as
their users see them, in headless Chromium, over a trained workspace.

Needs Debian's Chromium (``apt-get install chromium``) and Playwright's Python driver
(``pip install -e '.[ui]'``); Playwright's own browser download is never used. The workspace
must hold a completed registration: ``make demo`` makes one in ``.objreg/demo/``.

It starts, on loopback: a Prefect server over the workspace's own Prefect database,
``objreg serve`` (which registers the learn-object form) and the MLflow UI over the workspace's
tracking store. Then it opens, as the operator and the engineer would:

1. the learn-object deployment's run form: the label and captures fields, no workspace field;
2. the last completed learn run: its page (stage log), the contact sheet of the automatic boxes,
   the detections sheet, and the summary with the verdict and every stage's time, each rendered;
3. MLflow's compare view of the last registrations' runs: a gate metric as a column;
4. the model's page in the MLflow registry (the champion alias) and its newest version's page
   (the one-line description).

Each page's screenshot goes to ``--out/<page>.jpg``. An element that is missing fails the check
with one line naming it (exit 1). Results: ``benchmarks/results/ui_check.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, write_result
from benchmarks.services import (
    OBJREG,
    child,
    mlflow_ui,
    prefect_api,
    prefect_server,
    wait_for_deployment,
)

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
# Without the background-networking flags Chromium keeps calling Google's hosts, which this
# closed network refuses; as root it needs --no-sandbox.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
LEARN_DEPLOYMENT = "learn-object/learn-object"
VIEWPORT = {"width": 1400, "height": 900}


class CheckFailed(RuntimeError):
    """What the check could not find or start, in one line."""


@dataclass
class Expect:
    """An element a page must show: ``selector`` in Playwright's syntax; ``image``: it must also
    be a decoded picture; ``absent``: it must not be there."""

    what: str
    selector: str
    image: bool = False
    absent: bool = False


@dataclass
class PageCheck:
    name: str
    url: str
    expects: list[Expect] = field(default_factory=list)


# ---------------------------------------------------------------------------- the workspace's facts
def last_learn_run(api: str) -> dict[str, Any]:
    """The newest completed learn-object flow run, with its artifacts by key."""
    runs = prefect_api(api, "/flow_runs/filter", {
        "flows": {"name": {"any_": ["learn-object"]}},
        "flow_runs": {"state": {"type": {"any_": ["COMPLETED"]}}},
        "sort": "END_TIME_DESC", "limit": 1})
    if not runs:
        raise CheckFailed("the workspace has no completed learn-object run: run `make demo` first")
    of_run = {"artifacts": {"flow_run_id": {"any_": [runs[0]["id"]]}}}
    artifacts = prefect_api(api, "/artifacts/filter", of_run)
    return {**runs[0], "artifacts": {a["key"]: a for a in artifacts if a.get("key")}}


def registry_facts(tracking_uri: str, model: str, last: int = 3) -> dict[str, Any]:
    """The model's newest ``last`` versions: their run ids and experiments, the newest one's
    description, and a gate metric every learn run logs."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)
    versions = sorted(client.search_model_versions(f"name = '{model}'"), key=lambda v: int(v.version))
    if not versions:
        raise CheckFailed(f"no version of {model} is registered: run `make demo` first")
    shown = versions[-last:]
    pairs = [(v, client.get_run(v.run_id)) for v in shown if v.run_id]
    runs = [r for _, r in pairs]
    learn = [r for v, r in pairs if (v.tags or {}).get("kind") == "learn"]
    metric = next((k for k in sorted((learn or runs)[-1].data.metrics) if k.startswith("gate/")), None)
    if metric is None:
        raise CheckFailed("the last registrations' runs log no gate/ metric")
    return {"runs": [r.info.run_id for r in runs],
            "experiments": sorted({r.info.experiment_id for r in runs}),
            "description": shown[-1].description or "", "version": shown[-1].version, "metric": metric,
            "champion": client.get_registered_model(model).aliases.get("champion")}


# ---------------------------------------------------------------------------- the pages
def page_checks(prefect_ui: str, mlflow: str, deployment_id: str, run: dict[str, Any],
                facts: dict[str, Any], model: str) -> list[PageCheck]:
    """What each window must show, from the facts of this workspace."""
    def artifact(key: str) -> str:
        if key not in run["artifacts"]:
            raise CheckFailed(f"the learn run {run['name']} has no '{key}' artifact")
        return f"{prefect_ui}/artifacts/artifact/{run['artifacts'][key]['id']}"

    compare = urllib.parse.urlencode({"runs": json.dumps(facts["runs"]),
                                      "experiments": json.dumps(facts["experiments"])})
    described = facts["description"][:40]
    checks = [
        PageCheck("prefect-learn-form", f"{prefect_ui}/deployments/deployment/{deployment_id}/run", [
            Expect("the form's label field", "text=/^label$/i"),
            Expect("the form's captures field", "text=/^captures$/i"),
            Expect("no workspace field", "text=/^workspace$/i", absent=True)]),
        PageCheck("prefect-learn-run", f"{prefect_ui}/runs/flow-run/{run['id']}", [
            Expect("the run's name", f"text={run['name']}"),
            Expect("the stage log", "text=/check done in/")]),
        PageCheck("prefect-contact-sheet", artifact("learn-labels"), [
            Expect("the contact-sheet image", "img[src^='data:image']", image=True)]),
        PageCheck("prefect-detections", artifact("learn-detections"), [
            Expect("the detections image", "img[src^='data:image']", image=True)]),
        PageCheck("prefect-verdict", artifact("learn-object"), [
            Expect("the verdict", "text=/champion|challenger/"),
            Expect("the stage times", "text=/judge [0-9.]+ s/")]),
        PageCheck("mlflow-compare", f"{mlflow}/#/compare-runs?{compare}", [
            Expect(f"the metric column {facts['metric']}", f"text={facts['metric']}")]),
        PageCheck("mlflow-model-versions", f"{mlflow}/#/models/{model}", [
            Expect("the champion alias", "text=/champion/"),
            Expect("a description column", "text=Description")]),
        PageCheck("mlflow-model-version", f"{mlflow}/#/models/{model}/versions/{facts['version']}", [
            Expect("the newest version's description", f"text={described}")]),
    ]
    return checks


def run_page(browser, check: PageCheck, out: Path, timeout_ms: float) -> dict[str, Any]:
    """Open ``check.url`` in a fresh page, wait for every expected element, screenshot it."""
    started = time.perf_counter()
    page = browser.new_page(viewport=VIEWPORT)
    found, missing = [], []
    shot = out / f"{check.name}.jpg"
    try:
        page.goto(check.url, wait_until="load", timeout=timeout_ms)
        _dismiss_overlays(page)
        for expect in check.expects:
            (found if _shows(page, expect, timeout_ms) else missing).append(expect.what)
        if found and not check.expects[0].absent:  # the screenshot shows what was checked
            page.locator(check.expects[0].selector).first.scroll_into_view_if_needed(timeout=5000)
        page.wait_for_timeout(500)  # let late images and charts paint before the screenshot
        page.screenshot(path=str(shot), full_page=True, type="jpeg", quality=85)
    except Exception as error:  # noqa: BLE001 - Playwright's errors: the page did not load
        missing.append(f"the page ({type(error).__name__})")
    finally:
        page.close()
    return {"page": check.name, "url": check.url, "found": found, "missing": missing,
            "seconds": round(time.perf_counter() - started, 1), "screenshot": _shown_path(shot)}


# Asides that cover the page on a first visit: Prefect's community sign-up and its V1-UI
# banner, MLflow's assistant panel. Clicked away when they show.
OVERLAY_BUTTONS = ("button:has-text('Skip')", "button:has-text('Dismiss')",
                   "[aria-label='Close assistant'], [aria-label='Close']")


def _dismiss_overlays(page) -> None:
    page.wait_for_timeout(1500)
    for selector in OVERLAY_BUTTONS:
        button = page.locator(selector).first
        with contextlib.suppress(Exception):  # not there: nothing to dismiss
            if button.is_visible():
                button.click(timeout=2000)


def _shows(page, expect: Expect, timeout_ms: float) -> bool:
    if expect.absent:
        page.wait_for_timeout(1000)  # the form is built after load: give it the time to appear
        return page.locator(expect.selector).count() == 0
    locator = page.locator(expect.selector).first
    try:
        locator.wait_for(state="visible", timeout=timeout_ms)
    except Exception:  # noqa: BLE001 - Playwright's TimeoutError: not there
        return False
    if expect.image:
        return bool(locator.evaluate("el => el.complete && el.naturalWidth > 0"))
    return True


def _shown_path(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


# ---------------------------------------------------------------------------- main
def _browser_ready() -> None:
    if not Path(CHROMIUM).exists():
        raise CheckFailed(f"no Chromium at {CHROMIUM}: apt-get install chromium")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as error:
        raise CheckFailed("Playwright is not installed: pip install -e '.[ui]'") from error


def check_uis(ws_path: Path, out: Path, timeout_s: float) -> dict[str, Any]:
    """Start the services over ``ws_path``, check every page, screenshots into ``out``."""
    from playwright.sync_api import sync_playwright

    from flows.app.runtime import environment
    from ml.workspace import WorkspaceError, find_workspace

    try:
        ws = find_workspace(ws_path)
    except WorkspaceError as error:
        raise CheckFailed(str(error)) from error
    params = ws.load_params()
    env = {**os.environ, **environment(ws, params), "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false"}
    model = params.detector_model
    uri = ws.mlflow_tracking_uri(params)
    facts = registry_facts(uri, model)
    out.mkdir(parents=True, exist_ok=True)
    logs = RESULTS / "cache" / "ui_check"
    logs.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    print("starting a Prefect server, objreg serve and the MLflow UI on loopback ...", flush=True)
    with prefect_server(env, logs / "prefect.log") as api, \
            child([OBJREG, "serve", "-w", str(ws.root)], {**env, "PREFECT_API_URL": api},
                  logs / "serve.log"), \
            mlflow_ui(uri, env, logs / "mlflow.log") as mlflow:
        deployment_id = wait_for_deployment(api, LEARN_DEPLOYMENT, ws.root)
        run = last_learn_run(api)
        checks = page_checks(api.removesuffix("/api"), mlflow, deployment_id, run, facts, model)
        services_s = time.perf_counter() - started
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                pages = []
                for i, check in enumerate(checks, 1):
                    print(f"[{i}/{len(checks)}] {check.name}", flush=True)
                    pages.append(run_page(browser, check, out, timeout_s * 1000))
            finally:
                browser.close()
    return {"workspace": str(ws.root), "learn_run": run["name"], "champion": facts["champion"],
            "services_s": round(services_s, 1), "pages": pages,
            "passed": all(not p["missing"] for p in pages)}


def _table(result: dict[str, Any]) -> str:
    lines = ["| page | shows | missing | s | screenshot |", "|---|---|---|---|---|"]
    for p in result["pages"]:
        lines.append(f"| {p['page']} | {', '.join(p['found']) or '-'} | {', '.join(p['missing']) or '-'} "
                     f"| {p['seconds']} | {p['screenshot']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workspace", type=Path, default=REPO / ".objreg" / "demo",
                        help="a workspace with a completed registration (default: make demo's)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "ui", help="screenshot folder")
    parser.add_argument("--timeout", type=float, default=45.0, help="seconds to wait for each element")
    args = parser.parse_args(argv)
    try:
        _browser_ready()
        result = check_uis(args.workspace.resolve(), args.out.resolve(), args.timeout)
    except (CheckFailed, RuntimeError) as error:  # RuntimeError: a service did not come up
        print(f"ui_check: {error}", file=sys.stderr)
        raise SystemExit(1) from None
    print(_table(result))
    write_result(RESULTS / "ui_check.json", result)
    if not result["passed"]:
        missing = [f"{p['page']}: {m}" for p in result["pages"] for m in p["missing"]]
        print(f"ui_check: missing {'; '.join(missing)}", file=sys.stderr)
        raise SystemExit(1)
    return result


if __name__ == "__main__":
    main()
