"""Property tests against the OpenAPI schema: whatever schemathesis sends, never a 500, and
every answer matches the documented status codes, content types and shapes."""

from __future__ import annotations

from typing import Any

import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from tests.server.conftest import OP, TestClient, ThreadServer, register

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
EXAMPLES = 10


def _fuzz(server: ThreadServer, headers: dict[str, str]) -> int:
    """Every operation, a few generated cases each, over real HTTP to a live server."""
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    calls = 0
    for result in schema.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def run(case: Any) -> None:
            nonlocal calls
            calls += 1
            case.call_and_validate(headers=headers, checks=CHECKS, session=session,
                                   timeout=30)

        with requests.Session() as session:
            run()
    return calls


def test_fuzzed_requests_as_operator_never_fail(live_server: ThreadServer) -> None:
    assert _fuzz(live_server, OP) > 50


def test_fuzzed_requests_as_agent_never_fail(live_server: ThreadServer) -> None:
    with TestClient(live_server.app) as c:
        a = register(c, "fuzz-agent")
        c.post("/api/v1/places", json={"name": "fuzz-place"}, headers=OP)
    assert _fuzz(live_server, a.headers) > 50
