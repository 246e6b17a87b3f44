"""The learn-object deployment's form, as the Prefect server stores it and accepts runs from it."""

from __future__ import annotations

from prefect.client.orchestration import get_client

from flows.deployments import FORM_HIDDEN, LEARN_OBJECT, build_deployments
from ml.workspace import Workspace


def _learn_deployment(workspace):
    ws = Workspace(workspace)
    params = ws.load_params()
    return ws, params, next(d for d in build_deployments(ws, params) if d.name == LEARN_OBJECT)


def test_the_form_asks_only_what_an_operator_knows_with_real_defaults(workspace):
    ws, params, deployment = _learn_deployment(workspace)
    deployment_id = deployment.apply()
    with get_client(sync_client=True) as client:
        stored = client.read_deployment(deployment_id)
    form = stored.parameter_openapi_schema
    assert not set(FORM_HIDDEN) & set(form["properties"])  # no workspace path to type
    assert form["required"] == ["label", "captures"]
    fields = form["properties"]
    assert fields["captures_back"] == {**fields["captures_back"], "type": "string", "default": ""}
    assert fields["time_budget_s"]["default"] == params.learn.time_budget_s
    assert fields["replay"]["enum"] == ["all", "memory", "none"]
    assert fields["replay"]["default"] == params.learn.replay
    assert not any("anyOf" in f for f in fields.values())  # no "None" type selector anywhere
    assert stored.parameters == {"workspace": str(ws.root)}  # the workspace comes from here


def test_a_run_from_the_form_gets_the_deployments_workspace(workspace):
    ws, _, deployment = _learn_deployment(workspace)
    deployment_id = deployment.apply()
    with get_client(sync_client=True) as client:
        run = client.create_flow_run_from_deployment(
            deployment_id, parameters={"label": "kiwi", "captures": "/cell/captures/kiwi"})
        client.delete_flow_run(run.id)  # nothing serves it here; the parameters are the point
    assert run.parameters["workspace"] == str(ws.root)
    assert run.parameters["label"] == "kiwi"
