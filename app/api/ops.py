"""``/healthz`` and ``/metrics``: liveness and Prometheus figures."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.deps import MetricsDep, RuntimeDep

__all__ = ["router"]

router = APIRouter(tags=["ops"])


class _PrometheusText(Response):
    media_type = "text/plain"


@router.get("/healthz")
def healthz(request: Request, runtime: RuntimeDep) -> dict[str, Any]:
    """Liveness: the runtime's clock and tick count, this instance's role
    (``leader`` or ``standby``) and name, and the leader the database names."""
    snap = runtime.snapshot
    node = request.app.state.node
    return {
        "status": "ok",
        "sim_time_s": snap.time,
        "ticks": snap.tick,
        "role": node.role,
        "instance": node.instance,
        "leader": node.instance if node.is_leader else node.leader,
        "epoch": node.epoch if node.is_leader else node.seen_epoch,
        "snapshot_age_s": round(node.snapshot_age_s(), 3),
    }


@router.get(
    "/metrics",
    response_class=_PrometheusText,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
def prometheus(metrics: MetricsDep) -> Response:
    """Prometheus text format."""
    metrics.refresh()
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
