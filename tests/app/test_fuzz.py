"""Schemathesis against the service's own OpenAPI schema: generated requests to every
operation (and call sequences along its links) get no 5xx, and every response
matches the schema."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import (
    negative_data_rejection,
    positive_data_acceptance,
)

from app.api import create_app
from tests.app.conftest import AUTH, make_settings

# a file of this process alone: each pytest-xdist worker collects this module
_DB = Path(tempfile.mkdtemp(prefix="dispatcher-fuzz-")) / "fuzz.db"
SENT = {"requests": 0}
OPERATIONS: dict[tuple[str, str], int] = {}  # generated cases per operation, here


def _app():  # type: ignore[no-untyped-def]
    _DB.unlink(missing_ok=True)
    # webhooks off: a fuzzed subscription must never be delivered anywhere
    return create_app(make_settings(f"sqlite:///{_DB}", webhooks=False), threaded=False)


APP = _app()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _lifespan() -> Iterator[None]:
    with TestClient(APP):
        yield
    _DB.unlink(missing_ok=True)


@schema.parametrize()
@settings(
    max_examples=70,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_api_conforms(case: schemathesis.Case) -> None:
    SENT["requests"] += 1
    key = (case.operation.method.upper(), case.operation.path)
    OPERATIONS[key] = OPERATIONS.get(key, 0) + 1
    if case.path == "/v1/events":  # a followed stream never ends by itself
        case.query = {**(case.query or {}), "follow": "false"}
    # positive_data_acceptance expects every schema-valid body to be accepted; ours
    # are also checked against the map and fleet (a pickup inside a rack is a 422
    # naming the field), which no schema can say
    response = case.call(headers=AUTH)
    excluded = [positive_data_acceptance]
    if response.status_code == 413:
        # a body over the size bound is refused before it is parsed: a rejection,
        # though not one of the statuses negative_data_rejection looks for
        excluded.append(negative_data_rejection)
    case.validate_response(response, excluded_checks=excluded)


def test_api_conforms_along_links() -> None:
    """Call sequences along the schema's links: create a task, then read, list its
    events and allocation, or cancel it."""
    machine = schema.as_state_machine()

    class Fuzz(machine):  # type: ignore[misc,valid-type]
        def call(self, case: schemathesis.Case, **kwargs: object) -> object:
            SENT["requests"] += 1
            return case.call(headers=AUTH, **kwargs)

        def validate_response(
            self, response: object, case: schemathesis.Case, **kwargs: object
        ) -> None:
            case.validate_response(response, excluded_checks=[positive_data_acceptance])

    Fuzz.run(
        settings=settings(
            max_examples=4,
            stateful_step_count=4,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
        )
    )


def test_fuzzing_sent_enough_requests() -> None:
    """The fuzz run above is worth its name: at least 1,000 generated requests
    over the API's operations. Under pytest-xdist the operations are shared out
    among workers, and this process counts only its own: so the check is the
    mean per operation run here, against 1,000 over all of them."""
    total = sum(len(methods) for methods in schema.raw_schema["paths"].values())
    ran = sum(OPERATIONS.values())
    print(
        f"fuzzing sent {SENT['requests']} requests, {ran} over {len(OPERATIONS)} "
        f"of {total} operations in this process"
    )
    assert OPERATIONS, "no operation was fuzzed in this process"
    assert ran / len(OPERATIONS) >= 1000 / total
