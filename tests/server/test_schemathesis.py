"""Property tests against the OpenAPI schema: whatever schemathesis sends, never a 500, and
every answer matches the documented status codes, content types and shapes."""

from __future__ import annotations

from typing import Any

import hypothesis_jsonschema._from_schema as hjs
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.internal.conjecture import utils as conjecture_utils
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.server.conftest import OP, TestClient, ThreadServer, register

CHECKS = (not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance)
EXAMPLES = 10

# schemathesis 3.x still uses jsonschema's deprecated RefResolver and warns about its own
# 4.0 renames; both are the dependency's business, named here one by one.
pytestmark = [
    pytest.mark.filterwarnings(r"ignore:jsonschema\.RefResolver is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings(r"ignore:.*will be removed in Schemathesis 4\.0:DeprecationWarning"),
]



class _ManyWithMore:
    """The old ``many(...).more()`` protocol over Hypothesis' new iterator-style ``many``.

    hypothesis-jsonschema 0.23 drives object generation with ``while elements.more()``, which
    Hypothesis 6.150+ no longer offers. This adapter (used only by hypothesis-jsonschema, only
    in this module, only when the installed Hypothesis lacks ``more``) restores it: each
    ``more()`` steps the new iterator, so every element still opens and closes its own span.
    """

    def __init__(self, data: Any, min_size: int, max_size: float, average_size: float) -> None:
        self._many = conjecture_utils.many(data, min_size, max_size, average_size)
        self._many.__enter__()
        self._it = iter(self._many)

    def more(self) -> bool:
        try:
            next(self._it)
        except StopIteration:
            self._many.__exit__(None)
            return False
        return True

    def reject(self, why: str | None = None) -> None:
        self._many.reject(why)


class _ConjectureUtils:
    many = _ManyWithMore

    def __getattr__(self, name: str) -> Any:
        return getattr(conjecture_utils, name)


@pytest.fixture(autouse=True)
def _hypothesis_jsonschema_compat(monkeypatch: pytest.MonkeyPatch) -> None:
    if not hasattr(conjecture_utils.many, "more"):
        monkeypatch.setattr(hjs, "cu", _ConjectureUtils())


def _fuzz(server: ThreadServer, headers: dict[str, str]) -> int:
    """Every operation, a few generated cases each, over real HTTP to a live server."""
    schemathesis.experimental.OPEN_API_3_1.enable()  # FastAPI publishes OpenAPI 3.1
    schema = schemathesis.from_uri(f"{server.url}/openapi.json")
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
