"""Drainage valve switched by a coil of a Modbus relay module (FC05), read back after every write."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from drivers.errors import DeviceStateError
from drivers.modbus import ModbusDevice

__all__ = ["Valve", "ModbusValve"]


@runtime_checkable
class Valve(Protocol):
    """What the service may ask of a valve."""

    def open(self) -> None: ...
    def close(self) -> None: ...
    def state(self) -> bool: ...  # True when open


class ModbusValve:
    """``point`` is the relay's coil; ``open_when_energised`` is False for a normally-open valve."""

    def __init__(self, device: ModbusDevice, point: str, open_when_energised: bool = True) -> None:
        p = device.map.point(point)
        if p.table != "coil" or not p.writable:
            raise ValueError(f"{device.name}: point {point!r} of map {device.map.name!r} "
                             f"is not a writable coil")
        self.device = device
        self.point = point
        self.open_when_energised = open_when_energised

    @property
    def name(self) -> str:
        return self.device.name

    def open(self) -> None:
        self._set(True)

    def close(self) -> None:
        self._set(False)

    def state(self) -> bool:
        return bool(self.device.read_one(self.point)) == self.open_when_energised

    def _set(self, is_open: bool) -> None:
        coil = is_open == self.open_when_energised
        self.device.write(self.point, coil)
        if self.state() != is_open:
            word = "open" if is_open else "closed"
            raise DeviceStateError(self.device.name, self.device.port,
                                   f"commanded {word} (coil {self.point} = {int(coil)}) but the "
                                   f"coil reads back {int(not coil)}")
