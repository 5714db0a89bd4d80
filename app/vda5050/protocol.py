"""VDA 5050 on the wire: dialects, topics, headers, messages, and the official schemas.

Versions 2.0.0 and 2.1.0 differ in small ways, kept in :class:`Dialect`: the
``version`` string, the instant actions' list key (``instantActions`` in 2.0.0,
``actions`` in 2.1.0), ``allowedDeviationXy`` against ``allowedDeviationXY``, and
the QoS of ``instantActions`` (1 in 2.0.0, 0 in 2.1.0; ``connection`` is 1 in both,
retained, the rest 0). Every message is checked against the official JSON schema
of its version (``schemas/``, VDA's ``json_schemas`` at the tag).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cache
from importlib import resources
from typing import Any

import jsonschema_rs
from jsonschema import Draft202012Validator

__all__ = [
    "DIALECTS",
    "SUBTOPICS",
    "VERSIONS",
    "Dialect",
    "Headers",
    "Rejected",
    "check_level",
    "dialect",
    "schema_errors",
    "timestamp",
    "topic",
    "validate",
]

VERSIONS = ("2.0.0", "2.1.0")
SUBTOPICS = (
    "order",
    "instantActions",
    "state",
    "connection",
    "factsheet",
    "visualization",
)
_SERIAL = re.compile(r"[A-Za-z0-9_.:\-]+")
_FORBIDDEN = set("/$+#")


@dataclass(frozen=True)
class Dialect:
    """What one protocol version names and sends differently."""

    version: str
    instant_key: str
    deviation_key: str
    qos: Mapping[str, int] = field(default_factory=dict)

    @property
    def major(self) -> str:
        """The topic's version level: ``v2`` for 2.x."""
        return "v" + self.version.split(".")[0]


DIALECTS: dict[str, Dialect] = {
    "2.0.0": Dialect(
        "2.0.0",
        "instantActions",
        "allowedDeviationXy",
        {"order": 0, "instantActions": 1, "state": 0, "connection": 1},
    ),
    "2.1.0": Dialect(
        "2.1.0",
        "actions",
        "allowedDeviationXY",
        {"order": 0, "instantActions": 0, "state": 0, "connection": 1},
    ),
}


def dialect(version: str) -> Dialect:
    """The dialect of ``version`` (ValueError naming the versions there are)."""
    try:
        return DIALECTS[version]
    except KeyError:
        raise ValueError(
            f"version: {version!r} is not one of {', '.join(VERSIONS)}"
        ) from None


class Rejected(ValueError):
    """A message from a vehicle that is not taken: ``reason`` is the metric's label."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def check_level(value: str, name: str, serial: bool = False) -> str:
    """``value`` as one MQTT topic level: not empty, no ``/ $ + #``; a serial number
    only ``A-Z a-z 0-9 _ . : -``. ValueError names the field and why."""
    if not value:
        raise ValueError(f"{name}: must not be empty")
    if serial and not _SERIAL.fullmatch(value):
        raise ValueError(f"{name}: {value!r} may hold only A-Z a-z 0-9 _ . : -")
    bad = sorted(set(value) & _FORBIDDEN)
    if bad:
        raise ValueError(
            f"{name}: {value!r} must not contain {' '.join(bad)} (a topic level)"
        )
    return value


def topic(
    interface: str, d: Dialect, manufacturer: str, serial: str, subtopic: str
) -> str:
    """``interface/v2/manufacturer/serial/subtopic``."""
    return f"{interface}/{d.major}/{manufacturer}/{serial}/{subtopic}"


def timestamp(now: datetime | None = None) -> str:
    """ISO 8601 in UTC with milliseconds, as the schemas' examples write it."""
    t = (now or datetime.now(UTC)).astimezone(UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


class Headers:
    """Message headers of one vehicle's topics: ``headerId`` counts per topic."""

    def __init__(self, d: Dialect, manufacturer: str, serial: str) -> None:
        self.dialect = d
        self.manufacturer = manufacturer
        self.serial = serial
        self._ids: dict[str, int] = {}

    def header(self, subtopic: str) -> dict[str, Any]:
        """The next header of ``subtopic``."""
        n = self._ids.get(subtopic, -1) + 1
        self._ids[subtopic] = n
        return {
            "headerId": n,
            "timestamp": timestamp(),
            "version": self.dialect.version,
            "manufacturer": self.manufacturer,
            "serialNumber": self.serial,
        }


@cache
def _validator(version: str, kind: str) -> Draft202012Validator:
    text = (
        resources.files("app.vda5050")
        .joinpath("schemas", version, f"{kind}.schema")
        .read_text(encoding="utf-8")
    )
    return Draft202012Validator(json.loads(text))


def schema_errors(message: Mapping[str, Any], version: str, kind: str) -> list[str]:
    """Where ``message`` breaks the official schema of ``kind`` (``order``,
    ``instantActions``, ``state``, ``connection``) in ``version``; empty if it holds."""
    v = _validator(version, kind)
    return [
        f"{'/'.join(str(p) for p in e.absolute_path) or '(top)'}: {e.message}"
        for e in v.iter_errors(message)
    ]


@cache
def _fast(version: str, kind: str) -> Any:
    return jsonschema_rs.validator_for(_validator(version, kind).schema)


def validate(message: Mapping[str, Any], version: str, kind: str) -> None:
    """Raise :class:`Rejected` (reason ``schema``) if ``message`` breaks the schema.
    Every state a vehicle sends passes here, so the check is jsonschema-rs's
    (about 40x jsonschema's speed); the words of a failure are jsonschema's."""
    if _fast(version, kind).is_valid(message):
        return
    errors = schema_errors(message, version, kind) or [
        next(iter(_fast(version, kind).iter_errors(message))).message
    ]
    raise Rejected("schema", f"{kind} breaks the {version} schema: {errors[0]}")
