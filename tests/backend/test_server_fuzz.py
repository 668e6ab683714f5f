"""Bounded fuzzing of the HTTP API from its own OpenAPI document (schemathesis), in-process on a
tiny random full bundle (t2m and m2t): whatever the schema allows (and what it does not), no 5xx answer."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode

from backend.library import create_library
from backend.server import ServiceState, service_app
from tests.backend.bundle_helpers import make_tiny_full_bundle

TOKEN = "fuzz-token"


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("fuzz")
    state = ServiceState(str(make_tiny_full_bundle(root, with_m2t=True)), str(root / "libraries"), batching=False)
    state.load()
    assert state.status == "ready", state.error
    create_library(root / "libraries" / "clips", state.engine, [])
    return schemathesis.openapi.from_asgi("/v1/openapi.json", service_app(state, TOKEN),
                                          headers={"Authorization": f"Bearer {TOKEN}"})


OPERATIONS = [("/v1/generate", "POST"), ("/v1/inpaint", "POST"), ("/v1/caption", "POST"), ("/v1/search", "POST"),
              ("/v1/embed", "POST"), ("/v1/health", "GET"), ("/v1/libraries", "GET"), ("/v1/libraries", "POST"),
              ("/v1/libraries/{name}/motions", "POST"), ("/v1/libraries/{name}/motions/{item_id}", "GET"),
              ("/v1/libraries/{name}/motions/{item_id}", "DELETE")]


def test_the_document_lists_every_fuzzed_operation(api_schema):
    listed = {(path, method.upper()) for path in api_schema for method in api_schema[path]}
    assert set(OPERATIONS) <= listed


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=["valid", "invalid"])
@pytest.mark.parametrize("path,method", OPERATIONS)
def test_no_server_errors(api_schema, path, method, mode):
    operation = api_schema[path][method]

    @settings(max_examples=8, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(mode))
    def fuzz(case):
        response = case.call(headers={"Authorization": f"Bearer {TOKEN}"})
        assert response.status_code < 500, (case.method, case.path, case.body, response.text[:500])
        assert response.status_code != 400, "invalid requests are 422, consistently"

    fuzz()
