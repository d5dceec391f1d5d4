"""Generic Modbus client: any device described by a register map, over RTU (serial) or TCP.

A ``RegisterMap`` (shipped in ``drivers/maps/*.toml``) lists a device's points: table (holding,
input, coil, discrete), address as printed in the manual, type (int16, uint16, int32, uint32,
float32, bool), word and byte order, scale and unit. ``ModbusDevice`` reads and writes points by
name, in the product's units (kPa, mm³, degrees; see ``drivers.units``), merging points into one
request when only other points of the map lie between them. ``ModbusLink`` is one serial line
or TCP endpoint, shared by every device on it (an RS-485 bus carries several unit ids).

Byte order: Modbus sends each register high byte first (``byte_order = "big"``); 32-bit values
are two registers, high word first (``word_order = "big"``, "ABCD") unless the map says otherwise
("CDAB" is ``word_order = "little"``; "BADC" is ``byte_order = "little"``).
"""
from __future__ import annotations

import os
import select
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import serial
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from drivers import units
from drivers.backoff import Backoff
from drivers.errors import DeviceConnectionError, DeviceRejected, DeviceReplyError, DeviceTimeout

MAPS_DIR = Path(__file__).parent / "maps"

__all__ = ["RegisterPoint", "RegisterMap", "ModbusLinkSettings", "ModbusLink", "ModbusDevice",
           "decode_registers", "encode_registers", "MAPS_DIR"]

Table = Literal["holding", "input", "coil", "discrete"]
PointType = Literal["int16", "uint16", "int32", "uint32", "float32", "bool"]
Order = Literal["big", "little"]

_STRUCT = {"int16": "h", "uint16": "H", "int32": "i", "uint32": "I", "float32": "f"}
_N_REGS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2, "bool": 1}
_MAX_SPAN = {"holding": 125, "input": 125, "coil": 2000, "discrete": 2000}
EXCEPTION_NAMES = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                   4: "server device failure", 5: "acknowledge", 6: "server device busy",
                   8: "memory parity error", 10: "gateway path unavailable",
                   11: "gateway target failed to respond"}


@dataclass(frozen=True)
class RegisterPoint:
    name: str
    table: Table
    address: int                       # as in the device manual; see RegisterMap.address_offset
    type: PointType = "uint16"
    unit: str = "1"
    scale: float = 1.0                 # register value × scale = value in ``unit``
    writable: bool = False
    word_order: Order | None = None    # None: the map's
    byte_order: Order | None = None

    def __post_init__(self) -> None:
        bits = self.table in ("coil", "discrete")
        if bits != (self.type == "bool"):
            raise ValueError(f"point {self.name!r}: type {self.type!r} does not fit table "
                             f"{self.table!r} (coils and discrete inputs are bool, registers are not)")
        if self.writable and self.table not in ("holding", "coil"):
            raise ValueError(f"point {self.name!r}: only holding registers and coils can be written")
        if self.scale == 0:
            raise ValueError(f"point {self.name!r}: scale must not be 0")
        units.quantity(self.unit)

    @property
    def count(self) -> int:
        return _N_REGS[self.type]


@dataclass(frozen=True)
class RegisterMap:
    name: str
    points: tuple[RegisterPoint, ...]
    description: str = ""
    address_offset: int = 0            # added to every manual address: -1 for 1-based manuals
    word_order: Order = "big"
    byte_order: Order = "big"
    status_flags: tuple[str, ...] = () # names of the bits of the point "status", bit 0 first
    max_gap: int = 0                   # unused registers a request may read through to merge two
                                       # points (0: only neighbours; many devices refuse undefined ones)

    def __post_init__(self) -> None:
        names = [p.name for p in self.points]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"map {self.name!r}: point names repeated: {sorted(dup)}")
        for p in self.points:
            if self.wire_address(p) < 0:
                raise ValueError(f"map {self.name!r}: point {p.name!r} address {p.address} "
                                 f"+ offset {self.address_offset} is negative")
        for table in ("holding", "input", "coil", "discrete"):
            spans = sorted((self.wire_address(p), p.count, p.name) for p in self.points
                           if p.table == table)
            for (a0, n0, name0), (a1, _, name1) in zip(spans, spans[1:]):
                if a1 < a0 + n0:
                    raise ValueError(f"map {self.name!r}: points {name0!r} and {name1!r} "
                                     f"overlap in the {table} table")

    def point(self, name: str) -> RegisterPoint:
        for p in self.points:
            if p.name == name:
                return p
        raise KeyError(f"map {self.name!r} has no point {name!r} "
                       f"(it has: {', '.join(p.name for p in self.points)})")

    def wire_address(self, p: RegisterPoint) -> int:
        return p.address + self.address_offset


def decode_registers(regs: list[int], type_: str, word_order: str = "big",
                     byte_order: str = "big") -> float:
    """Registers (as received, in address order) → number."""
    words = list(regs) if word_order == "big" else list(reversed(regs))
    raw = b"".join(w.to_bytes(2, "big") if byte_order == "big" else w.to_bytes(2, "little")
                   for w in words)
    return struct.unpack(">" + _STRUCT[type_], raw)[0]


def encode_registers(value: float, type_: str, word_order: str = "big",
                     byte_order: str = "big") -> list[int]:
    """Number → registers in address order (``struct.error`` when it does not fit)."""
    raw = struct.pack(">" + _STRUCT[type_], value)
    words = [int.from_bytes(raw[i:i + 2], "big" if byte_order == "big" else "little")
             for i in range(0, len(raw), 2)]
    return words if word_order == "big" else list(reversed(words))


@dataclass(frozen=True)
class ModbusLinkSettings:
    transport: Literal["tcp", "rtu"]
    name: str = "modbus"           # how the rig file refers to this link
    host: str = ""                 # tcp
    tcp_port: int = 502            # tcp
    serial_port: str = ""          # rtu: the serial device path
    baudrate: int = 19200          # rtu
    parity: Literal["N", "E", "O"] = "N"
    bytesize: Literal[7, 8] = 8
    stopbits: Literal[1, 2] = 1
    timeout_s: float = 0.5         # per request attempt
    retries: int = 1               # a request without a valid reply is sent again this many times
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 5.0

    def __post_init__(self) -> None:
        if self.transport == "tcp" and not self.host:
            raise ValueError("a tcp link needs host")
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("an rtu link needs serial_port")
        if self.timeout_s <= 0 or self.retries < 0:
            raise ValueError("timeout_s must be > 0 and retries >= 0")

    @property
    def label(self) -> str:
        if self.transport == "tcp":
            return f"modbus tcp {self.host}:{self.tcp_port}"
        return f"modbus rtu {self.serial_port}"


class ModbusLink:
    """One Modbus line or endpoint; thread-safe; reconnects with back-off.

    Each request is sent at most ``1 + retries`` times (pymodbus's own retries are off, so that
    what happens between attempts is ours). Raw traffic is recorded per attempt so that every
    error can show the bytes that came back. RTU frames carry no transaction id: after an
    attempt without a valid reply, the next request first listens for ``timeout_s`` and throws
    away what arrives, so that a late reply is not taken as the answer to the next request (one
    later than twice the timeout still could be). TCP replies carry the request's transaction
    id, and pymodbus skips the ones that do not match.
    """

    def __init__(self, settings: ModbusLinkSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._backoff = Backoff(settings.backoff_initial_s, settings.backoff_max_s)
        self._rx = b""
        self._client: ModbusTcpClient | ModbusSerialClient | None = None
        self._late_reply_possible = False

    @property
    def port(self) -> str:
        return self.settings.label

    def close(self) -> None:
        with self._lock:
            self._drop()

    # --- requests: value lists in, value lists out --------------------------------------------
    def read(self, device: str, unit_id: int, table: Table, address: int, count: int) -> list:
        what = f"read {table} {address}..{address + count - 1}"
        fn = {"holding": "read_holding_registers", "input": "read_input_registers",
              "coil": "read_coils", "discrete": "read_discrete_inputs"}[table]
        rr = self._execute(device, unit_id, what,
                           lambda c: getattr(c, fn)(address, count=count, device_id=unit_id))
        values = list(rr.bits[:count]) if table in ("coil", "discrete") else list(rr.registers)
        if len(values) != count:
            raise DeviceReplyError(device, self.port, f"{what}: reply holds {len(values)} values",
                                   self._rx)
        return values

    def write_registers(self, device: str, unit_id: int, address: int, values: list[int]) -> None:
        what = f"write holding {address}..{address + len(values) - 1}"
        if len(values) == 1:   # FC06, which every device supports
            self._execute(device, unit_id, what,
                          lambda c: c.write_register(address, values[0], device_id=unit_id))
        else:                  # FC16
            self._execute(device, unit_id, what,
                          lambda c: c.write_registers(address, values, device_id=unit_id))

    def write_coil(self, device: str, unit_id: int, address: int, value: bool) -> None:
        self._execute(device, unit_id, f"write coil {address} = {int(value)}",
                      lambda c: c.write_coil(address, value, device_id=unit_id))

    # --- engine ------------------------------------------------------------------------------
    def _execute(self, device: str, unit_id: int, what: str, call: Callable):
        port = f"{self.port} unit {unit_id}"
        s = self.settings
        attempts = 1 + s.retries
        with self._lock:
            reopened = False   # a broken link is reopened once at once; then back-off
            failed = 0
            while True:
                client = self._connected(device, port)
                if self._late_reply_possible:
                    self._discard_late_reply(client)
                    client = self._connected(device, port)
                self._rx = b""
                try:
                    rr = call(client)
                except ConnectionException as exc:
                    self._drop()
                    if not reopened:
                        reopened = True
                        continue
                    cause = f"link broke during {what} ({exc})"
                    self._backoff.failed(cause)
                    raise DeviceConnectionError(device, port, cause, self._rx) from exc
                except ModbusIOException as exc:
                    # silence, junk, or a frame for someone else: the device may still be talking
                    self._late_reply_possible = s.transport == "rtu"
                    failed += 1
                    if failed < attempts:
                        continue
                    n = f"{attempts} attempt{'s' if attempts > 1 else ''}"
                    if self._rx:
                        raise DeviceReplyError(device, port, f"garbled reply to {what}: no valid "
                                               f"Modbus frame within {s.timeout_s} s ({n})",
                                               self._rx) from exc
                    raise DeviceTimeout(device, port, f"no reply to {what} within "
                                        f"{s.timeout_s} s ({n})", self._rx) from exc
                except ModbusException as exc:
                    raise DeviceReplyError(device, port, f"{what}: {exc}", self._rx) from exc
                if rr.isError():
                    code = getattr(rr, "exception_code", 0)
                    raise DeviceRejected(device, port, f"exception response {code} "
                                         f"({EXCEPTION_NAMES.get(code, 'unknown')}) to {what}",
                                         self._rx)
                return rr

    def _discard_late_reply(self, client: ModbusTcpClient | ModbusSerialClient) -> None:
        """Give a late RTU reply ``timeout_s`` more to arrive, and throw it away."""
        self._late_reply_possible = False
        port = getattr(client, "socket", None)
        if port is None:
            return
        end = time.monotonic() + self.settings.timeout_s
        try:
            while (remaining := end - time.monotonic()) > 0:
                ready, _, _ = select.select([port.fileno()], [], [], remaining)
                if ready:
                    port.read(max(1, port.in_waiting))
        except (OSError, ValueError, serial.SerialException):
            self._drop()   # unplugged meanwhile: the request reconnects (or says why it cannot)

    def _connected(self, device: str, port: str) -> ModbusTcpClient | ModbusSerialClient:
        if self._client is not None:
            return self._client
        if not self._backoff.ready():
            raise DeviceConnectionError(device, port, self._backoff.refusal())
        s = self.settings
        common = dict(timeout=s.timeout_s, retries=0, trace_packet=self._trace)
        if s.transport == "tcp":
            client = ModbusTcpClient(s.host, port=s.tcp_port, **common)
        else:
            client = ModbusSerialClient(s.serial_port, baudrate=s.baudrate, parity=s.parity,
                                        bytesize=s.bytesize, stopbits=s.stopbits, **common)
        if not client.connect():
            client.close()
            # pymodbus logs the reason and returns False; name the commonest one ourselves
            missing = s.transport == "rtu" and not os.path.exists(s.serial_port)
            self._backoff.failed("cannot connect" + (": no such serial port" if missing else ""))
            raise DeviceConnectionError(device, port, f"{self._backoff.last_error} (next "
                                        f"attempt in {self._backoff.wait_s():.2f} s)")
        self._backoff.succeeded()
        self._client = client
        self._late_reply_possible = False   # a fresh connection holds no old replies
        return client

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            self._rx = data  # pymodbus passes its whole receive buffer so far
        return data

    def _drop(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None


class ModbusDevice:
    """One unit id on a link, read and written by point name in the product's units."""

    def __init__(self, link: ModbusLink, register_map: RegisterMap, unit_id: int,
                 name: str) -> None:
        if not 0 <= unit_id <= 247:
            raise ValueError(f"{name}: unit id {unit_id} is outside 0..247")
        self.link = link
        self.map = register_map
        self.unit_id = unit_id
        self.name = name

    @property
    def port(self) -> str:
        return f"{self.link.port} unit {self.unit_id}"

    def read(self, *names: str) -> dict[str, float | bool]:
        out: dict[str, float | bool] = {}
        for table, start, count, members in self.spans(*names):
            values = self.link.read(self.name, self.unit_id, table, start, count)
            for p in members:
                i = self.map.wire_address(p) - start
                out[p.name] = self._decode(p, values[i:i + p.count])
        return out

    def read_one(self, name: str) -> float | bool:
        return self.read(name)[name]

    def write(self, name: str, value: float | bool) -> None:
        p = self.map.point(name)
        if not p.writable:
            raise ValueError(f"{self.name}: point {name!r} of map {self.map.name!r} is read-only")
        address = self.map.wire_address(p)
        if p.table == "coil":
            self.link.write_coil(self.name, self.unit_id, address, bool(value))
            return
        self.link.write_registers(self.name, self.unit_id, address, self._encode(p, float(value)))

    # --- conversion ---------------------------------------------------------------------------
    def _orders(self, p: RegisterPoint) -> tuple[str, str]:
        return p.word_order or self.map.word_order, p.byte_order or self.map.byte_order

    def _decode(self, p: RegisterPoint, values: list) -> float | bool:
        if p.type == "bool":
            return bool(values[0])
        raw = decode_registers(values, p.type, *self._orders(p))
        return units.to_base(raw * p.scale, p.unit)

    def _encode(self, p: RegisterPoint, value: float) -> list[int]:
        raw = units.from_base(value, p.unit) / p.scale
        if p.type != "float32":
            raw = round(raw)
        try:
            return encode_registers(raw, p.type, *self._orders(p))
        except struct.error:
            raise ValueError(f"{self.name}: {value} for point {p.name!r} is {raw} in the device's "
                             f"counts, which does not fit a {p.type}") from None

    def spans(self, *names: str) -> list[tuple[str, int, int, list[RegisterPoint]]]:
        """The requests that read ``names``: (table, start, count, points), as few as can be.

        Two points share a request when the registers between them are other points of the map
        (a device serves those) or no more than the map's ``max_gap`` undefined ones."""
        points = [self.map.point(n) for n in names]
        spans: list[tuple[str, int, int, list[RegisterPoint]]] = []
        key = lambda p: (p.table, self.map.wire_address(p))  # noqa: E731
        for p in sorted(set(points), key=key):
            a = self.map.wire_address(p)
            if spans:
                table, start, count, members = spans[-1]
                end = a + p.count
                if (table == p.table and self._undefined(table, start + count, a) <= self.map.max_gap
                        and end - start <= _MAX_SPAN[table]):
                    spans[-1] = (table, start, max(count, end - start), members + [p])
                    continue
            spans.append((p.table, a, p.count, [p]))
        return spans

    def _undefined(self, table: str, first: int, stop: int) -> int:
        """How many wire addresses in first..stop-1 of ``table`` no point of the map covers."""
        covered = {r for p in self.map.points if p.table == table
                   for r in range(self.map.wire_address(p), self.map.wire_address(p) + p.count)}
        return sum(1 for r in range(first, stop) if r not in covered)
