"""The load-frame engine runs each shipped profile against a simulated frame behind a pty (paced
at the profile's baud rate). Happy paths use ``HAPPY_TIMEOUT_S`` (a loaded machine stalls the
fake); only the tests of silence and lateness shorten it."""
from __future__ import annotations

import time
from dataclasses import replace

import pytest

from drivers.errors import DeviceConnectionError, DeviceRejected, DeviceReplyError, DeviceTimeout
from drivers.loadframe import PROFILES_DIR, FrameCommand, FrameProfile, SerialLoadFrame
from photosoil_lab.config import ConfigError, config_from_dict, load_config
from tests.fakes.clock import SimClock
from tests.fakes.loadframe_sim import LoadFrameSim
from tests.fakes.world import default_world

pytestmark = pytest.mark.timeout(30)

PROFILES = ("tinius-olsen-ascii", "scpi-style-lf")
HAPPY_TIMEOUT_S = 2.0
FAULT_TIMEOUT_S = 0.2


def profile(name: str, timeout_s: float = HAPPY_TIMEOUT_S, retries: int = 1) -> FrameProfile:
    p = load_config(PROFILES_DIR / f"{name}.toml", FrameProfile)
    return replace(p, serial=replace(p.serial, timeout_s=timeout_s, retries=retries))


@pytest.fixture
def world():
    w = default_world(clock=SimClock(speed=None))
    w.set_pressure_target("cell", 100.0)
    w.clock.advance(30)   # confined, so that shearing builds load
    return w


@pytest.fixture(params=PROFILES)
def rig(request, world):
    sim = LoadFrameSim(world, request.param)
    frame = SerialLoadFrame(sim.path, profile(request.param))
    yield world, sim, frame
    frame.close()
    sim.close()


@pytest.fixture(params=PROFILES)
def fault_rig(request, world):
    """A frame whose driver gives up quickly, for the tests of silence."""
    sim = LoadFrameSim(world, request.param)
    frame = SerialLoadFrame(sim.path, profile(request.param, timeout_s=FAULT_TIMEOUT_S))
    yield world, sim, frame
    frame.close()
    sim.close()


def test_every_shipped_profile_loads():
    names = {load_config(f, FrameProfile).name for f in PROFILES_DIR.glob("*.toml")}
    assert set(PROFILES) <= names


def test_shearing_through_the_driver_moves_the_world(rig):
    world, sim, frame = rig
    frame.set_rate(1.0)
    world.clock.advance(120)
    r = frame.read()
    assert r.displacement_mm == pytest.approx(2.0, abs=1e-3)
    assert r.load_kN == pytest.approx(world.axial_load_kN(), abs=1e-3)
    assert r.load_kN > 0.5
    frame.hold()
    world.clock.advance(60)
    assert frame.read().displacement_mm == pytest.approx(2.0, abs=1e-3)
    frame.set_rate(-0.5)
    world.clock.advance(60)
    assert frame.read().displacement_mm == pytest.approx(1.5, abs=1e-3)
    frame.stop()
    assert world.platen_rate_mm_per_min() == 0.0


def test_zero_displacement_and_load(rig):
    world, sim, frame = rig
    frame.set_rate(1.0)
    world.clock.advance(60)
    frame.stop()
    frame.zero_displacement()
    frame.zero_load()
    r = frame.read()
    assert r.displacement_mm == 0.0
    assert r.load_kN == pytest.approx(0.0, abs=1e-3)
    assert world.platen_displacement_mm() == 0.0


def test_tinius_olsen_bytes(world):
    with LoadFrameSim(world, "tinius-olsen-ascii") as sim:
        frame = SerialLoadFrame(sim.path, profile("tinius-olsen-ascii"))
        frame.set_rate(1.0)
        frame.set_rate(-0.3)
        frame.stop()
        frame.zero_displacement()
        frame.zero_load()
        frame.read()
        frame.close()
    # every write is followed by RP, which proves the frame took it (writes are not answered)
    assert sim.commands == ["WV1.0", "RP", "WR", "RP", "WV0.3", "RP", "WF", "RP", "WS", "RP",
                            "WP", "RP", "WZ", "RP", "RP", "RL"]
    assert sim.unknown == []


def test_scpi_bytes_and_units(world):
    with LoadFrameSim(world, "scpi-style-lf") as sim:
        frame = SerialLoadFrame(sim.path, profile("scpi-style-lf"))
        frame.set_rate(0.25)
        world.clock.advance(60)
        r = frame.read()
        frame.close()
    assert sim.commands == ["RATE +0.25000", "RUN", "MEAS:DISP?", "MEAS:LOAD?"]
    assert r.displacement_mm == pytest.approx(0.25, abs=1e-5)   # device speaks µm
    assert r.load_kN == pytest.approx(world.axial_load_kN(), abs=1e-5)  # device speaks N


def test_a_rate_finer_than_the_profile_allows_is_refused_not_rounded(world):
    with LoadFrameSim(world, "tinius-olsen-ascii") as sim:
        frame = SerialLoadFrame(sim.path, profile("tinius-olsen-ascii"))
        with pytest.raises(ValueError, match="resolution of 0.1"):
            frame.set_rate(0.05)
        frame.close()
    assert sim.commands == []


def test_profile_errors_are_caught_at_load():
    p = load_config(PROFILES_DIR / "tinius-olsen-ascii.toml", FrameProfile)
    with pytest.raises(ValueError, match="group named 'value'"):
        replace(p, read_load=FrameCommand("RL", reply=r"\d+", unit="kN"))
    with pytest.raises(ValueError, match="is a length, expected a force"):
        replace(p, read_load=FrameCommand("RL", reply=r"(?P<value>\d+)", unit="mm"))
    with pytest.raises(ValueError, match="unknown field"):
        FrameCommand("WV{velocity}")
    with pytest.raises(ConfigError, match=r"\[serial\] baud: unknown key"):
        config_from_dict({"name": "x", "serial": {"baud": 9600}}, FrameProfile, "frame.toml")


def test_a_wrong_template_shows_as_the_frames_refusal(world):
    p = replace(profile("scpi-style-lf"), zero_load=FrameCommand("TARE:LODE", reply="OK"))
    with LoadFrameSim(world, "scpi-style-lf") as sim:
        frame = SerialLoadFrame(sim.path, p)
        with pytest.raises(DeviceRejected) as info:
            frame.zero_load()
        frame.close()
    assert info.value.received == b"ERR 1 UNKNOWN COMMAND\n"
    assert sim.path in str(info.value) and "TARE:LODE" in str(info.value)


# --- faults ----------------------------------------------------------------------------------
def test_silence_is_a_timeout_naming_device_port_and_bytes(fault_rig):
    world, sim, frame = fault_rig
    sim.faults.arm("no_reply", count=-1)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as info:
        frame.read()
    assert time.monotonic() - t0 < 2.0   # 2 attempts × 0.2 s, plus settling
    msg = str(info.value)
    assert frame.profile.name in msg and sim.path in msg and "2 attempts" in msg
    assert info.value.received == b""
    sim.faults.clear()
    assert frame.read().displacement_mm == pytest.approx(world.platen_displacement_mm(), abs=1e-3)


def test_one_lost_reply_is_recovered_by_the_retry(fault_rig):
    world, sim, frame = fault_rig
    sim.faults.arm("no_reply", count=1)
    frame.read()
    assert sim.faults.fired["no_reply"] == 1


def test_garbled_replies_are_shown(rig):
    world, sim, frame = rig
    sim.faults.arm("garble", count=-1)
    with pytest.raises(DeviceReplyError) as info:
        frame.read()
    got = info.value.received
    assert got and got.endswith(frame.profile.serial.reply_terminator.encode())
    assert repr(got) in str(info.value)
    sim.faults.clear()
    sim.faults.arm("garble", count=1)
    frame.read()   # one garbled reply: the retry gets a clean one


def test_a_slow_reply_within_the_timeout_is_fine(world):
    with LoadFrameSim(world, "scpi-style-lf") as sim:
        # no retry: a first attempt that timed out would fail the read, not hide behind a retry
        frame = SerialLoadFrame(sim.path, profile("scpi-style-lf", timeout_s=1.0, retries=0))
        sim.faults.arm("delay", seconds=0.3)
        t0 = time.monotonic()
        r = frame.read()
        elapsed = time.monotonic() - t0
        frame.close()
    assert elapsed >= 0.3 and sim.faults.fired["delay"] == 1
    assert r.displacement_mm == pytest.approx(world.platen_displacement_mm(), abs=1e-5)


def test_a_happy_path_rides_out_a_stalled_machine(world):
    """A loaded machine can stall the fake for most of a second: on the happy-path settings
    that is still an answer, not a timeout."""
    with LoadFrameSim(world, "tinius-olsen-ascii") as sim:
        frame = SerialLoadFrame(sim.path, profile("tinius-olsen-ascii"))
        sim.faults.arm("delay", seconds=0.8)
        r = frame.read()
        frame.close()
    assert r.displacement_mm == pytest.approx(world.platen_displacement_mm(), abs=1e-3)


def test_a_late_reply_is_never_taken_for_the_next_answer(world):
    world.set_platen_rate(1.0)
    world.clock.advance(90)   # displacement 1.5 mm
    with LoadFrameSim(world, "tinius-olsen-ascii") as sim:
        frame = SerialLoadFrame(sim.path, profile("tinius-olsen-ascii",
                                                  timeout_s=FAULT_TIMEOUT_S, retries=0))
        frame.read()
        sim.faults.arm("delay", seconds=0.3)   # between one and two timeouts
        with pytest.raises(DeviceTimeout):
            frame.read()          # RP's reply, saying 1500 µm, arrives after the driver gave up
        world.clock.advance(60)   # the platen moves on to 2.5 mm: a stale reply would show
        r = frame.read()
        frame.close()
    assert r.displacement_mm == pytest.approx(2.5, abs=1e-3)
    assert r.load_kN == pytest.approx(world.axial_load_kN(), abs=1e-3)


def test_the_serial_line_takes_the_time_a_real_one_does(world):
    """A pty passes bytes at once; the fake frame keeps the line's pace (10 bits a byte)."""
    with LoadFrameSim(world, "tinius-olsen-ascii", baudrate=2400) as sim:
        frame = SerialLoadFrame(sim.path, profile("tinius-olsen-ascii"))
        frame.read()
        t0 = time.monotonic()
        frame.read()              # RP\r → "0\r" at least, then RL\r → "0.0000\r"
        elapsed = time.monotonic() - t0
        frame.close()
    char_s = 10 / 2400
    assert elapsed >= (3 + 2 + 3 + 7) * char_s + 2 * 0.005


def test_a_pulled_cable_is_a_connection_error_and_replugging_recovers(rig):
    world, sim, frame = rig
    frame.read()
    sim.unplug()
    with pytest.raises(DeviceConnectionError) as info:
        frame.read()
    assert sim.path in str(info.value)
    with pytest.raises(DeviceConnectionError):
        frame.read()              # still unplugged (or waiting for the back-off)
    sim.plug()
    deadline = time.monotonic() + 5
    while True:
        try:
            frame.read()
            break
        except DeviceConnectionError:
            assert time.monotonic() < deadline, "did not reconnect within 5 s"
            time.sleep(0.05)


def test_a_power_cycled_frame_is_picked_up_again(rig):
    world, sim, frame = rig
    frame.set_rate(1.0)
    sim.restart()
    deadline = time.monotonic() + 5
    while True:
        try:
            r = frame.read()
            break
        except DeviceConnectionError:
            assert time.monotonic() < deadline, "did not reconnect within 5 s"
            time.sleep(0.05)
    assert r.displacement_mm == pytest.approx(world.platen_displacement_mm(), abs=1e-3)
    assert world.platen_rate_mm_per_min() == 0.0   # a power cycle stops the platen


def test_a_port_that_does_not_exist(tmp_path):
    frame = SerialLoadFrame(str(tmp_path / "ttyUSB9"), profile("tinius-olsen-ascii"))
    with pytest.raises(DeviceConnectionError, match="ttyUSB9: cannot open the port"):
        frame.read()
    with pytest.raises(DeviceConnectionError, match=r"port not open \(last error: cannot open the "
                                                    r"port .*No such file.*\); next attempt in"):
        frame.read()


def test_the_engine_implements_the_load_frame_interface(tmp_path):
    from drivers.loadframe import LoadFrame
    assert isinstance(SerialLoadFrame(str(tmp_path / "tty"), profile("scpi-style-lf")), LoadFrame)
