"""VDA 5050 (VDA/VDMA's AGV interface, JSON over MQTT), kept pure of the rest of
the dispatcher: dialects and topics, orders from a path of nodes, a vehicle's
state read into progress, our own vehicle's state machine, and one MQTT link."""

from app.vda5050.mqtt import Link
from app.vda5050.orders import Node, OrderPlan, load_action, node_id
from app.vda5050.protocol import (
    DIALECTS,
    SUBTOPICS,
    VERSIONS,
    Dialect,
    Headers,
    Rejected,
    check_level,
    dialect,
    schema_errors,
    timestamp,
    topic,
    validate,
)
from app.vda5050.vehicle import REJECTIONS, Outgoing, Report, Vehicle, parse

__all__ = [
    "DIALECTS",
    "REJECTIONS",
    "SUBTOPICS",
    "VERSIONS",
    "Dialect",
    "Headers",
    "Link",
    "Node",
    "OrderPlan",
    "Outgoing",
    "Rejected",
    "Report",
    "Vehicle",
    "check_level",
    "dialect",
    "load_action",
    "node_id",
    "parse",
    "schema_errors",
    "timestamp",
    "topic",
    "validate",
]
