"""Pressure/volume controllers (cell, back pressure with its burette, pore-air) over Modbus.

A controller is a ``ModbusDevice`` whose register map has the points ``pressure`` (a pressure),
``target`` (a pressure, writable), ``volume`` (a volume) and optionally ``status`` (bits named by
the map's ``status_flags``). For the back-pressure controller the volume is the burette: water
into the specimen is negative, water out (drainage) positive, as the controller reports it.

A reading is what the service polls, so it costs as few requests as the map allows: pressure,
volume and status (one request on the shipped maps). The target is not re-read on every poll
(it is a setpoint, and on the float32 map a second request): it is the value read back when it
was set, or read once at the first reading; ``read_target()`` reads it afresh. When the map puts
the target among the readings it comes free with them and is always fresh.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from drivers import units
from drivers.errors import DeviceStateError
from drivers.modbus import ModbusDevice

__all__ = ["PressureController", "ControllerReading", "ModbusPressureController"]


@dataclass(frozen=True)
class ControllerReading:
    pressure_kPa: float
    volume_mm3: float
    target_kPa: float        # as last read back (see the module docstring)
    status: tuple[str, ...]  # the status flags that are set, e.g. ("at_target",)


@runtime_checkable
class PressureController(Protocol):
    """What the service may ask of a pressure/volume controller."""

    def read(self) -> ControllerReading: ...
    def set_pressure(self, kPa: float) -> None: ...


_REQUIRED = {"pressure": "pressure", "target": "pressure", "volume": "volume"}


class ModbusPressureController:
    def __init__(self, device: ModbusDevice) -> None:
        m = device.map
        for name, quantity in _REQUIRED.items():
            try:
                p = m.point(name)
                units.check_unit(p.unit, quantity)
            except (KeyError, ValueError) as exc:
                raise ValueError(f"{device.name}: map {m.name!r} cannot serve a pressure "
                                 f"controller: {exc}") from None
        if not m.point("target").writable:
            raise ValueError(f"{device.name}: map {m.name!r}: point 'target' must be writable")
        self.device = device
        self._has_status = any(p.name == "status" for p in m.points)
        measured = ("pressure", "volume") + (("status",) if self._has_status else ())
        target_is_free = len(device.spans(*measured, "target")) == len(device.spans(*measured))
        self._names = measured + (("target",) if target_is_free else ())
        self._target: float | None = None

    @property
    def name(self) -> str:
        return self.device.name

    def read(self) -> ControllerReading:
        v = self.device.read(*self._names)
        if "target" in v:
            self._target = float(v["target"])
        target = self._target if self._target is not None else self.read_target()
        return ControllerReading(pressure_kPa=float(v["pressure"]), volume_mm3=float(v["volume"]),
                                 target_kPa=target,
                                 status=self._flags(int(v["status"])) if self._has_status else ())

    def read_target(self) -> float:
        self._target = float(self.device.read_one("target"))
        return self._target

    def set_pressure(self, kPa: float) -> None:
        """Write the target, then read it back (a device may clamp or ignore a write)."""
        self._target = None
        self.device.write("target", kPa)
        back = self.read_target()
        p = self.device.map.point("target")
        # half a count for integer registers, float32 rounding otherwise
        tolerance = (abs(units.to_base(p.scale, p.unit)) / 2 + 1e-9 if p.type != "float32"
                     else 1e-6 * max(1.0, abs(kPa)))
        if abs(back - kPa) > tolerance:
            raise DeviceStateError(self.device.name, self.device.port,
                                   f"target set to {kPa} kPa but reads back {back} kPa")

    def _flags(self, word: int) -> tuple[str, ...]:
        return tuple(n for i, n in enumerate(self.device.map.status_flags) if word >> i & 1)
