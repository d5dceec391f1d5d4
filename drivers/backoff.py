"""Reconnect back-off shared by the serial and Modbus links and the cameras.

A link that fails to connect (or breaks) is not retried on every call: the next attempt waits
``initial_s``, then twice that, up to ``max_s``. Calls made while waiting fail at once with a
``DeviceConnectionError`` that says when the next attempt is due and why the last one failed
(``refusal()``), so a poll loop never stalls on a dead port and every device on a dead shared
link reports the real cause, not only the first one to try. A successful connect resets it.
"""
from __future__ import annotations

import time


class Backoff:
    def __init__(self, initial_s: float = 0.05, max_s: float = 5.0) -> None:
        if initial_s <= 0 or max_s < initial_s:
            raise ValueError(f"back-off {initial_s}..{max_s} s: expected 0 < initial <= max")
        self.initial_s = initial_s
        self.max_s = max_s
        self.last_error = ""    # why the last attempt failed ("" when it did not)
        self._delay_s = 0.0
        self._next_try = 0.0

    def ready(self) -> bool:
        """True when a connection attempt may be made now."""
        return time.monotonic() >= self._next_try

    def wait_s(self) -> float:
        """Seconds until the next attempt is allowed (0 when allowed now)."""
        return max(0.0, self._next_try - time.monotonic())

    def failed(self, cause: str = "") -> None:
        """Record a failed attempt (or a broken link) and why: push the next attempt out."""
        self._delay_s = self.initial_s if self._delay_s == 0 else min(self._delay_s * 2, self.max_s)
        self._next_try = time.monotonic() + self._delay_s
        if cause:
            self.last_error = cause

    def succeeded(self) -> None:
        self._delay_s = 0.0
        self._next_try = 0.0
        self.last_error = ""

    def refusal(self, state: str = "not connected") -> str:
        """What to say to a call made while waiting, e.g. "not connected (last error: cannot
        connect: no such serial port); next attempt in 0.05 s"."""
        cause = f" (last error: {self.last_error})" if self.last_error else ""
        return f"{state}{cause}; next attempt in {self.wait_s():.2f} s"
