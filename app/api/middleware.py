"""ASGI middleware of the API."""

from __future__ import annotations

import time
from typing import Any

from app.api.errors import error_response
from app.metrics import ServiceMetrics

__all__ = ["BodyLimit", "RequestTimer"]


class RequestTimer:
    """Each HTTP request's time from arrival to its last byte sent, into
    ``dispatcher_http_request_duration_seconds`` (by route template, so ids do not
    make new series; the event stream is left out, it is meant to stay open)."""

    def __init__(self, app: Any, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def sending(message: Any) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            if path != "/v1/events":
                self.metrics.request_duration.labels(
                    scope.get("method", ""), path, f"{status // 100}xx"
                ).observe(time.perf_counter() - t0)


class BodyLimit:
    """413 for bodies over ``limit`` bytes, declared or streamed."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        too_big = error_response(
            413,
            ["body"],
            f"request body over {self.limit} bytes",
            "body_too_large",
        )
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await too_big(scope, receive, send)
            return
        seen = 0

        async def limited() -> Any:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooBig
            return message

        try:
            await self.app(scope, limited, send)
        except _TooBig:
            await too_big(scope, receive, send)


class _TooBig(Exception):
    pass
