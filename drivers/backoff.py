"""Reconnect back-off shared by the serial and Modbus links.

A link that fails to connect (or breaks) is not retried on every call: the next attempt waits
``initial_s``, then twice that, up to ``max_s``. Calls made while waiting fail at once with a
``DeviceConnectionError`` that says when the next attempt is due, so a poll loop never stalls on
a dead port. A successful connect resets the delay.
"""
from __future__ import annotations

import time


class Backoff:
    def __init__(self, initial_s: float = 0.05, max_s: float = 5.0) -> None:
        if initial_s <= 0 or max_s < initial_s:
            raise ValueError(f"back-off {initial_s}..{max_s} s: expected 0 < initial <= max")
        self.initial_s = initial_s
        self.max_s = max_s
        self._delay_s = 0.0
        self._next_try = 0.0

    def ready(self) -> bool:
        """True when a connection attempt may be made now."""
        return time.monotonic() >= self._next_try

    def wait_s(self) -> float:
        """Seconds until the next attempt is allowed (0 when allowed now)."""
        return max(0.0, self._next_try - time.monotonic())

    def failed(self) -> None:
        """Record a failed attempt (or a broken link): push the next attempt out."""
        self._delay_s = self.initial_s if self._delay_s == 0 else min(self._delay_s * 2, self.max_s)
        self._next_try = time.monotonic() + self._delay_s

    def succeeded(self) -> None:
        self._delay_s = 0.0
        self._next_try = 0.0
