"""The simulation clock: simulated seconds, advanced manually or faster than real time.

Every simulated device reads time from one ``SimClock`` so that the whole rig ages together.
``speed`` is simulated seconds per real second (3600 runs an hour a second; 1 is real time).
With ``speed=None`` the clock only moves when ``advance`` is called (deterministic tests).
"""
from __future__ import annotations

import threading
import time


class SimClock:
    def __init__(self, speed: float | None = None, start_s: float = 0.0) -> None:
        if speed is not None and speed <= 0:
            raise ValueError(f"clock speed {speed}: expected > 0 simulated s per real s, or None")
        self.speed = speed
        self._lock = threading.Lock()
        self._base_sim = float(start_s)
        self._base_real = time.monotonic()

    def now(self) -> float:
        """Simulated time in seconds since the start of the simulation."""
        with self._lock:
            if self.speed is None:
                return self._base_sim
            return self._base_sim + (time.monotonic() - self._base_real) * self.speed

    def advance(self, dt_s: float) -> float:
        """Move simulated time forward by ``dt_s`` (works in both modes); returns the new time."""
        if dt_s < 0:
            raise ValueError(f"cannot move the clock backwards by {dt_s} s")
        with self._lock:
            self._base_sim += dt_s
            return self._base_sim + (0.0 if self.speed is None else
                                     (time.monotonic() - self._base_real) * self.speed)

    def sleep(self, dt_s: float) -> None:
        """Wait ``dt_s`` simulated seconds: real sleep when running, an advance when manual."""
        if dt_s <= 0:
            return
        if self.speed is None:
            self.advance(dt_s)
        else:
            time.sleep(dt_s / self.speed)
