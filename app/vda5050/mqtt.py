"""One MQTT connection (paho-mqtt), for master control or for one vehicle.

paho runs its own thread: it connects in the background, reconnects with a
backoff of 1 s doubling to 30 s when the broker is down at start or later, and
calls ``on_message`` / ``on_status`` from that thread. Credentials are handed to
paho only, never logged.
"""

from __future__ import annotations

import json
import logging
import uuid
from collections.abc import Callable
from typing import Any

import paho.mqtt.client as mqtt

__all__ = ["Link"]

log = logging.getLogger("dispatcher.vda5050")


class Link:
    """A connection to the broker at ``host:port`` that keeps itself up."""

    def __init__(
        self,
        host: str,
        port: int,
        subscriptions: list[tuple[str, int]],
        on_message: Callable[[str, bytes], None],
        on_status: Callable[[bool], None] | None = None,
        tls: bool = False,
        username: str | None = None,
        password: str | None = None,
        client_id: str | None = None,
        will: tuple[str, dict[str, Any], int] | None = None,
    ) -> None:
        self.host, self.port = host, port
        self.subscriptions = subscriptions
        self.on_message = on_message
        self.on_status = on_status
        self.connected = False
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=client_id or f"dispatcher-{uuid.uuid4().hex[:12]}",
            protocol=mqtt.MQTTv311,
        )
        self.client.reconnect_delay_set(min_delay=1, max_delay=30)
        if tls:
            self.client.tls_set()
        if username is not None:
            self.client.username_pw_set(username, password)
        if will is not None:
            topic, body, qos = will
            self.client.will_set(topic, json.dumps(body), qos=qos, retain=True)
        self.client.on_connect = self._connected
        self.client.on_disconnect = self._disconnected
        self.client.on_message = self._message

    def start(self) -> None:
        """Connect in the background (the broker may be down: it keeps trying)."""
        self.client.connect_async(self.host, self.port, keepalive=15)
        self.client.loop_start()

    def stop(self) -> None:
        """Disconnect and stop paho's thread."""
        self.client.disconnect()
        self.client.loop_stop()

    def publish(
        self, topic: str, message: dict[str, Any], qos: int = 0, retain: bool = False
    ) -> bool:
        """Send ``message`` as JSON; False if there is no connection now."""
        if not self.connected:
            return False
        info = self.client.publish(
            topic, json.dumps(message, separators=(",", ":")), qos=qos, retain=retain
        )
        return info.rc == mqtt.MQTT_ERR_SUCCESS

    def _connected(
        self, client: Any, userdata: Any, flags: Any, rc: Any, props: Any
    ) -> None:
        if rc.is_failure:
            log.warning("MQTT broker %s:%s refused: %s", self.host, self.port, rc)
            return
        self.connected = True
        for topic, qos in self.subscriptions:
            client.subscribe(topic, qos=qos)
        log.info("MQTT connected to %s:%s", self.host, self.port)
        if self.on_status is not None:
            self.on_status(True)

    def _disconnected(
        self, client: Any, userdata: Any, flags: Any, rc: Any, props: Any
    ) -> None:
        was, self.connected = self.connected, False
        if was:
            level = logging.WARNING if rc.is_failure else logging.INFO
            log.log(
                level, "MQTT connection to %s:%s ended (%s)", self.host, self.port, rc
            )
            if self.on_status is not None:
                self.on_status(False)

    def _message(self, client: Any, userdata: Any, msg: Any) -> None:
        try:
            self.on_message(msg.topic, msg.payload)
        except Exception:  # paho's thread must live on
            log.exception("MQTT message on %s not handled", msg.topic)
