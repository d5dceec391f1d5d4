"""The register-map client, the controllers, the valve and the stage against real pymodbus
servers: TCP on 127.0.0.1 and RTU through a pty (paced at the line's baud rate).

Happy paths run with the timeouts of a real rig or longer (``HAPPY_TIMEOUT_S``): a loaded test
machine stalls the fakes, and a stall must not read as a silent device. Only the tests of
silence and lateness shorten them (``FAULT_TIMEOUT_S``)."""
from __future__ import annotations

import socket
import time
from dataclasses import replace

import pytest
from pymodbus.client import ModbusTcpClient

from drivers.controllers import ModbusPressureController
from drivers.errors import (DeviceConnectionError, DeviceRejected, DeviceReplyError,
                            DeviceStateError, DeviceTimeout)
from drivers.modbus import (MAPS_DIR, ModbusDevice, ModbusLink, ModbusLinkSettings, RegisterMap,
                            RegisterPoint, decode_registers, encode_registers)
from drivers.stage import ModbusRotaryStage
from drivers.valve import ModbusValve
from photosoil_lab.config import load_config
from tests.fakes.clock import SimClock
from tests.fakes.modbus_sim import ModbusSim, SimUnit
from tests.fakes.world import default_world

pytestmark = pytest.mark.timeout(30)

HAPPY_TIMEOUT_S = 2.0
FAULT_TIMEOUT_S = 0.25


def load_map(name: str) -> RegisterMap:
    return load_config(MAPS_DIR / f"{name}.toml", RegisterMap)


FLOAT_MAP = load_map("pressure-float32-abcd")
INT_MAP = load_map("pressure-int32-scaled")
RELAY_MAP = load_map("relay-module-coils")
STAGE_MAP = load_map("rotary-stage-int32")


def sim_units() -> list[SimUnit]:
    return [SimUnit(1, FLOAT_MAP, "controller", channel="cell"),
            SimUnit(2, INT_MAP, "controller", channel="back"),
            SimUnit(3, FLOAT_MAP, "controller", channel="air"),
            SimUnit(4, RELAY_MAP, "valve", coil="relay2"),
            SimUnit(5, STAGE_MAP, "stage")]


def link_to(sim: ModbusSim, timeout_s: float = HAPPY_TIMEOUT_S, retries: int = 1) -> ModbusLink:
    kw = {"timeout_s": timeout_s, "retries": retries}
    if sim.transport == "tcp":
        return ModbusLink(ModbusLinkSettings("tcp", host="127.0.0.1", tcp_port=sim.tcp_port, **kw))
    return ModbusLink(ModbusLinkSettings("rtu", serial_port=sim.path, baudrate=19200, **kw))


class Rig:
    def __init__(self, world, sim, link):
        self.world, self.sim, self.link = world, sim, link
        self.cell = ModbusPressureController(ModbusDevice(link, FLOAT_MAP, 1, "cell"))
        self.back = ModbusPressureController(ModbusDevice(link, INT_MAP, 2, "back"))
        self.air = ModbusPressureController(ModbusDevice(link, FLOAT_MAP, 3, "air"))
        self.valve = ModbusValve(ModbusDevice(link, RELAY_MAP, 4, "drain valve"), "relay2")
        self.stage = ModbusRotaryStage(ModbusDevice(link, STAGE_MAP, 5, "stage"))

    def relink(self, **kw) -> "Rig":
        """The same devices on a new link with other settings (e.g. a fault test's timeout)."""
        self.link.close()
        self.__init__(self.world, self.sim, link_to(self.sim, **kw))
        return self


@pytest.fixture(params=["tcp", "rtu"])
def rig(request):
    world = default_world(clock=SimClock(speed=None))
    sim = ModbusSim(world, sim_units(), transport=request.param)
    r = Rig(world, sim, link_to(sim))
    yield r
    r.link.close()
    sim.close()


# --- encoding, against values worked out by hand ----------------------------------------------
def test_register_encodings_by_hand():
    assert encode_registers(100.0, "float32") == [0x42C8, 0x0000]                 # ABCD
    assert encode_registers(100.0, "float32", word_order="little") == [0x0000, 0x42C8]  # CDAB
    assert encode_registers(100.0, "float32", byte_order="little") == [0xC842, 0x0000]  # BADC
    assert encode_registers(-2, "int32") == [0xFFFF, 0xFFFE]
    assert encode_registers(70000, "int32", word_order="little") == [0x1170, 0x0001]
    assert decode_registers([0x1170, 0x0001], "int32", word_order="little") == 70000
    assert decode_registers([0xFFFF], "int16") == -1
    assert decode_registers([0xFFFF], "uint16") == 65535


def test_the_simulated_devices_put_the_bytes_where_the_maps_say():
    """Raw registers read with a plain pymodbus client, compared with hand-worked values."""
    world = default_world(clock=SimClock(speed=None))
    world.set_pressure_target("cell", 100.0)
    world.set_pressure_target("back", 7000.0)
    with ModbusSim(world, sim_units(), transport="tcp") as sim:
        client = ModbusTcpClient("127.0.0.1", port=sim.tcp_port, timeout=1)
        assert client.connect()
        try:
            # float32 ABCD, manual address 1 → wire address 0
            assert client.read_holding_registers(0, count=2, device_id=1).registers == [0x42C8, 0]
            # int32 CDAB in 0.1 kPa counts at address 102: 70000 counts
            assert client.read_holding_registers(102, count=2, device_id=2).registers == [0x1170, 1]
        finally:
            client.close()


def test_map_mistakes_are_caught_when_loading():
    p = RegisterPoint("pressure", "holding", 0, "float32", "kPa")
    with pytest.raises(ValueError, match="overlap"):
        RegisterMap("m", (p, replace(p, name="target", address=1)))
    with pytest.raises(ValueError, match="does not fit table"):
        RegisterPoint("valve", "holding", 0, "bool")
    with pytest.raises(ValueError, match="unknown unit"):
        RegisterPoint("pressure", "input", 0, "float32", "kpa")
    with pytest.raises(ValueError, match="only holding registers and coils"):
        RegisterPoint("pressure", "input", 0, "float32", "kPa", writable=True)
    with pytest.raises(ValueError, match="cannot serve a pressure controller"):
        ModbusPressureController(ModbusDevice(None, RELAY_MAP, 1, "cell"))


def test_points_with_only_other_points_between_them_share_a_request():
    p = RegisterPoint("a", "holding", 0, "int32")
    m = RegisterMap("m", (p, replace(p, name="b", address=2), replace(p, name="c", address=4),
                          replace(p, name="far", address=9)))
    dev = ModbusDevice(None, m, 1, "dev")
    assert [(start, count) for _, start, count, _ in dev.spans("a", "c")] == [(0, 6)]   # b between
    assert [(start, count) for _, start, count, _ in dev.spans("c", "far")] == [(4, 2), (9, 2)]
    gappy = ModbusDevice(None, replace(m, max_gap=3), 1, "dev")                        # 6..8 unused
    assert [(start, count) for _, start, count, _ in gappy.spans("c", "far")] == [(4, 7)]


def test_the_fakes_unit_table_is_complete_and_agrees_with_the_drivers():
    from drivers import units
    from tests.fakes.modbus_sim import UNIT_TO_WORLD
    assert set(UNIT_TO_WORLD) == set(units.known_units())
    for unit, factor in UNIT_TO_WORLD.items():
        assert units.to_base(1.0, unit) == pytest.approx(factor, rel=1e-9), unit


# --- behaviour through the drivers --------------------------------------------------------------
def test_controllers_set_and_read_pressure_and_volume(rig):
    w = rig.world
    rig.cell.set_pressure(100.0)
    rig.back.set_pressure(40.0)
    rig.air.set_pressure(60.0)
    assert w.pressure_target_kPa("cell") == pytest.approx(100.0)
    assert w.pressure_target_kPa("back") == pytest.approx(40.0)
    w.clock.advance(5)
    cell = rig.cell.read()
    assert cell.pressure_kPa == pytest.approx(w.pressure_kPa("cell"), rel=1e-6)
    assert cell.status == ("ramping",)
    w.clock.advance(60)
    cell, back, air = rig.cell.read(), rig.back.read(), rig.air.read()
    assert (cell.pressure_kPa, back.pressure_kPa, air.pressure_kPa) == pytest.approx((100, 40, 60))
    assert cell.status == back.status == ("at_target",)
    assert cell.target_kPa == pytest.approx(100.0)
    # float32 carries ~7 significant digits of the cell controller's volume; int32 counts 1 mm³
    assert cell.volume_mm3 == pytest.approx(w.controller_volume_mm3("cell"), rel=1e-7)
    assert back.volume_mm3 == pytest.approx(w.controller_volume_mm3("back"), abs=0.5)


def test_a_controller_reading_is_one_request(rig):
    """What the service polls costs one request per controller: pressure, volume and status lie
    together; the target (a setpoint) is read back when set, not on every poll."""
    for c in (rig.cell, rig.back, rig.air):
        c.set_pressure(50.0)
    n = rig.sim.requests
    readings = [c.read() for c in (rig.cell, rig.back, rig.air)]
    assert rig.sim.requests - n == 3
    assert [r.target_kPa for r in readings] == pytest.approx([50.0, 50.0, 50.0])


def test_the_rtu_line_takes_the_time_a_real_one_does():
    """A pty passes bytes at once; the bridge holds them for as long as the line would."""
    world = default_world(clock=SimClock(speed=None))
    with ModbusSim(world, sim_units(), transport="rtu", baudrate=9600) as sim:
        link = link_to(sim)
        cell = ModbusDevice(link, FLOAT_MAP, 1, "cell")
        cell.read("pressure", "volume", "status")      # connected
        t0 = time.monotonic()
        for _ in range(5):
            cell.read("pressure", "volume", "status")
        per_request = (time.monotonic() - t0) / 5
        link.close()
    char_s = 10 / 9600
    # FC04 request: 8 bytes, then 3.5 characters of silence for the device to see its end;
    # 5 ms for the device to answer; reply: 5 bytes + 2 per register
    assert per_request >= 8 * char_s + 3.5 * char_s + 0.005 + (5 + 2 * 5) * char_s


def test_a_target_the_device_cannot_hold_is_caught_on_read_back(rig):
    with pytest.raises(ValueError, match="does not fit a int32"):
        rig.back.set_pressure(3e8)
    rig.back.set_pressure(40.04)   # rounds to 400 counts: within half a count
    assert rig.world.pressure_target_kPa("back") == pytest.approx(40.0)


def test_the_valve_is_a_coil_read_back_after_every_write(rig):
    w = rig.world
    assert rig.valve.state() is True and w.valve_open()
    rig.valve.close()
    assert w.valve_open() is False and rig.valve.state() is False
    rig.valve.open()
    assert w.valve_open() is True


def test_shutting_the_valve_stops_the_burette(rig):
    w = rig.world
    rig.cell.set_pressure(100.0)
    w.clock.advance(30)
    w.set_platen_rate(1.0)
    v0 = rig.back.read().volume_mm3
    w.clock.advance(60)
    v1 = rig.back.read().volume_mm3
    assert abs(v1 - v0) > 100      # drained shearing moves water through the burette
    rig.valve.close()
    w.clock.advance(60)
    assert rig.back.read().volume_mm3 == pytest.approx(v1, abs=0.5)


def test_the_stage_moves_and_waits_in_position(rig):
    stage, clock = rig.stage, rig.world.clock   # manual: the stage turns only when told to
    stage.move_to(90.0)
    with pytest.raises(DeviceTimeout, match=r"not in position after 0.05 s: at 0.00°, target 90.0°"):
        stage.wait_in_position(timeout_s=0.05)
    clock.advance(2.0)                          # 30°/s: part of the way
    assert 59.0 < stage.position_deg() < 61.0 and not stage.in_position()
    clock.advance(2.0)
    assert stage.wait_in_position(timeout_s=2) == pytest.approx(90.0, abs=0.05)
    stage.move_to(0.0)   # the controller still shows "in position" from 90°: not enough
    with pytest.raises(DeviceTimeout, match="not in position after 0.05 s: at 90.00°"):
        stage.wait_in_position(timeout_s=0.05)
    clock.advance(5.0)
    assert stage.wait_in_position(timeout_s=2) == pytest.approx(0.0, abs=0.05)


# --- faults ---------------------------------------------------------------------------------
def test_an_exception_response_names_the_code_and_shows_the_bytes(rig):
    rig.sim.faults.arm("exception", code=2)
    with pytest.raises(DeviceRejected) as info:
        rig.cell.read()
    msg = str(info.value)
    assert "cell on modbus" in msg and "unit 1" in msg
    assert "exception response 2 (illegal data address)" in msg
    assert bytes([0x84, 0x02]) in info.value.received   # FC04 | 0x80, code 2
    rig.cell.read()   # the next request is served


def test_silence_is_a_timeout_and_one_lost_reply_is_retried(rig):
    rig.relink(timeout_s=FAULT_TIMEOUT_S)
    rig.sim.faults.arm("no_reply", count=1)
    rig.cell.read()
    assert rig.sim.faults.fired["no_reply"] == 1
    rig.sim.faults.arm("no_reply", count=-1)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"no reply to read input 0..4 within 0.25 s \(2 attempts\)"):
        rig.cell.read()
    assert time.monotonic() - t0 < 3
    rig.sim.faults.clear()
    rig.cell.read()


def test_a_garbled_reply_is_named_so_and_shows_what_came(rig):
    rig.relink(timeout_s=FAULT_TIMEOUT_S)
    rig.sim.faults.arm("garble", count=-1)
    with pytest.raises(DeviceReplyError, match=r"back on .* unit 2: garbled reply to read holding "
                                               r"100..106: no valid Modbus frame") as info:
        rig.back.read()
    assert info.value.received           # the junk is in the error
    assert repr(info.value.received) in str(info.value)
    rig.sim.faults.clear()
    rig.back.read()


def test_a_slow_reply_within_the_timeout_is_fine(rig):
    rig.relink(timeout_s=1.0, retries=0)   # no retry to hide a first attempt that timed out
    rig.sim.faults.arm("delay", seconds=0.3)
    t0 = time.monotonic()
    rig.cell.read()
    assert time.monotonic() - t0 >= 0.3
    assert rig.sim.faults.fired["delay"] == 1


def test_a_happy_path_rides_out_a_stalled_machine(rig):
    """A loaded machine can stall the fake (or a USB adapter the driver) for a good part of a
    second; on the happy-path settings that is still an answer, not a timeout."""
    rig.sim.faults.arm("delay", count=-1, seconds=0.8)
    assert rig.back.read().volume_mm3 == pytest.approx(rig.world.controller_volume_mm3("back"),
                                                       abs=0.5)
    rig.sim.faults.clear()


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_a_late_reply_is_a_timeout_and_is_not_taken_for_a_later_answer(transport):
    world = default_world(clock=SimClock(speed=None))
    with ModbusSim(world, sim_units(), transport=transport) as sim:
        link = link_to(sim, timeout_s=FAULT_TIMEOUT_S, retries=0)
        cell = ModbusDevice(link, FLOAT_MAP, 1, "cell")
        world.set_pressure_target("cell", 55.0)
        sim.faults.arm("delay", seconds=0.4)   # later than one timeout, sooner than two
        with pytest.raises(DeviceTimeout, match="within 0.25 s"):
            cell.read_one("target")            # its reply, saying 55, is still on its way
        world.set_pressure_target("cell", 77.0)
        assert cell.read_one("target") == pytest.approx(77.0)
        link.close()


def test_dropped_tcp_connections_are_reopened_at_once():
    world = default_world(clock=SimClock(speed=None))
    with ModbusSim(world, sim_units(), transport="tcp") as sim:
        link = link_to(sim)
        rig = Rig(world, sim, link)
        rig.cell.read()
        assert sim.connections == 1
        sim.drop_connections()
        rig.cell.read()                        # no error, no back-off wait
        assert sim.connections == 2
        link.close()


def test_a_pulled_rtu_cable_is_a_connection_error_until_replugged():
    world = default_world(clock=SimClock(speed=None))
    with ModbusSim(world, sim_units(), transport="rtu") as sim:
        link = link_to(sim, timeout_s=FAULT_TIMEOUT_S)
        rig = Rig(world, sim, link)
        rig.cell.read()
        sim.drop_connections()
        with pytest.raises(DeviceConnectionError, match="no such serial port") as info:
            rig.cell.read()
        assert sim.path in str(info.value)
        sim.plug()
        _eventually(rig.cell.read)
        link.close()


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_a_server_restart_is_survived(transport):
    world = default_world(clock=SimClock(speed=None))
    with ModbusSim(world, sim_units(), transport=transport) as sim:
        link = link_to(sim, timeout_s=FAULT_TIMEOUT_S)
        rig = Rig(world, sim, link)
        rig.valve.close()
        sim.stop()
        # a TCP server that is down refuses the connection; a device on a bus is just silent
        with pytest.raises(DeviceConnectionError if transport == "tcp" else DeviceTimeout):
            rig.cell.read()
        sim.start()
        assert _eventually(rig.valve.state) is False
        link.close()


def test_nothing_listening_is_a_connection_error_with_back_off(closed_port):
    link = ModbusLink(ModbusLinkSettings("tcp", host="127.0.0.1", tcp_port=closed_port,
                                         timeout_s=FAULT_TIMEOUT_S))
    cell = ModbusPressureController(ModbusDevice(link, FLOAT_MAP, 1, "cell"))
    with pytest.raises(DeviceConnectionError, match="cannot connect"):
        cell.read()
    with pytest.raises(DeviceConnectionError, match="next attempt in"):
        cell.read()


def test_every_device_on_a_dead_link_says_why(tmp_path):
    """The first device to try finds the port missing; the others, refused during the back-off,
    repeat that cause rather than only "not connected"."""
    link = ModbusLink(ModbusLinkSettings("rtu", serial_port=str(tmp_path / "ttyUSB7"),
                                         timeout_s=FAULT_TIMEOUT_S, backoff_initial_s=5.0))
    cell = ModbusPressureController(ModbusDevice(link, FLOAT_MAP, 1, "cell"))
    back = ModbusPressureController(ModbusDevice(link, INT_MAP, 2, "back"))
    with pytest.raises(DeviceConnectionError, match=r"cell on .*ttyUSB7 unit 1: cannot connect: "
                                                    r"no such serial port"):
        cell.read()
    with pytest.raises(DeviceConnectionError, match=r"back on .*ttyUSB7 unit 2: not connected "
                                                    r"\(last error: cannot connect: no such serial "
                                                    r"port\); next attempt in"):
        back.read()


def test_a_relay_that_does_not_switch_is_reported(rig):
    rig.sim.units[4].stuck = True   # welded contact: the write is acknowledged, nothing changes
    with pytest.raises(DeviceStateError, match=r"commanded closed \(coil relay2 = 0\) but the coil reads back 1"):
        rig.valve.close()
    assert rig.world.valve_open()


def _eventually(fn, within_s: float = 5.0):
    deadline = time.monotonic() + within_s
    while True:
        try:
            return fn()
        except (DeviceConnectionError, DeviceTimeout):
            assert time.monotonic() < deadline, f"no recovery within {within_s} s"
            time.sleep(0.05)


@pytest.fixture
def closed_port():
    """A loopback port that refuses connections: bound and held (never listening) for the
    whole test, so that nothing else can start listening on it meanwhile."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    yield s.getsockname()[1]
    s.close()


def test_each_driver_implements_its_device_interface(rig):
    from drivers.controllers import PressureController
    from drivers.stage import RotaryStage
    from drivers.valve import Valve
    assert isinstance(rig.cell, PressureController) and isinstance(rig.back, PressureController)
    assert isinstance(rig.valve, Valve) and isinstance(rig.stage, RotaryStage)
