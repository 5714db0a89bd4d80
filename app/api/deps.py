"""The routes' dependencies, named once: the caller's role (bearer keys, rate limit)
and the service's parts, taken from the app that ``create_app`` built."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request
from sqlalchemy.orm import Session, sessionmaker

from app.metrics import ServiceMetrics
from app.runtime import Runtime
from app.service import TaskService
from app.settings import Role, Settings, hash_key

__all__ = [
    "MetricsDep",
    "Reader",
    "RuntimeDep",
    "ServiceDep",
    "SessionsDep",
    "SettingsDep",
    "Writer",
    "caller",
]


async def caller(
    request: Request, authorization: Annotated[str | None, Header()] = None
) -> Role:
    """The role of the bearer key; 401 without a valid one. Every key is compared
    (in constant time), so timing does not tell which key nearly matched."""
    if authorization is None or not authorization.startswith("Bearer "):
        raise HTTPException(
            401,
            "missing bearer key: send Authorization: Bearer <key>",
            headers={"WWW-Authenticate": "Bearer"},
        )
    digest = hash_key(authorization[len("Bearer ") :].strip())
    role: Role | None = None
    for known, r in request.app.state.keys:
        if hmac.compare_digest(known, digest) and role is None:
            role = r
    if role is None:
        raise HTTPException(401, "unknown key", headers={"WWW-Authenticate": "Bearer"})
    if not request.app.state.rates.take(digest):
        raise HTTPException(
            429, "too many requests for this key", headers={"Retry-After": "1"}
        )
    return role


async def _writer(role: Annotated[Role, Depends(caller)]) -> Role:
    """An operator key: read-only keys get 403 on writes."""
    if role != "operator":
        raise HTTPException(403, "this key is read-only")
    return role


async def _runtime(request: Request) -> Runtime:
    return request.app.state.runtime  # type: ignore[no-any-return]


async def _service(request: Request) -> TaskService:
    return request.app.state.service  # type: ignore[no-any-return]


async def _sessions(request: Request) -> sessionmaker[Session]:
    return request.app.state.sessions  # type: ignore[no-any-return]


async def _settings(request: Request) -> Settings:
    return request.app.state.settings  # type: ignore[no-any-return]


async def _metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics  # type: ignore[no-any-return]


Reader = Annotated[Role, Depends(caller)]
Writer = Annotated[Role, Depends(_writer)]
RuntimeDep = Annotated[Runtime, Depends(_runtime)]
ServiceDep = Annotated[TaskService, Depends(_service)]
SessionsDep = Annotated[sessionmaker[Session], Depends(_sessions)]
SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(_metrics)]
