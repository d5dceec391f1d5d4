"""Typed TOML configuration: every shipped file loads; every bad file gets one clear error."""
from __future__ import annotations

from pathlib import Path

import pytest

from photosoil_lab.config import ConfigError, config_from_dict, load_config
from recon.targets import TargetLayout
from tests.fakes.world_config import WorldConfig

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_shipped_target_layouts_load_and_match_the_embedded_defaults():
    charuco = load_config(CONFIG / "targets.charuco.toml", TargetLayout)
    aruco = load_config(CONFIG / "targets.aruco.toml", TargetLayout)
    assert charuco == TargetLayout(membrane_style="charuco")
    assert aruco == TargetLayout(membrane_style="aruco")
    assert len(aruco.membrane.ids) == 176 and len(charuco.membrane.ids) == 168


def test_shipped_world_file_is_the_embedded_world():
    assert load_config(CONFIG / "world.sim.toml", WorldConfig) == WorldConfig()


def _error(tmp_path, text, cls=TargetLayout) -> str:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(f, cls)
    return str(exc.value)


def test_unknown_key_is_an_error_naming_file_table_and_key(tmp_path):
    msg = _error(tmp_path, "[membrane_charuco]\nsquare_size = 9.0\n")
    assert "bad.toml" in msg and "[membrane_charuco]" in msg and "square_size" in msg
    assert "unknown key" in msg and "square_mm" in msg   # lists what is allowed


def test_wrong_type_names_value_and_expectation(tmp_path):
    msg = _error(tmp_path, '[membrane_charuco]\nsquares_x = "24"\n')
    assert "squares_x = '24'" in msg and "expected an integer" in msg


def test_wrong_array_length_and_choice(tmp_path):
    assert "expected an array of 2 values" in _error(tmp_path, "[[control]]\ncentre_mm = [1.0]\n")
    assert "expected one of 'aruco', 'charuco'" in _error(tmp_path, 'membrane_style = "dots"\n')


def test_domain_validation_is_reported_with_its_table(tmp_path):
    msg = _error(tmp_path, "[membrane_charuco]\nmarker_mm = 12.0\n")
    assert "[membrane_charuco]" in msg and "marker_mm = 12.0" in msg


def test_clashing_ids_between_groups_are_rejected(tmp_path):
    msg = _error(tmp_path, "[cap]\nfirst_id = 205\n")
    assert "marker id 205" in msg and "pedestal" in msg and "cap" in msg


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml", TargetLayout)
    assert "not valid TOML" in _error(tmp_path, "dictionary = \n")


def test_required_keys_are_required():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Needs:
        port: str
        baud: int = 9600

    with pytest.raises(ConfigError, match=r"port: required key is missing"):
        config_from_dict({"baud": 19200}, Needs, source="rig.toml")
    assert config_from_dict({"port": "/dev/ttyUSB0"}, Needs).baud == 9600
