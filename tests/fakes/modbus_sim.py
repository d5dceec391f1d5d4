"""Simulated Modbus devices: real pymodbus servers serving the shipped register maps.

``ModbusSim(world, units, transport="tcp")`` listens on 127.0.0.1 at an ephemeral port
(``tcp_port``); ``transport="rtu"`` serves an RS-485 bus on a virtual serial port (``path``): the
pymodbus serial server opens one pty and a bridge thread joins it to the pty the driver opens,
as a null-modem cable would. Several units (unit ids) share one server, as on a bus or gateway.

Values come from the world on every request; writes act on it: a controller's ``target`` sets
the channel's pressure target, a valve's coil opens or shuts drainage, a stage's ``target``
turns the stage. Register encoding here uses pymodbus's own ``convert_to_registers``, and units
this module's own table, not the driver's code, so the two are checked against each other.

Each connection (the bus, on RTU) is served one request at a time, in order, and every reply
carries its own request's unit and transaction id, as a device does. The RTU bridge keeps a
real line's time (``LinePacing``): bytes take 10 bit times each at ``baudrate``, a device starts
its reply ``turnaround_s`` after the request, and each frame is followed by 3.5 characters of
silence. TCP on loopback is not paced.

Faults honoured (``sim.faults``, per request): delay (seconds=: the reply is worked out when the
request arrives and sent late, so it carries the values of that moment), no_reply, garble,
exception (code=). ``drop_connections()`` closes every client connection (TCP) or pulls the
cable (RTU, ``plug()`` to reconnect); ``stop()`` / ``start()`` / ``restart()`` the server.
``connections`` counts the connections the server has accepted.
"""
from __future__ import annotations

import asyncio
import os
import select
import shutil
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Literal

from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.pdu import ExceptionResponse
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.simulator.simutils import SimUtils

from tests.fakes.faults import FaultPlan, LinePacing, OwnerCalls, VirtualSerialPort, garble

# a device unit -> the world's unit (world value = device value × factor), from the definitions
_INCH_MM = 25.4
_LBF_KN = 0.45359237 * 9.80665e-3          # pound-force: 1 lb mass under standard gravity
UNIT_TO_WORLD: dict[str, float] = {
    "mm": 1.0, "um": 1e-3, "m": 1e3, "in": _INCH_MM,                     # world: mm
    "kN": 1.0, "N": 1e-3, "lbf": _LBF_KN,                                # world: kN
    "kPa": 1.0, "Pa": 1e-3, "MPa": 1e3, "bar": 100.0,                    # world: kPa
    "psi": _LBF_KN / (_INCH_MM * 1e-3) ** 2,                             # kN/m² = kPa
    "mm3": 1.0, "ul": 1.0, "ml": 1e3, "cm3": 1e3,                        # world: mm³
    "mm/min": 1.0, "mm/s": 60.0, "in/min": _INCH_MM,                     # world: mm/min
    "deg": 1.0, "1": 1.0,
}
_DT = ModbusTcpClient.DATATYPE
_TYPES = {"int16": _DT.INT16, "uint16": _DT.UINT16, "int32": _DT.INT32, "uint32": _DT.UINT32,
          "float32": _DT.FLOAT32}
_TABLE_OF_FC = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 3: "holding", 6: "holding",
                16: "holding", 23: "holding", 4: "input"}


@dataclass
class SimUnit:
    """One simulated device on the server: ``role`` says what in the world it is."""

    unit_id: int
    register_map: object                       # drivers.modbus.RegisterMap (data only)
    role: Literal["controller", "valve", "stage"]
    channel: str = ""                          # controller: "cell", "back" or "air"
    coil: str = ""                             # valve: the coil point
    open_when_energised: bool = True
    stuck: bool = False                        # valve: a welded relay; writes acknowledged, ignored
    held: dict = field(default_factory=dict)   # values a device keeps itself (stage target)


def to_registers(value: float, type_: str, word_order: str, byte_order: str) -> list[int]:
    if type_ != "float32":
        value = int(round(value))
    regs = ModbusTcpClient.convert_to_registers(value, _TYPES[type_], word_order=word_order)
    if byte_order == "little":
        regs = [((r & 0xFF) << 8) | (r >> 8) for r in regs]
    return regs


def from_registers(regs: list[int], type_: str, word_order: str, byte_order: str) -> float:
    if byte_order == "little":
        regs = [((r & 0xFF) << 8) | (r >> 8) for r in regs]
    return ModbusTcpClient.convert_from_registers(regs, _TYPES[type_], word_order=word_order)


class _OneRequestAtATime(ServerRequestHandler):
    """A connection served as a device serves its line: one request at a time, in order.

    (pymodbus's own handler answers requests concurrently and takes the reply's ids from the
    latest request, so a held-back reply would go out after a later one, under its ids.)"""

    def __init__(self, owner, sim: "ModbusSim") -> None:
        super().__init__(owner, owner.trace_packet, owner.trace_pdu, owner.trace_connect)
        self._sim = sim
        self._requests: deque = deque()
        self._turn = asyncio.Lock()

    def callback_data(self, data: bytes, addr: tuple | None = None) -> int:
        used = super().callback_data(data, addr)   # schedules handle_later once per request
        if self.last_pdu:
            self._requests.append((self.last_pdu, self.last_addr))
        return used

    def handle_later(self) -> None:
        asyncio.run_coroutine_threadsafe(self._answer_next(), self.loop)

    async def _answer_next(self) -> None:
        async with self._turn:
            pdu, addr = self._requests.popleft()
            try:
                response = await pdu.datastore_update(self.server.context, pdu.dev_id)
            except NoSuchIdException:
                if self.server.ignore_missing_devices:
                    return   # nobody on the bus has that address: silence
                response = ExceptionResponse(pdu.function_code, ExcCodes.GATEWAY_NO_RESPONSE)
            except Exception:  # noqa: BLE001 — a device answers a failure with exception 4
                response = ExceptionResponse(pdu.function_code, ExcCodes.DEVICE_FAILURE)
            response.transaction_id = pdu.transaction_id
            response.dev_id = pdu.dev_id
            delay = self._sim.faults.take("delay")
            if delay is not None:   # the values were read above: a late reply is a stale one
                await asyncio.sleep(float(delay.get("seconds", 1.0)))
            self.server_send(response, addr)


class _DeviceLikeServer:
    sim: "ModbusSim"

    def callback_new_connection(self):
        return _OneRequestAtATime(self, self.sim)


class _TcpServer(_DeviceLikeServer, ModbusTcpServer):
    pass


class _SerialServer(_DeviceLikeServer, ModbusSerialServer):
    pass


class ModbusSim:
    def __init__(self, world, units: list[SimUnit], transport: Literal["tcp", "rtu"] = "tcp",
                 faults: FaultPlan | None = None, baudrate: int = 19200,
                 turnaround_s: float = 0.005) -> None:
        self.world = world
        self.units = {u.unit_id: u for u in units}
        self.transport = transport
        self.faults = faults or FaultPlan()
        self.pacing = LinePacing(baudrate, turnaround_s=turnaround_s, gap_chars=3.5)
        self.requests = 0
        self.connections = 0
        self.tcp_port = 0
        self._server = None
        self._loop = asyncio.new_event_loop()
        self._loop_thread = threading.Thread(target=self._loop.run_forever, daemon=True,
                                             name=f"modbus-sim {transport}")
        self._loop_thread.start()
        self._dir = tempfile.mkdtemp(prefix="photosoil-modbus-")
        if transport == "rtu":
            # the server's end and the driver's end, joined by a bridge thread
            self._server_side = VirtualSerialPort(Path(self._dir) / "server-side")
            self.port = VirtualSerialPort(Path(self._dir) / "ttyRS485")
            self._bridge_stop = threading.Event()
            self._calls = OwnerCalls("the RTU bridge")
            self._bridge = threading.Thread(target=self._run_bridge, daemon=True, name="rtu bridge")
            self._bridge.start()
        for u in units:
            if u.role == "stage":
                u.held.setdefault("target", world.stage_angle_deg())
        self.start()

    @property
    def path(self) -> str:
        return self.port.path

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._run(self._start())

    def stop(self) -> None:
        if self._server is not None:
            self._run(self._server.shutdown())
            self._server = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def drop_connections(self) -> None:
        """Close every open client connection (TCP) or pull the cable (RTU; ``plug()`` after).
        Returns once they are closed."""
        if self.transport == "rtu":
            self._calls.call(self.port.unplug)
            return

        async def close_all() -> None:
            for conn in list(self._server.active_connections.values()):
                conn.close()
        self._run(close_all())

    def plug(self) -> None:
        self._calls.call(self.port.plug)

    def close(self) -> None:
        if not self._loop.is_running():
            return
        self.stop()

        async def cancel_the_rest() -> None:   # e.g. a reply still held back by a delay
            rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in rest:
                t.cancel()
            await asyncio.gather(*rest, return_exceptions=True)
        self._run(cancel_the_rest())
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._loop_thread.join(timeout=5)
        self._loop.close()
        if self.transport == "rtu":
            self._bridge_stop.set()
            self._calls.wake()
            self._bridge.join(timeout=5)
            self._server_side.unplug()
            self.port.unplug()
            self._calls.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "ModbusSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self, coro, timeout: float = 10.0):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    async def _start(self) -> None:
        devices = [self._device(u) for u in self.units.values()]
        if self.transport == "tcp":
            server = _TcpServer(devices, address=("127.0.0.1", self.tcp_port),
                                trace_packet=self._trace, trace_connect=self._connected)
        else:
            self._server_side.flush_input()   # a device that was off heard nothing meanwhile
            server = _SerialServer(devices, port=self._server_side.path,
                                   baudrate=self.pacing.baudrate, ignore_missing_devices=True,
                                   trace_packet=self._trace, trace_connect=self._connected)
        server.sim = self
        await server.serve_forever(background=True)
        if self.transport == "tcp":
            self.tcp_port = server.transport.sockets[0].getsockname()[1]
        self._server = server

    # --- the datastore -------------------------------------------------------------------------
    def _device(self, unit: SimUnit) -> SimDevice:
        m = unit.register_map
        blocks = []
        for table in ("coil", "discrete", "holding", "input"):
            pts = [p for p in m.points if p.table == table]
            end = max((p.address + m.address_offset + p.count for p in pts), default=1)
            if table in ("coil", "discrete"):
                blocks.append([SimData(0, count=-(-end // 16) * 16, values=False, datatype=DataType.BITS)])
            else:
                blocks.append([SimData(0, count=end, values=0, datatype=DataType.REGISTERS)])
        return SimDevice(id=unit.unit_id, simdata=tuple(blocks), action=partial(self._action, unit))

    def _connected(self, connected: bool) -> None:
        if connected:
            self.connections += 1

    async def _action(self, unit: SimUnit, fc: int, start: int, address: int, count: int,
                      registers: list[int], set_values) -> ExcCodes | None:
        self.requests += 1
        exc = self.faults.take("exception")
        if exc is not None:
            return ExcCodes(int(exc.get("code", ExcCodes.DEVICE_FAILURE)))
        table = _TABLE_OF_FC[fc]
        m = unit.register_map
        if table in ("coil", "discrete"):
            bits = SimUtils.registersToBits(registers)
            if set_values is not None:
                for i, v in enumerate(set_values):
                    self._write_bit(unit, address + i, bool(v))
            for p in m.points:
                if p.table == table:
                    bits[p.address + m.address_offset - start * 16] = self._bit(unit, p)
            registers[:] = SimUtils.bitsToRegisters(bits)
            return None
        if set_values is not None:
            image = list(registers)
            image[address - start:address - start + len(set_values)] = list(set_values)
            for p in m.points:
                a = p.address + m.address_offset
                if p.table == table and address <= a and a + p.count <= address + len(set_values):
                    self._write_value(unit, p, self._decode(m, p, image[a - start:a - start + p.count]))
        for p in m.points:
            if p.table == table:
                a = p.address + m.address_offset - start
                registers[a:a + p.count] = self._encode(m, p, self._value(unit, p))
        return None

    def _orders(self, m, p) -> tuple[str, str]:
        return p.word_order or m.word_order, p.byte_order or m.byte_order

    def _encode(self, m, p, value: float) -> list[int]:
        return to_registers(value / UNIT_TO_WORLD[p.unit] / p.scale, p.type, *self._orders(m, p))

    def _decode(self, m, p, regs: list[int]) -> float:
        return from_registers(regs, p.type, *self._orders(m, p)) * p.scale * UNIT_TO_WORLD[p.unit]

    # --- the world behind the registers ----------------------------------------------------
    def _value(self, unit: SimUnit, p) -> float:
        w = self.world
        if unit.role == "controller":
            ch = unit.channel
            if p.name == "status":
                at_target = abs(w.pressure_kPa(ch) - w.pressure_target_kPa(ch)) < 0.5
                return 0b01 if at_target else 0b10
            return {"pressure": w.pressure_kPa, "target": w.pressure_target_kPa,
                    "volume": w.controller_volume_mm3}[p.name](ch)
        if unit.role == "stage":
            if p.name == "status":
                return 0b01 if w.stage_in_position() else 0b10
            return {"position": w.stage_angle_deg(), "target": unit.held["target"]}[p.name]
        return 0.0

    def _write_value(self, unit: SimUnit, p, value: float) -> None:
        if unit.role == "controller" and p.name == "target":
            self.world.set_pressure_target(unit.channel, value)
        elif unit.role == "stage" and p.name == "target":
            unit.held["target"] = value
            self.world.set_stage_target_deg(value)

    def _bit(self, unit: SimUnit, p) -> bool:
        if unit.role == "valve" and p.name == unit.coil:
            return self.world.valve_open() == unit.open_when_energised
        return bool(unit.held.get(p.name, False))

    def _write_bit(self, unit: SimUnit, wire_address: int, value: bool) -> None:
        m = unit.register_map
        for p in m.points:
            if p.table == "coil" and p.address + m.address_offset == wire_address:
                if unit.role == "valve" and p.name == unit.coil:
                    if unit.stuck:
                        return
                    self.world.set_valve_open(value == unit.open_when_energised)
                else:
                    unit.held[p.name] = value

    # --- faults on the wire --------------------------------------------------------------------
    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        if self.faults.take("no_reply") is not None:
            return b""
        if self.faults.take("garble") is not None:
            return garble(data)
        return data

    def _run_bridge(self) -> None:
        """Carry bytes between the server's pty and the driver's at the line's pace, like the
        RS-485 cable: half duplex, so one frame at a time in either direction."""
        pace = self.pacing
        deliveries: deque[tuple[float, bool, bytes]] = deque()  # (due, to the driver?, bytes)
        line_free = 0.0                     # when the next frame may start (after the gap)
        last: tuple[bool, float] | None = None  # the last chunk: (from the device?, its end)
        while not self._bridge_stop.is_set():
            a, b = self._server_side.master_fd, self.port.master_fd
            fds = [self._calls.wake_fd] + [fd for fd in (a, b) if fd is not None]
            timeout = 0.5 if not deliveries else max(0.0, deliveries[0][0] - time.monotonic())
            ready, _, _ = select.select(fds, [], [], timeout)
            if self._calls.wake_fd in ready:
                self._calls.run_pending()
                deliveries.clear()
                last = None
                continue
            now = time.monotonic()
            for src in ready:
                try:
                    data = os.read(src, 4096)
                except OSError:
                    continue
                from_device = src == a
                if last is not None and last[0] == from_device and now <= last[1]:
                    start = last[1]         # more of the frame still going out
                else:
                    start = max(now + (pace.turnaround_s if from_device else 0.0), line_free)
                end = start + pace.wire_s(len(data))
                line_free = end + pace.gap_s
                last = (from_device, end)
                # a device knows a request has ended only after the silence that follows it
                deliveries.append((end if from_device else line_free, from_device, data))
            now = time.monotonic()
            while deliveries and deliveries[0][0] <= now:
                _, to_driver, data = deliveries.popleft()
                dst = self.port.master_fd if to_driver else self._server_side.master_fd
                if dst is not None:
                    try:
                        os.write(dst, data)
                    except OSError:
                        pass
