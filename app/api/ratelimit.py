"""Requests per key: a token bucket each, on a clock that tests can hold still."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["RateLimiter"]


class RateLimiter:
    """``per_s`` requests a second per key, in bursts of up to that many; ``clock``
    (seconds, monotonic) is :func:`time.monotonic` unless a test gives its own."""

    def __init__(
        self, per_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.per_s = float(per_s)
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str) -> bool:
        """Spend one token of ``key``'s bucket; False (nothing spent) when empty.
        Always True when the limit is off (``per_s`` 0)."""
        if self.per_s <= 0:
            return True
        with self._lock:
            now = self.clock()
            tokens, last = self._buckets.get(key, (self.per_s, now))
            tokens = min(self.per_s, tokens + (now - last) * self.per_s)
            ok = tokens >= 1.0
            self._buckets[key] = (tokens - 1.0 if ok else tokens, now)
            return ok
