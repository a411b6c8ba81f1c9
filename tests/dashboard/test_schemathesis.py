"""Property-based: no request the OpenAPI schema allows (or a mutated one)
makes the dashboard fail with a server error or break its own schema."""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance

from dashboard.api import create_app
from dashboard.server import Dashboard
from tests.dashboard.conftest import OP, VIEW
from tests.dashboard.synthetic import SyntheticLoop

MAX_EXAMPLES = 8


def _operations(app: Any) -> list[Any]:
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, headers=dict(OP))
    return [result.ok() for result in schema.get_all_operations()]  # type: ignore[union-attr]


@pytest.mark.slow
@pytest.mark.parametrize("headers", [OP, VIEW], ids=["operator", "viewer"])
def test_schema_fuzzing_finds_no_server_error(dash: Dashboard, loop: SyntheticLoop,
                                              headers: dict[str, str]) -> None:
    app = create_app(dash)
    operations = _operations(app)
    assert len(operations) >= 15
    calls: dict[str, int] = {}
    headers = dict(headers)  # schemathesis adds its own headers to the dict it is given
    negated = 0
    for operation in operations:
        _fuzz(operation, GenerationMode.POSITIVE, headers, calls)
        if headers.get("Authorization") != OP["Authorization"]:
            continue  # mutated inputs are checked once, with the role that reaches every handler
        try:
            _fuzz(operation, GenerationMode.NEGATIVE, headers, calls)
            negated += 1
        except Unsatisfiable:
            pass  # nothing constrained to break (no body, free-form or no parameters)
    if headers["Authorization"] == OP["Authorization"]:
        assert negated >= 9
    assert len(calls) == len(operations)
    assert loop.seq > 0


def _fuzz(operation: Any, mode: GenerationMode, headers: dict[str, str],
          calls: dict[str, int]) -> None:
    checks: list[Any] = [not_a_server_error]
    if mode is GenerationMode.POSITIVE:
        checks += [status_code_conformance, response_schema_conformance]

    @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode, headers=dict(headers)))
    def run(case: Any) -> None:
        if case.query and "wait_s" in case.query:
            case.query["wait_s"] = 0  # the loop answers anyway; keep the run short
        response = case.call(headers=headers)
        calls[operation.label] = calls.get(operation.label, 0) + 1
        case.validate_response(response, checks=checks)

    run()

