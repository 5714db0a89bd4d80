"""``/v1/robots`` and ``/v1/teams``: the fleet's robots, maintenance, running teams."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import Reader, RuntimeDep, ServiceDep, Writer
from app.api.errors import error_docs
from app.runtime import RobotView
from app.schemas import RobotOut, TeamOut

__all__ = ["router"]

router = APIRouter(tags=["robots"])


def _out(robot: RobotView) -> RobotOut:
    return RobotOut.model_validate(robot, from_attributes=True)


@router.get("/v1/robots", response_model=list[RobotOut])
def robots(_: Reader, runtime: RuntimeDep) -> list[RobotOut]:
    """Every robot: pose, state, task, queue."""
    return [_out(r) for r in runtime.snapshot.robots]


@router.get("/v1/robots/{robot_id}", response_model=RobotOut, responses=error_docs(404))
def robot(robot_id: str, _: Reader, service: ServiceDep) -> RobotOut:
    """One robot."""
    return _out(service.robot(robot_id))


@router.post(
    "/v1/robots/{robot_id}/offline",
    response_model=RobotOut,
    responses=error_docs(404),
)
def offline(robot_id: str, _: Writer, service: ServiceDep) -> RobotOut:
    """Take a robot out of service; what it held is reallocated."""
    return _out(service.set_online(robot_id, False))


@router.post(
    "/v1/robots/{robot_id}/online",
    response_model=RobotOut,
    responses=error_docs(404),
)
def online(robot_id: str, _: Writer, service: ServiceDep) -> RobotOut:
    """Return a robot to service."""
    return _out(service.set_online(robot_id, True))


@router.post(
    "/v1/robots/{robot_id}/pause",
    response_model=RobotOut,
    responses=error_docs(404, 409),
)
def pause(robot_id: str, _: Writer, service: ServiceDep) -> RobotOut:
    """Pause a VDA 5050 vehicle where it is (``startPause``); its task waits."""
    return _out(service.pause(robot_id, True))


@router.post(
    "/v1/robots/{robot_id}/resume",
    response_model=RobotOut,
    responses=error_docs(404, 409),
)
def resume(robot_id: str, _: Writer, service: ServiceDep) -> RobotOut:
    """Let a paused VDA 5050 vehicle go on (``stopPause``)."""
    return _out(service.pause(robot_id, False))


@router.get("/v1/teams", response_model=list[TeamOut])
def teams(_: Reader, runtime: RuntimeDep) -> list[TeamOut]:
    """Teams carrying or forming now."""
    return [
        TeamOut(
            task=t.task,
            robots=list(t.robots),
            edges=list(t.edges),
            stage=t.stage,
            max_interdistance_error_m=max(t.errors) if t.errors else None,
            heading_error_rad=t.heading_error,
        )
        for t in runtime.snapshot.teams
    ]
