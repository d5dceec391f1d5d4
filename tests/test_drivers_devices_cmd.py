"""``photosoil devices``, the [devices] section of the rig file, and the rig's poll."""
from __future__ import annotations

import ast
import sys
import textwrap
import time
from pathlib import Path

import pytest

from drivers.errors import CameraError
from drivers.loadframe import SerialLoadFrame
from drivers.modbus import ModbusDevice, ModbusLink
from photosoil_lab.cli import main
from photosoil_lab.config import ConfigError
from photosoil_lab.rig_config import frame_profile, load_devices, open_devices
from photosoil_lab.sim import SimulatedDevices

pytestmark = pytest.mark.timeout(60)

RIG = "config/rig.toml"


def test_the_example_rig_file_is_valid():
    cfg = load_devices(RIG)
    assert cfg.frame.profile == "tinius-olsen-ascii"
    assert [c.channel for c in cfg.controllers] == ["cell", "back", "air"]
    assert {link.transport for link in cfg.links} == {"rtu", "tcp"}
    assert len(cfg.cameras) == 2


def test_with_the_simulated_rig_every_device_answers(capsys):
    assert main(["devices", "--config", RIG, "--simulate"]) == 0
    out = capsys.readouterr().out
    assert "8 of 8 devices answered" in out
    for name in ("frame", "cell", "back", "air", "drain valve", "stage", "cam0", "cam1"):
        assert f"  {name} " in out
    assert "FAILED" not in out
    assert "modbus rtu" in out and "modbus tcp 127.0.0.1" in out
    assert "load 0.0000 kN" in out and "status at_target" in out and ": open" in out


def test_on_a_machine_without_the_rig_each_device_fails_clearly(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text(textwrap.dedent(f"""
        [devices.frame]
        port = "{tmp_path}/ttyUSB0"
        [[devices.links]]
        name = "bus"
        transport = "rtu"
        serial_port = "{tmp_path}/ttyUSB1"
        timeout_s = 0.2
        [[devices.controllers]]
        channel = "cell"
        link = "bus"
        unit_id = 1
        [[devices.controllers]]
        channel = "back"
        link = "bus"
        unit_id = 2
        [[devices.cameras]]
        name = "cam0"
        port = "usb:001,005"
    """))
    assert main(["devices", "--config", str(rig)]) == 1
    out = capsys.readouterr().out
    assert f"frame (tinius-olsen-ascii) on {tmp_path}/ttyUSB0: cannot open the port" in out
    assert f"cell on modbus rtu {tmp_path}/ttyUSB1 unit 1: cannot connect: no such serial port" in out
    # the second device on the dead bus is refused during the back-off, and says why
    assert (f"back on modbus rtu {tmp_path}/ttyUSB1 unit 2: not connected (last error: cannot "
            f"connect: no such serial port)") in out
    assert "cam0 on usb:001,005: " in out
    assert "0 of 4 devices answered" in out


def test_rig_file_mistakes_name_the_file_and_the_key(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('[[devices.controllers]]\nchannel = "cell"\nlink = "nowhere"\nunit_id = 1\n')
    with pytest.raises(ConfigError, match=r"rig.toml: \[devices\] controllers\[0\] \(cell\): "
                                          r"link 'nowhere' is not one of the links"):
        load_devices(rig)
    rig.write_text('[devices.frame]\nport = "/dev/ttyUSB0"\nbaud = 9600\n')
    with pytest.raises(ConfigError, match=r"\[devices.frame\] baud: unknown key"):
        load_devices(rig)
    rig.write_text('[devices.frame]\nport = "/dev/ttyUSB0"\nprofile = "instron-5500"\n')
    with pytest.raises(ConfigError, match="frame profile 'instron-5500': not a shipped one"):
        open_devices(load_devices(rig))


def test_a_map_that_cannot_serve_the_device_is_a_config_error(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('[[devices.links]]\nname = "io"\ntransport = "tcp"\nhost = "127.0.0.1"\n'
                   '[[devices.controllers]]\nchannel = "cell"\nlink = "io"\nunit_id = 1\n'
                   'map = "relay-module-coils"\n')
    with pytest.raises(ConfigError, match=r"rig.toml: \[devices.controllers \(cell\)\] cell: map "
                                          r"'relay-module-coils' cannot serve a pressure controller"):
        open_devices(load_devices(rig))


def test_without_the_simulation_the_command_says_so_and_exits_2(monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "tests.fakes" or m.startswith("tests.fakes.")]:
        monkeypatch.setitem(sys.modules, name, None)   # as in an install without tests/
    monkeypatch.setitem(sys.modules, "tests.fakes", None)
    assert main(["devices", "--config", RIG, "--simulate"]) == 2
    assert "needs the simulation (tests/fakes): run it from a source checkout" in capsys.readouterr().err


def test_only_the_simulation_module_and_the_demo_import_the_fakes():
    for path in sorted(Path("photosoil_lab").glob("*.py")) + sorted(Path("drivers").glob("*.py")):
        if path.name in ("sim.py", "cmd_demo.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "tests" or n.startswith("tests.") for n in names), \
                f"{path} imports {names}"


@pytest.fixture
def sim_rig():
    sim = SimulatedDevices(load_devices(RIG))
    devices = open_devices(sim.config, sim.camera)
    yield sim, devices
    try:
        devices.close()
    finally:
        sim.close()


def test_a_poll_reads_frame_controllers_and_valve(sim_rig):
    sim, devices = sim_rig
    w = sim.world
    w.set_pressure_target("back", 30.0)
    r = devices.read()
    assert r.errors == {}
    assert r.frame.displacement_mm == pytest.approx(w.platen_displacement_mm(), abs=1e-3)
    assert set(r.controllers) == {"cell", "back", "air"}
    assert r.controllers["back"].target_kPa == pytest.approx(30.0)
    assert r.controllers["cell"].volume_mm3 == pytest.approx(w.controller_volume_mm3("cell"), rel=1e-6)
    assert r.valve_open is True


def test_a_poll_reads_every_line_at_the_same_time(sim_rig):
    """The frame's port, the RS-485 bus and the TCP endpoint are independent: a slow frame and
    a slow bus cost the slower of the two, not their sum."""
    sim, devices = sim_rig
    devices.read()                                      # everything connected
    sim.frame_sim.faults.arm("delay", seconds=1.0)
    sim.modbus_sims["rs485"].faults.arm("delay", seconds=1.0)
    t0 = time.monotonic()
    r = devices.read()
    elapsed = time.monotonic() - t0
    assert r.errors == {} and elapsed >= 1.0
    assert elapsed < 1.8, f"a poll took {elapsed:.2f} s: the lines were read one after the other"


def test_one_failing_device_does_not_spoil_the_poll(sim_rig):
    sim, devices = sim_rig
    sim.modbus_sims["io"].faults.arm("exception", code=4)   # the valve's relay module
    r = devices.read()
    assert set(r.errors) == {"drain valve"} and r.valve_open is None
    assert "exception response 4" in str(r.errors["drain valve"])
    assert set(r.controllers) == {"cell", "back", "air"} and r.frame is not None


def test_closing_the_devices_closes_everything_even_when_one_close_fails(sim_rig):
    sim, devices = sim_rig
    devices.read()                     # the frame's port and both links are open

    class JammedCamera:
        def close(self):
            raise CameraError("cam0", "usb:001,005", "exit: gphoto2 error -7 (I/O problem)")
    devices.cameras["cam0"] = JammedCamera()
    with pytest.raises(CameraError, match="exit"):
        devices.close()
    # the ports are opened exclusively: another driver can open them only once they are closed
    cfg = sim.config
    frame = SerialLoadFrame(cfg.frame.port, frame_profile(cfg), "frame again")
    frame.read()
    frame.close()
    bus = ModbusLink(next(link for link in cfg.links if link.name == "rs485"))
    ModbusDevice(bus, devices.controllers["cell"].device.map, 1, "cell again").read("pressure")
    bus.close()
    devices.cameras.clear()
