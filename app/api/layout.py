"""``/v1/layout``: the map, its named places, the robots' homes and their model, so a
client can draw the warehouse and pick valid points; ``/v1/chargers``: the chargers
in service and who is on them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import Reader, RuntimeDep, ServiceDep, Writer
from app.api.errors import error_docs
from app.runtime import Runtime
from app.schemas import ChargerOut, HomeOut, LayoutOut, MapOut, PlaceOut
from app.service import TaskService
from app.simulation import Simulation
from sim.scenario import LocationKind

__all__ = ["router"]

router = APIRouter(tags=["layout"])


@router.get("/v1/layout", response_model=LayoutOut)
def layout(
    _: Reader,
    runtime: RuntimeDep,
    kind: Annotated[
        list[LocationKind] | None, Query(description="only places of these kinds")
    ] = None,
) -> LayoutOut:
    """The warehouse as the service runs it; ``?kind=dock`` (repeatable) keeps
    only places of those kinds."""
    sc = runtime.scenario
    places = [
        PlaceOut(name=p.name, kind=p.kind, x=p.x, y=p.y)
        for p in sc.locations
        if kind is None or p.kind in kind
    ]
    return LayoutOut(
        name=sc.name,
        map=MapOut(
            width=sc.map.width,
            height=sc.map.height,
            resolution=sc.map.resolution,
            racks=list(sc.map.racks),
        ),
        places=places,
        robots=[
            HomeOut(id=r.id, x=r.pose[0], y=r.pose[1], theta=r.pose[2])
            for r in sc.robots
        ],
        robot_model=sc.robot_model.model_dump(),
    )


def _chargers(sim: Simulation) -> list[ChargerOut]:
    ch = sim.charging
    if ch is None:
        return []
    return [
        ChargerOut(
            name=name,
            x=float(ch.points[k][0]),
            y=float(ch.points[k][1]),
            in_service=ch.in_service[k],
            robot=ch.booked.get(k),
        )
        for k, name in enumerate(ch.names)
    ]


@router.get("/v1/chargers", response_model=list[ChargerOut])
def chargers(_: Reader, runtime: RuntimeDep) -> list[ChargerOut]:
    """The chargers (with a battery model), whether in service, and the robot
    booked on each."""
    return runtime.call(_chargers, write=False)


def _set(service: TaskService, runtime: Runtime, name: str, on: bool) -> ChargerOut:
    service.set_charger(name, on)
    return next(c for c in runtime.call(_chargers, write=False) if c.name == name)


@router.post(
    "/v1/chargers/{name}/offline",
    response_model=ChargerOut,
    responses=error_docs(404),
)
def charger_offline(
    name: str, _: Writer, service: ServiceDep, runtime: RuntimeDep
) -> ChargerOut:
    """Take a charger out of service: its robot goes to another one, or queues."""
    return _set(service, runtime, name, False)


@router.post(
    "/v1/chargers/{name}/online",
    response_model=ChargerOut,
    responses=error_docs(404),
)
def charger_online(
    name: str, _: Writer, service: ServiceDep, runtime: RuntimeDep
) -> ChargerOut:
    """Put a charger back in service."""
    return _set(service, runtime, name, True)
