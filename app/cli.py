"""The ``dispatcher`` command line."""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import scenarios
from allocation import AllocationError, DispatcherParams, Objective, allocate
from app.settings import MAX_SPEED
from app.world import build_world
from sim import Noise, SimError, load_scenario
from sim.executor import ExecutorParams

__all__ = ["main"]


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _scenario_path(value: str) -> Path:
    p = Path(value)
    if p.exists() or value.endswith(".json") or "/" in value:
        return p
    try:
        return scenarios.path(value)
    except KeyError:
        raise CliError(
            f"scenario {value!r}: no such file, and no shipped scenario of "
            f"that name (shipped: {', '.join(scenarios.names())})"
        ) from None


def _non_negative(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not x >= 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"{value!r} must be a finite number >= 0")
    return x


def _cmd_allocate(args: argparse.Namespace) -> int:
    scenario = load_scenario(_scenario_path(args.scenario))
    world = build_world(scenario)
    problem = world.problem()
    res = allocate(problem, args.method, args.objective, args.time_budget, args.seed)
    out = {
        "scenario": scenario.name,
        "method": res.method,
        "requested_method": args.method,
        "objective": res.objective.value,
        "robots": len(problem.robots),
        "tasks": len(problem.tasks),
        "objective_s": round(res.objectives.of(res.objective), 3),
        "cnp_objective_s": round(res.cnp_objectives.of(res.objective), 3),
        "objectives": {k: round(v, 3) for k, v in res.objectives.as_dict().items()},
        "compute_s": round(res.compute_s, 6),
        "bound_s": None if res.bound_s is None else round(res.bound_s, 3),
        "gap": None if res.gap is None else round(res.gap, 4),
        "reason": res.reason,
        "plan": res.plan.as_dict(),
    }
    if args.json:
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(
            f"{scenario.name}: {len(problem.tasks)} tasks on {len(problem.robots)} "
            f"robots by {res.method} ({res.reason})"
        )
        print(
            f"  {res.objective.value}: {out['objective_s']:.1f} s "
            f"(CNP {out['cnp_objective_s']:.1f} s), computed in "
            f"{res.compute_s * 1e3:.1f} ms"
        )
        for rid, queue in out["plan"].items():
            print(f"  {rid}: {' '.join(queue) if queue else '-'}")
    return 0


def _port(value: str) -> int:
    try:
        port = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a port number") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{value!r} is not a TCP port (1 to 65535)")
    return port


_SWITCH: dict[str, bool | Literal["auto"]] = {"auto": "auto", "on": True, "off": False}


def _positive(value: str) -> float:
    x = _non_negative(value)
    if x == 0:
        raise argparse.ArgumentTypeError(f"{value!r} must be > 0")
    return x


def _cmd_simulate(args: argparse.Namespace) -> int:
    from app.simulation import Simulation

    scenario = load_scenario(_scenario_path(args.scenario))
    noise = Noise(0.01, 0.05) if args.noise else Noise()
    sim = Simulation(
        scenario,
        seed=args.seed,
        noise=noise,
        dispatcher=DispatcherParams(
            seed=args.seed,
            objective=args.objective,
            replan_queued=_SWITCH[args.replan_queued],
        ),
        executor=ExecutorParams(traffic=args.traffic),
    )
    if args.trace is not None:
        target = Path(args.trace)
        partial = target.with_name(target.name + ".partial")
        try:
            with partial.open("w", newline="") as fh:
                result = sim.run(args.max_time, trace=fh)
        except OSError as exc:
            raise CliError(f"--trace {args.trace}: {exc.strerror or exc}") from None
        partial.replace(target)
    else:
        result = sim.run(args.max_time)
    m = result.metrics
    if args.json:
        json.dump(m, sys.stdout)
        sys.stdout.write("\n")
        return 0
    print(
        f"{m['scenario']}: {m['tasks_completed']}/{m['tasks_total']} tasks completed, "
        f"{m['tasks_failed']} failed, in {m['sim_time_s']:.1f} s simulated "
        f"({m['wall_time_s']:.2f} s wall, {m['real_time_factor']}x real time)"
    )
    c = m["collisions"]
    print(
        f"  collisions: {c['robot_obstacle']} obstacle, {c['robot_rack']} rack, "
        f"{c['robot_robot']} robot; deadlocks {m['deadlocks']['detected']} "
        f"(resolved {m['deadlocks']['resolved']}); replans {m['replans']}"
    )
    for f in m["formation"]:
        err = f["carry_max_interdistance_error_m"]
        print(
            f"  team {f['task']} ({f['robots']} robots): S1 in "
            f"{f['s1_converged_s']} s, carry max error "
            f"{'-' if err is None else f'{err * 1e3:.2f} mm'}, final heading error "
            f"{f['final_heading_error_rad']} rad"
        )
    for tid, why in m["failures"].items():
        print(f"  failed {tid}: {why}")
    return 0


def _settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError

    from app.settings import Settings

    overrides: dict[str, Any] = {
        k: v
        for k, v in {
            "scenario": getattr(args, "scenario", None),
            "speed": getattr(args, "speed", None),
            "host": getattr(args, "host", None),
            "port": getattr(args, "port", None),
            "dashboard_port": getattr(args, "dashboard_port", None),
            "dashboard": False if getattr(args, "no_dashboard", False) else None,
            "database_url": getattr(args, "database", None),
        }.items()
        if v is not None
    }
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        msg = str(first["msg"]).removeprefix("Value error, ")
        where = ".".join(str(x) for x in first["loc"])
        raise CliError(f"{where}: {msg}" if where else msg) from None


def layout_report(scenario: Any) -> dict[str, Any]:
    """Dead ends and one-lane bridges of the scenario's traffic cells (PIBT's cell
    graph), with where they are in metres."""
    from sim import World
    from sim.executor import Executor
    from sim.traffic import check_layout

    ex = Executor(World(scenario), ExecutorParams(traffic="pibt"))
    g = ex.floor
    assert g is not None
    rep = check_layout(g)

    def at(cells: tuple[int, ...]) -> list[list[float]]:
        return [[round(c, 2) for c in g.center(k)] for k in cells]

    return {
        "scenario": scenario.name,
        "cell_m": g.resolution,
        "cells": rep.cells,
        "components": rep.components,
        "dead_ends": at(rep.dead_ends),
        "cut_vertices": at(rep.cut_vertices),
        "clean": rep.clean,
    }


def _layout_line(rep: dict[str, Any]) -> str:
    return (
        f"layout {rep['scenario']}: {rep['cells']} cells of {rep['cell_m']:g} m, "
        f"{rep['components']} connected floor(s), {len(rep['dead_ends'])} dead "
        f"end(s), {len(rep['cut_vertices'])} one-lane bridge cell(s)"
    )


def _pose(value: str) -> tuple[float, float, float]:
    try:
        x, y, theta = (float(v) for v in value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{value!r} is not x,y,theta (three numbers)"
        ) from None
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise argparse.ArgumentTypeError(f"{value!r}: numbers must be finite")
    return (x, y, theta)


def _cmd_agv(args: argparse.Namespace) -> int:
    from app.agv import AgvParams, SimulatedAgv, run_agv
    from app.settings import mqtt_endpoint
    from app.vda5050 import check_level

    try:
        check_level(args.serial, "--serial", serial=True)
        check_level(args.manufacturer, "--manufacturer")
        check_level(args.interface, "--interface")
        url = (
            args.mqtt
            or os.environ.get("DISPATCHER_MQTT_URL")
            or ("mqtt://127.0.0.1:1883")
        )
        broker = mqtt_endpoint(url)
    except ValueError as exc:
        raise CliError(str(exc).replace("mqtt_url", "--mqtt")) from None
    if broker.username is None and os.environ.get("DISPATCHER_MQTT_USERNAME"):
        broker = broker._replace(
            username=os.environ["DISPATCHER_MQTT_USERNAME"],
            password=os.environ.get("DISPATCHER_MQTT_PASSWORD"),
        )
    agv = SimulatedAgv(
        broker,
        args.serial,
        args.pose,
        args.manufacturer,
        args.interface,
        args.map_id,
        "2.1.0",
        AgvParams(
            speed_mps=args.vehicle_speed,
            state_period_s=args.state_period,
            action_s=args.action_s,
        ),
    )
    print(
        f"VDA 5050 2.1.0 vehicle {args.manufacturer}/{args.serial} at "
        f"{args.pose[0]:g},{args.pose[1]:g} on {broker!r} (map {args.map_id})",
        flush=True,
    )
    run_agv(agv)
    return 0


def _cmd_check_layout(args: argparse.Namespace) -> int:
    scenario = load_scenario(_scenario_path(args.scenario))
    rep = layout_report(scenario)
    if args.json:
        print(json.dumps(rep))
        return 0
    print(_layout_line(rep))
    for name, key in (("dead end", "dead_ends"), ("bridge", "cut_vertices")):
        pts = rep[key]
        shown = ", ".join(f"({x:g}, {y:g})" for x, y in pts[:20])
        if pts:
            more = f" and {len(pts) - 20} more" if len(pts) > 20 else ""
            print(f"  {name}s at {shown}{more}")
    if rep["clean"]:
        print("  clean: every cell lies on a loop, as PIBT's guarantee needs")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import secrets

    import uvicorn

    from app.api import create_app
    from app.settings import ApiKey, hash_key

    settings = _settings(args)
    from app.api import load_service_scenario
    from app.ha import SecondInstance, single_instance_lock
    from app.world import build_world

    scenario = load_service_scenario(settings.scenario)
    build_world(scenario)  # every robot, place and task checked against the map
    _check_ports(settings)
    try:
        single_instance_lock(settings.database_url)
    except SecondInstance as exc:
        raise CliError(str(exc)) from None
    rep = layout_report(scenario)
    if not rep["clean"]:
        print(f"warning: {_layout_line(rep)}; see dispatcher check-layout")
    if not settings.keys():
        key = secrets.token_urlsafe(32)
        settings.api_keys = [ApiKey(sha256=hash_key(key), role="operator")]
        print(
            "No API key configured (DISPATCHER_API_KEY); generated one for this run, "
            "shown only now:"
        )
        print(f"  {key}")
    app = create_app(settings, scenario=scenario)
    node = app.state.node
    if node.lease is not None:  # several instances may share this database
        if node.is_leader:
            print(
                f"Role: leader ({node.instance}); standbys on this database take over"
            )
        else:
            print(
                f"Role: standby ({node.instance}); {node.leader or 'another instance'} "
                "leads, this one serves the API and takes over if it stops"
            )
    base = f"http://{settings.host}:{settings.port}"
    print(f"API:  {base}/v1   docs: {base}/docs   health: {base}/healthz")
    sys.stdout.flush()
    # what start-up built lives as long as the process: keep it out of the
    # collector's full passes (some 200k objects: a 0.15 s pause whenever one
    # ran mid-tick or mid-request)
    gc.collect()
    gc.freeze()
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level="info",
        access_log=settings.access_log,
    )
    return 0


def _check_ports(settings: Any) -> None:
    """Refuse, before anything starts, an address ``serve`` could not bind."""
    import socket

    wanted = [("--port", settings.host, settings.port)]
    if settings.dashboard:
        wanted.append(
            ("--dashboard-port", settings.dashboard_host, settings.dashboard_port)
        )
    for flag, host, port in wanted:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as exc:
            raise CliError(f"--host {host}: not an address here ({exc})") from None
        family, kind, proto, _, addr = infos[0]
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(addr)
            except OSError as exc:
                raise CliError(
                    f"{flag} {port}: cannot listen on {host}:{port} "
                    f"({exc.strerror or exc})"
                ) from None


def _cmd_db(args: argparse.Namespace) -> int:
    from app.migrate import upgrade

    settings = _settings(args)
    upgrade(settings.database_url)
    print(f"database {_redact(settings.database_url)}: at the latest schema")
    return 0


def _redact(url: str) -> str:
    """A database URL without its password."""
    head, at, tail = url.rpartition("@")
    if not at or "://" not in head:
        return url
    scheme, _, cred = head.partition("://")
    user = cred.split(":", 1)[0]
    return f"{scheme}://{user}:***@{tail}"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dispatcher", description="Warehouse task dispatcher for robot fleets."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("allocate", help="allocate a scenario's tasks (no motion)")
    p.add_argument("scenario", help="scenario file, or the name of a shipped scenario")
    p.add_argument("--method", choices=["cnp", "tabu", "auto"], default="auto")
    p.add_argument(
        "--objective",
        choices=[o.value for o in Objective],
        default=Objective.COMPLETION.value,
    )
    p.add_argument(
        "--time-budget",
        type=_non_negative,
        default=1.0,
        metavar="S",
        help="compute budget of the search in seconds (default 1)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_allocate)

    p = sub.add_parser(
        "simulate", help="run a scenario headless, as fast as the CPU allows"
    )
    p.add_argument("scenario", help="scenario file, or the name of a shipped scenario")
    p.add_argument(
        "--max-time",
        type=_positive,
        default=3600.0,
        metavar="S",
        help="stop after S simulated seconds (default 3600)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of noise and search")
    p.add_argument(
        "--noise",
        action="store_true",
        help="localisation noise 1 cm and actuation noise 5%%",
    )
    p.add_argument(
        "--trace", metavar="FILE.csv", help="write one row per robot per tick"
    )
    p.add_argument(
        "--traffic",
        choices=("reactive", "planned", "pibt"),
        default="reactive",
        help="reactive give-way rules (default); planned: windowed space-time A*; "
        "pibt: guided lifelong PIBT; both planners executed in their planned order",
    )
    p.add_argument(
        "--objective",
        choices=["auto", *(o.value for o in Objective)],
        default="auto",
        help="what the batch allocation minimises (default auto: lateness when "
        "the work holds a task with a deadline, else completion)",
    )
    p.add_argument(
        "--replan-queued",
        choices=["auto", "on", "off"],
        nargs="?",
        const="on",
        default="auto",
        help="each batch allocates queued, unstarted work again with the pool "
        "(default auto: when some task has a deadline; the bare flag: on)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("serve", help="run the service: API, simulation, dashboard")
    p.add_argument("--scenario", help="map and fleet (default warehouse-demo)")
    p.add_argument(
        "--speed",
        type=_non_negative,
        help=f"simulation speed (1 = real time, 0 = paused, at most {MAX_SPEED:g})",
    )
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=_port, help="API port (default 8000)")
    p.add_argument(
        "--dashboard-port",
        type=_port,
        help="dashboard port (default 8080, local only)",
    )
    p.add_argument(
        "--no-dashboard", action="store_true", help="serve the API without the page"
    )
    p.add_argument("--database", metavar="URL", help="database URL (default SQLite)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser(
        "agv", help="run one simulated robot as a VDA 5050 2.1.0 vehicle on MQTT"
    )
    p.add_argument("--serial", required=True, help="its serial number")
    p.add_argument(
        "--pose", type=_pose, required=True, metavar="X,Y,THETA", help="where it starts"
    )
    p.add_argument("--manufacturer", default="dispatcher", help="default dispatcher")
    p.add_argument(
        "--mqtt",
        metavar="URL",
        help="broker (default $DISPATCHER_MQTT_URL, else mqtt://127.0.0.1:1883)",
    )
    p.add_argument("--interface", default="uagv", help="topic prefix (default uagv)")
    p.add_argument(
        "--map-id", default="warehouse-demo", help="its map (default warehouse-demo)"
    )
    p.add_argument("--vehicle-speed", type=float, default=1.0, help="m/s (default 1.0)")
    p.add_argument(
        "--state-period", type=float, default=1.0, help="s between states (default 1)"
    )
    p.add_argument(
        "--action-s",
        type=float,
        default=1.0,
        help="s for each stage of a pick or drop (default 1)",
    )
    p.set_defaults(func=_cmd_agv)

    p = sub.add_parser(
        "check-layout",
        help="dead ends and one-lane bridges of a scenario's traffic cells",
    )
    p.add_argument("scenario", help="scenario file or shipped scenario name")
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.set_defaults(func=_cmd_check_layout)

    p = sub.add_parser("db", help="database schema")
    dbsub = p.add_subparsers(dest="db_command", required=True)
    up = dbsub.add_parser("upgrade", help="apply the migrations")
    up.add_argument("--database", metavar="URL", help="database URL")
    up.set_defaults(func=_cmd_db)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad input)."""
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CliError, SimError, AllocationError) as exc:
        print(f"dispatcher {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from sqlalchemy.exc import SQLAlchemyError

        if not isinstance(exc, SQLAlchemyError):
            raise
        print(
            f"dispatcher {args.command}: database error: {str(exc).splitlines()[0]}",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
