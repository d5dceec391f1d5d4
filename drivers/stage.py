"""Rotary camera stage over Modbus: move to an angle, wait until in position, report position.

The map needs ``target`` (angle, writable), ``position`` (angle) and ``status`` with an
``in_position`` flag (and optionally ``fault``). In position means the flag is set *and* the
position is within ``tolerance_deg`` of the target just written: right after a move command a
controller may still show the flag from the previous station.
"""
from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

from drivers import units
from drivers.errors import DeviceStateError, DeviceTimeout
from drivers.modbus import ModbusDevice

__all__ = ["RotaryStage", "ModbusRotaryStage"]


@runtime_checkable
class RotaryStage(Protocol):
    """What the service may ask of a rotary stage."""

    def move_to(self, angle_deg: float) -> None: ...
    def wait_in_position(self, timeout_s: float) -> float: ...  # returns the position, degrees
    def position_deg(self) -> float: ...


class ModbusRotaryStage:
    def __init__(self, device: ModbusDevice, tolerance_deg: float = 0.05, poll_s: float = 0.02) -> None:
        m = device.map
        try:
            for name in ("target", "position"):
                units.check_unit(m.point(name).unit, "angle")
            m.point("status")
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{device.name}: map {m.name!r} cannot serve a rotary stage: {exc}") from None
        if "in_position" not in m.status_flags:
            raise ValueError(f"{device.name}: map {m.name!r} has no 'in_position' status flag")
        self.device = device
        self.tolerance_deg = tolerance_deg
        self.poll_s = poll_s
        self._target: float | None = None

    @property
    def name(self) -> str:
        return self.device.name

    def move_to(self, angle_deg: float) -> None:
        self.device.write("target", angle_deg)
        back = float(self.device.read_one("target"))
        if abs(back - angle_deg) > self.tolerance_deg:
            raise DeviceStateError(self.device.name, self.device.port,
                                   f"target set to {angle_deg}° but reads back {back}°")
        self._target = angle_deg

    def position_deg(self) -> float:
        return float(self.device.read_one("position"))

    def in_position(self) -> bool:
        v = self.device.read("position", "status", "target")
        flags = self.device.map.status_flags
        word = int(v["status"])
        if "fault" in flags and word >> flags.index("fault") & 1:
            raise DeviceStateError(self.device.name, self.device.port,
                                   f"stage reports a fault (status 0x{word:04x}) at {v['position']}°")
        target = self._target if self._target is not None else float(v["target"])
        return bool(word >> flags.index("in_position") & 1) and \
            abs(float(v["position"]) - target) <= self.tolerance_deg

    def wait_in_position(self, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while True:
            if self.in_position():
                return self.position_deg()
            if time.monotonic() >= deadline:
                raise DeviceTimeout(self.device.name, self.device.port,
                                    f"not in position after {timeout_s} s: at "
                                    f"{self.position_deg():.2f}°, target {self._target}°")
            time.sleep(self.poll_s)

    def goto(self, angle_deg: float, timeout_s: float) -> float:
        self.move_to(angle_deg)
        return self.wait_in_position(timeout_s)
