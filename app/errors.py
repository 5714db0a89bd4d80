"""The service's own errors: what went wrong, in the API's words, with no HTTP in
them. :mod:`app.api.errors` maps each kind to its status once; the dashboard shows
them as text (:func:`describe_error`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "Conflict",
    "InvalidField",
    "NotFound",
    "Overloaded",
    "ServiceError",
    "invalid_field",
]

Problem = dict[str, Any]
"""One bad field: ``{"loc": [...], "msg": "...", "type": "..."}``."""


class ServiceError(Exception):
    """A request the service refuses; ``detail`` is what the caller is told."""

    def __init__(self, detail: str | list[Problem]) -> None:
        super().__init__(detail if isinstance(detail, str) else str(detail))
        self.detail = detail


class InvalidField(ServiceError):
    """Bad input: ``detail`` lists the fields at fault and why (HTTP 422)."""

    detail: list[Problem]


class NotFound(ServiceError):
    """No such task, robot or webhook (HTTP 404)."""


class Conflict(ServiceError):
    """The request does not fit the state it finds: a task already ended, an
    Idempotency-Key reused with another body (HTTP 409)."""


class Overloaded(ServiceError):
    """Nothing was stored: the backlog is full; try again after ``retry_after_s``
    (HTTP 503)."""

    def __init__(self, detail: str, retry_after_s: int = 5) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


def invalid_field(
    loc: Sequence[str | int], msg: str, kind: str = "value_error"
) -> InvalidField:
    """A one-field :class:`InvalidField` naming the field at ``loc``."""
    return InvalidField([{"loc": list(loc), "msg": msg, "type": kind}])
