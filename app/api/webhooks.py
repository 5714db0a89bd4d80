"""``/v1/webhooks``: subscribe to events, list and delete subscriptions, and read
each subscription's deliveries with every attempt."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response
from sqlalchemy import insert, select, update

from app.api.deps import Reader, SessionsDep, SettingsDep, Writer
from app.api.errors import error_docs, invalid
from app.db import AttemptRow, DeliveryRow, WebhookRow, now_utc, table
from app.schemas import AttemptOut, DeliveryOut, WebhookIn, WebhookOut
from app.webhooks import CANCELED, PENDING, Subscriptions, url_problem

__all__ = ["router"]

router = APIRouter(tags=["webhooks"])


def _subscriptions(request: Request) -> Subscriptions:
    return request.app.state.subscriptions  # type: ignore[no-any-return]


def _out(row: WebhookRow) -> WebhookOut:
    return WebhookOut(
        id=row.id, url=row.url, events=list(row.events), created_at=row.created_at
    )


@router.post("/v1/webhooks", status_code=201, response_model=WebhookOut)
def create_webhook(
    body: WebhookIn,
    _: Writer,
    request: Request,
    sessions: SessionsDep,
    settings: SettingsDep,
) -> WebhookOut:
    """Subscribe ``url`` to ``events``; deliveries are signed with ``secret``, which
    is kept but never shown again."""
    problem = url_problem(body.url, settings.webhook_destinations())
    if problem is not None:
        raise invalid(["body", "url"], problem, "value_error.url")
    wid, at = "wh-" + secrets.token_hex(8), now_utc()
    row = {
        "id": wid,
        "url": body.url,
        "events": list(body.events),
        "secret": body.secret,
        "created_at": at,
        "deleted_at": None,
    }
    with request.app.state.write_lock, sessions.begin() as s:
        s.execute(insert(table(WebhookRow)), row)
    _subscriptions(request).add(wid, body.events)
    return WebhookOut(id=wid, url=body.url, events=list(body.events), created_at=at)


@router.get("/v1/webhooks", response_model=list[WebhookOut])
def list_webhooks(_: Reader, sessions: SessionsDep) -> list[WebhookOut]:
    """Every live subscription, oldest first (secrets are never shown)."""
    with sessions() as s:
        rows = s.scalars(
            select(WebhookRow)
            .where(WebhookRow.deleted_at.is_(None))
            .order_by(WebhookRow.created_at, WebhookRow.id)
        ).all()
    return [_out(r) for r in rows]


@router.delete("/v1/webhooks/{webhook_id}", status_code=204, responses=error_docs(404))
def delete_webhook(
    webhook_id: str, _: Writer, request: Request, sessions: SessionsDep
) -> Response:
    """Stop a subscription: nothing more is sent to it, pending deliveries are
    canceled, and its delivery record stays readable."""
    with request.app.state.write_lock, sessions.begin() as s:
        row = s.get(WebhookRow, webhook_id)
        if row is None or row.deleted_at is not None:
            raise HTTPException(404, f"no webhook {webhook_id!r}")
        row.deleted_at = now_utc()
        s.execute(
            update(DeliveryRow)
            .where(DeliveryRow.webhook_id == webhook_id, DeliveryRow.status == PENDING)
            .values(status=CANCELED)
        )
    _subscriptions(request).remove(webhook_id)
    return Response(status_code=204)


@router.get(
    "/v1/webhooks/{webhook_id}/deliveries",
    response_model=list[DeliveryOut],
    responses=error_docs(404),
)
def webhook_deliveries(
    webhook_id: str,
    _: Reader,
    sessions: SessionsDep,
    settings: SettingsDep,
    limit: Annotated[int, Query(ge=1)] = 50,
) -> list[DeliveryOut]:
    """The newest deliveries to the subscription, newest first, each with every
    attempt (status code or error, and how long it took)."""
    if limit > settings.max_page_size:
        raise invalid(["query", "limit"], f"at most {settings.max_page_size}")
    with sessions() as s:
        if s.get(WebhookRow, webhook_id) is None:
            raise HTTPException(404, f"no webhook {webhook_id!r}")
        deliveries = s.scalars(
            select(DeliveryRow)
            .where(DeliveryRow.webhook_id == webhook_id)
            .order_by(DeliveryRow.id.desc())
            .limit(limit)
        ).all()
        ids = [d.id for d in deliveries]
        tries: dict[int, list[AttemptOut]] = {i: [] for i in ids}
        for a in s.scalars(
            select(AttemptRow)
            .where(AttemptRow.delivery_id.in_(ids))
            .order_by(AttemptRow.id)
        ):
            tries[a.delivery_id].append(
                AttemptOut.model_validate(a, from_attributes=True)
            )
    return [
        DeliveryOut(
            id=d.id,
            event_id=d.event_id,
            type=d.type,
            status=d.status,  # type: ignore[arg-type]
            created_at=d.created_at,
            next_attempt_at=d.next_attempt_at if d.status == PENDING else None,
            delivered_at=d.delivered_at,
            attempts=tries[d.id],
        )
        for d in deliveries
    ]
