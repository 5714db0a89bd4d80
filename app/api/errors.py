"""Errors as the API answers them: every 4xx body is :class:`~app.schemas.ErrorOut`,
documented per status, mapped from domain errors in one place."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match

from app.errors import Conflict, InvalidField, NotFound, Overloaded, ServiceError
from app.schemas import ErrorOut, clean_loc

__all__ = ["MAX_ID", "error_docs", "error_response", "install_handlers", "invalid"]

MAX_ID = 2**63 - 1  # the largest id a database integer column holds

_WHY = {
    401: "no valid bearer key",
    403: "a read-only key on a write",
    404: "no such task, robot or webhook",
    409: "the task has ended, or the Idempotency-Key was used with another body",
    413: "the request body is over the limit",
    429: "too many requests for this key (see Retry-After)",
    503: "the open-task backlog is full (see Retry-After); nothing was stored",
}


def error_docs(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for error statuses, all with the :class:`ErrorOut` body."""
    return {c: {"model": ErrorOut, "description": _WHY[c]} for c in codes}


def error_response(status: int, loc: list[str], msg: str, kind: str) -> JSONResponse:
    """A one-problem error body, for answers made outside a route."""
    return JSONResponse(
        {"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code=status
    )


def invalid(loc: list[str], msg: str, kind: str = "value_error") -> HTTPException:
    """A 422 naming the field at ``loc`` and what is wrong with it."""
    return HTTPException(422, [{"loc": loc, "msg": msg, "type": kind}])


_STATUS: dict[type[ServiceError], int] = {
    InvalidField: 422,
    NotFound: 404,
    Conflict: 409,
    Overloaded: 503,
}


def status_of(exc: ServiceError) -> int:
    """The HTTP status of one of the service's errors."""
    return next((c for t, c in _STATUS.items() if isinstance(exc, t)), 400)


def install_handlers(app: FastAPI) -> None:
    """The service's errors as their statuses; 422 bodies in the one shape; a body
    that is not JSON at all is a 422 too; a 405 lists every method the path takes."""

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError) -> JSONResponse:
        headers = {}
        if isinstance(exc, Overloaded):
            headers["Retry-After"] = str(exc.retry_after_s)
        return JSONResponse(
            {"detail": exc.detail}, status_code=status_of(exc), headers=headers
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "loc": clean_loc(e.get("loc", ())),
                "msg": e.get("msg", ""),
                "type": e.get("type", ""),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        headers = dict(exc.headers or {})
        if exc.status_code == 400:  # a body that is not JSON at all (bad UTF-8)
            return error_response(
                422, ["body"], f"not valid JSON: {exc.detail}", "json_invalid"
            )
        if exc.status_code == 405:
            # Starlette names only the first route on the path; list them all
            headers["Allow"] = ", ".join(sorted(_methods_at(app, request.scope)))
        return await http_exception_handler(
            request, StarletteHTTPException(exc.status_code, exc.detail, headers)
        )


def _routes(routes: Iterable[BaseRoute]) -> Iterator[BaseRoute]:
    """Every route, those of included routers too (FastAPI wraps those)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _routes(inner.routes)
        else:
            yield route


def _methods_at(app: FastAPI, scope: Any) -> set[str]:
    """Every method the request's path takes: those of the first path template that
    matches it (``/v1/tasks/batch`` before ``/v1/tasks/{task_id}``), as OpenAPI
    lists them."""
    methods: set[str] = set()
    template: str | None = None
    for route in _routes(app.router.routes):
        for m in ("GET", "POST", "PUT", "DELETE", "PATCH"):
            match, _ = route.matches({**scope, "method": m})
            if match != Match.FULL:
                continue
            path = getattr(route, "path", None)
            template = path if template is None else template
            if path == template:
                methods.add(m)
    if "GET" in methods:
        methods.add("HEAD")
    return methods
