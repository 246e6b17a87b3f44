"""The learn-object deployment's form, as the Prefect server stores it and accepts runs from it."""

from __future__ import annotations

import pytest
from prefect.client.orchestration import get_client

from flows.app.deployments import FORM_HIDDEN, LEARN_OBJECT, build_deployments
from ml.workspace import Workspace


@pytest.fixture
def learn_deployment(workspace):
    """The learn-object deployment of ``workspace``, applied to the test server, then deleted:
    a served test run elsewhere must find its own workspace's deployment, not this one."""
    ws = Workspace(workspace)
    params = ws.load_params()
    deployment = next(d for d in build_deployments(ws, params) if d.name == LEARN_OBJECT)
    deployment_id = deployment.apply()
    yield ws, params, deployment_id
    with get_client(sync_client=True) as client:
        client.delete_deployment(deployment_id)


def test_the_form_asks_only_what_an_operator_knows_with_real_defaults(learn_deployment):
    ws, params, deployment_id = learn_deployment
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


def test_a_run_from_the_form_gets_the_deployments_workspace(learn_deployment):
    ws, _, deployment_id = learn_deployment
    with get_client(sync_client=True) as client:
        run = client.create_flow_run_from_deployment(
            deployment_id, parameters={"label": "kiwi", "captures": "/cell/captures/kiwi"})
        client.delete_flow_run(run.id)  # nothing serves it here; the parameters are the point
    assert run.parameters["workspace"] == str(ws.root)
    assert run.parameters["label"] == "kiwi"
