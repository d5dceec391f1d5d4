"""``photosoil devices`` and the [devices] section of the rig file."""
from __future__ import annotations

import textwrap

import pytest

from photosoil_lab.cli import main
from photosoil_lab.config import ConfigError
from photosoil_lab.rig_config import load_devices, open_devices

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
        [[devices.cameras]]
        name = "cam0"
        port = "usb:001,005"
    """))
    assert main(["devices", "--config", str(rig)]) == 1
    out = capsys.readouterr().out
    assert f"frame (tinius-olsen-ascii) on {tmp_path}/ttyUSB0: cannot open the port" in out
    assert f"cell on modbus rtu {tmp_path}/ttyUSB1 unit 1: cannot connect: no such serial port" in out
    assert "cam0 on usb:001,005: " in out
    assert "0 of 3 devices answered" in out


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
