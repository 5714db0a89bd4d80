"""Service settings: environment variables with the prefix ``DISPATCHER_`` (or
arguments to :class:`Settings`); nothing is read or connected at import."""

from __future__ import annotations

import hashlib
import ipaddress
import json
import math
from typing import Annotated, Literal, NamedTuple
from urllib.parse import unquote, urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.webhooks import Destinations

__all__ = [
    "MAX_SPEED",
    "ApiKey",
    "MqttEndpoint",
    "Role",
    "Settings",
    "hash_key",
    "mqtt_endpoint",
]

Role = Literal["operator", "read-only"]

MAX_SPEED = 1000.0
"""The fastest simulation speed ``serve`` accepts (times real time)."""


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def hash_key(key: str) -> str:
    """What is kept of an API key: its SHA-256, hex."""
    return hashlib.sha256(key.encode()).hexdigest()


class ApiKey(BaseModel):
    """One key (or only its hash) and its role."""

    model_config = ConfigDict(extra="forbid")

    key: str | None = None
    sha256: str | None = None
    role: Role = "operator"

    @model_validator(mode="after")
    def _one(self) -> ApiKey:
        if (self.key is None) == (self.sha256 is None):
            raise ValueError("give either key or sha256")
        if self.key is not None and len(self.key) < 16:
            raise ValueError("key: must be at least 16 characters")
        return self

    @property
    def digest(self) -> str:
        """The key's hash, however it was given."""
        return self.sha256 if self.sha256 is not None else hash_key(self.key or "")


class MqttEndpoint(NamedTuple):
    """A broker: host, port, whether TLS, and the credentials (never logged)."""

    host: str
    port: int
    tls: bool
    username: str | None
    password: str | None

    def __repr__(self) -> str:
        scheme = "mqtts" if self.tls else "mqtt"
        return f"{scheme}://{self.host}:{self.port}"


def mqtt_endpoint(url: str) -> MqttEndpoint:
    """``mqtt://[user[:password]@]host[:port]`` or ``mqtts://...``; ValueError
    naming ``mqtt_url`` and why (without the password)."""
    parts = urlsplit(url)
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ValueError(
            f"mqtt_url: scheme {parts.scheme!r} is not mqtt:// or mqtts://"
        )
    try:
        port = parts.port
    except ValueError:
        raise ValueError("mqtt_url: the port is not a number from 1 to 65535") from None
    if not parts.hostname:
        raise ValueError("mqtt_url: no host")
    tls = parts.scheme == "mqtts"
    return MqttEndpoint(
        parts.hostname,
        port or (8883 if tls else 1883),
        tls,
        unquote(parts.username) if parts.username else None,
        unquote(parts.password) if parts.password else None,
    )


class Settings(BaseSettings):
    """Everything ``dispatcher serve`` can be told. ``api_key`` sets one operator
    key; ``api_keys`` is a JSON list of ``{"key" | "sha256", "role"}``."""

    model_config = SettingsConfigDict(env_prefix="DISPATCHER_", extra="forbid")

    database_url: str = "sqlite:///dispatcher.db"
    api_key: str | None = Field(default=None, repr=False)
    api_keys: list[ApiKey] = Field(default_factory=list, repr=False)
    scenario: str = "warehouse-demo"
    speed: float = 1.0
    control_rate_hz: float = 20.0
    snapshot_rate_hz: float = 10.0  # the view handlers and the dashboard read
    urgent_threshold: int = 80
    batch_period_s: float = 5.0
    method: Literal["cnp", "tabu", "auto"] = "auto"
    objective: Literal["auto", "travel", "makespan", "completion", "lateness"] = "auto"
    replan_queued: bool | Literal["auto"] = "auto"
    queue_move_gain: float = 0.01
    traffic: Literal["reactive", "planned", "pibt"] = "reactive"
    time_budget_s: float = 0.2
    retry_budget: int = 2
    host: str = "127.0.0.1"
    port: int = 8000
    dashboard: bool = True
    dashboard_host: str = "127.0.0.1"
    dashboard_port: int = 8080
    dashboard_rate_hz: float = 10.0
    dashboard_allow_remote: bool = False
    max_body_bytes: int = 64 * 1024
    max_page_size: int = 500
    event_retention: int = 100_000
    cors_origins: list[str] = Field(default_factory=list)
    rate_limit_per_s: float = 0.0
    access_log: bool = True
    max_open_tasks: int = 10_000
    max_batch: int = 200
    webhooks: bool = True
    webhook_allow_private: bool = False
    webhook_allowed_networks: Annotated[list[str], NoDecode] = Field(
        default_factory=list
    )
    webhook_timeout_s: float = 5.0
    webhook_max_attempts: int = 10
    webhook_retry_base_s: float = 2.0
    webhook_retry_max_s: float = 600.0
    lease_ttl_s: float = 5.0
    lease_renew_s: float = 1.0
    mqtt_url: str | None = Field(default=None, repr=False)
    mqtt_username: str | None = Field(default=None, repr=False)
    mqtt_password: str | None = Field(default=None, repr=False)
    vda5050_interface: str = "uagv"
    vda5050_version: Literal["2.0.0", "2.1.0"] = "2.1.0"
    vda5050_map_id: str | None = None  # None: the scenario's name
    vda5050_station_type: str = "floor"
    vda5050_load_type: str = "EPAL"
    vda5050_base_nodes: int = 3  # nodes released ahead of the vehicle

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return json.loads(value) if value.strip() else []
        return value

    @field_validator("webhook_allowed_networks", mode="before")
    @classmethod
    def _split_networks(cls, value: object) -> object:
        if isinstance(value, str):  # the environment: a JSON list or "a, b"
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [x.strip() for x in text.split(",") if x.strip()]
        return value

    @field_validator("webhook_allowed_networks", mode="after")
    @classmethod
    def _networks(cls, value: list[str]) -> list[str]:
        Destinations.parse(value)
        return value

    def webhook_destinations(self) -> Destinations:
        """The private webhook destinations these settings allow."""
        return Destinations.parse(
            self.webhook_allowed_networks, self.webhook_allow_private
        )

    @field_validator(
        "speed",
        "control_rate_hz",
        "batch_period_s",
        "time_budget_s",
        "webhook_timeout_s",
        "webhook_retry_base_s",
        "webhook_retry_max_s",
        "lease_ttl_s",
        "lease_renew_s",
        mode="after",
    )
    @classmethod
    def _positive(cls, value: float) -> float:
        if not (math.isfinite(value) and value >= 0):
            raise ValueError("must be a finite number >= 0")
        return value

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.control_rate_hz <= 0:
            raise ValueError("control_rate_hz: must be > 0")
        if not 0 <= self.urgent_threshold <= 101:
            raise ValueError("urgent_threshold: must be between 0 and 101")
        if not self.dashboard_rate_hz > 0:
            raise ValueError("dashboard_rate_hz: must be > 0")
        if not (math.isfinite(self.snapshot_rate_hz) and self.snapshot_rate_hz > 0):
            raise ValueError("snapshot_rate_hz: must be a finite number > 0")
        if (
            self.dashboard
            and not _loopback(self.dashboard_host)
            and not self.dashboard_allow_remote
        ):
            raise ValueError(
                f"dashboard_host: {self.dashboard_host!r} is not a loopback address; "
                "the dashboard has no authentication, so it stays local unless "
                "DISPATCHER_DASHBOARD_ALLOW_REMOTE=true (or use an SSH tunnel)"
            )
        if self.api_key is not None and len(self.api_key) < 16:
            raise ValueError("api_key: must be at least 16 characters")
        if self.speed > MAX_SPEED:
            raise ValueError(
                f"speed: at most {MAX_SPEED:g} (the runtime ticks at most that many "
                "times real time)"
            )
        for name in ("port", "dashboard_port"):
            port = getattr(self, name)
            if not 1 <= port <= 65535:
                raise ValueError(f"{name}: {port} is not a TCP port (1 to 65535)")
        if self.dashboard and self.port == self.dashboard_port:
            raise ValueError(
                f"dashboard_port: {self.dashboard_port} is the API's port too"
            )
        for name in ("max_open_tasks", "max_batch", "webhook_max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be at least 1")
        if not 0 <= self.queue_move_gain < 1:
            raise ValueError("queue_move_gain: must be at least 0 and below 1")
        if not 0 < self.lease_renew_s < self.lease_ttl_s:
            raise ValueError(
                f"lease_renew_s: {self.lease_renew_s:g} must be above 0 and below "
                f"lease_ttl_s ({self.lease_ttl_s:g}), or the lease lapses between "
                "renewals"
            )
        if self.mqtt_url is not None:
            mqtt_endpoint(self.mqtt_url)
        for name in ("vda5050_interface", "vda5050_map_id"):
            value = getattr(self, name)
            if value is not None and (not value or set(value) & set("/$+#")):
                raise ValueError(
                    f"{name}: {value!r} must be one MQTT topic level "
                    "(not empty, no / $ + #)"
                )
        if self.vda5050_base_nodes < 2:
            raise ValueError("vda5050_base_nodes: must be at least 2")
        if not self.database_url.startswith(("sqlite", "postgresql")):
            raise ValueError(
                f"database_url: {self.database_url.split(':', 1)[0]!r} is not a "
                "supported database (sqlite:///FILE or postgresql://...)"
            )
        return self

    def mqtt(self) -> MqttEndpoint | None:
        """The broker to reach VDA 5050 vehicles on (None: no broker set); user
        and password from the URL, else from their own settings."""
        if self.mqtt_url is None:
            return None
        ep = mqtt_endpoint(self.mqtt_url)
        return ep._replace(
            username=ep.username or self.mqtt_username,
            password=ep.password or self.mqtt_password,
        )

    def keys(self) -> list[tuple[str, Role]]:
        """``(sha256, role)`` of every configured key."""
        out: list[tuple[str, Role]] = [(k.digest, k.role) for k in self.api_keys]
        if self.api_key is not None:
            out.append((hash_key(self.api_key), "operator"))
        return out
