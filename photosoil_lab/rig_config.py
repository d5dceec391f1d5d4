"""The ``[devices]`` section of a rig file, typed, and the drivers it opens.

The section names the hardware and how to reach it; the device descriptions themselves are
data shipped with the drivers (``drivers/profiles``, ``drivers/maps``) or files next to the rig
file. A profile or map is named by its file stem (``"tinius-olsen-ascii"``) or given as a path
relative to the rig file. Other sections of the rig file belong to other modules and are not
read here. See ``config/rig.toml`` for a commented example.

``open_devices`` builds the drivers; ``Devices.read()`` is the service's poll (frame, every
controller, valve), each serial line or TCP endpoint read on its own thread at the same time.
"""
from __future__ import annotations

import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Literal

from drivers.camera import TetheredCamera
from drivers.controllers import ControllerReading, ModbusPressureController
from drivers.errors import DeviceError
from drivers.gphoto2_backend import open_camera
from drivers.loadframe import PROFILES_DIR, FrameProfile, FrameReading, SerialLoadFrame
from drivers.modbus import MAPS_DIR, ModbusDevice, ModbusLink, ModbusLinkSettings, RegisterMap
from drivers.stage import ModbusRotaryStage
from drivers.valve import ModbusValve
from photosoil_lab.config import ConfigError, config_from_dict, load_config

__all__ = ["DevicesConfig", "FrameConfig", "ControllerConfig", "ValveConfig", "StageConfig",
           "CameraConfig", "load_devices", "open_devices", "Devices", "RigReading"]


@dataclass(frozen=True)
class FrameConfig:
    port: str                          # e.g. "/dev/serial/by-id/usb-FTDI_...-if00-port0"
    profile: str = "tinius-olsen-ascii"
    name: str = "frame"
    timeout_s: float | None = None     # reply timeout, if not the profile's

    def __post_init__(self) -> None:
        if self.timeout_s is not None and self.timeout_s <= 0:
            raise ValueError(f"timeout_s = {self.timeout_s}: expected > 0 s")


@dataclass(frozen=True)
class ControllerConfig:
    channel: Literal["cell", "back", "air"]   # back = pore water, with the burette volume
    link: str
    unit_id: int
    map: str = "pressure-float32-abcd"


@dataclass(frozen=True)
class ValveConfig:
    link: str
    unit_id: int
    coil: str = "relay1"
    map: str = "relay-module-coils"
    open_when_energised: bool = True
    name: str = "drain valve"


@dataclass(frozen=True)
class StageConfig:
    link: str
    unit_id: int
    map: str = "rotary-stage-int32"
    tolerance_deg: float = 0.05
    name: str = "stage"


@dataclass(frozen=True)
class CameraConfig:
    name: str
    port: str = ""                     # gphoto2 port, e.g. "usb:001,005" (changes on replug)
    serial: str = ""                   # or the body's serial number (stable)
    call_timeout_s: float = 10.0
    busy_retries: int = 2


@dataclass(frozen=True)
class DevicesConfig:
    frame: FrameConfig | None = None
    links: tuple[ModbusLinkSettings, ...] = ()
    controllers: tuple[ControllerConfig, ...] = ()
    valve: ValveConfig | None = None
    stage: StageConfig | None = None
    cameras: tuple[CameraConfig, ...] = ()
    source: str = field(default="<config>", compare=False)  # the rig file (set by load_devices)

    def __post_init__(self) -> None:
        names = [link.name for link in self.links]
        if len(set(names)) != len(names):
            raise ValueError(f"links: names repeated in {names}")
        channels = [c.channel for c in self.controllers]
        if len(set(channels)) != len(channels):
            raise ValueError(f"controllers: channels repeated in {channels}")
        used: dict[tuple[str, int], str] = {}
        for what, dev in self._modbus_devices():
            if dev.link not in names:
                raise ValueError(f"{what}: link {dev.link!r} is not one of the links "
                                 f"({', '.join(names) or 'none defined'})")
            key = (dev.link, dev.unit_id)
            if key in used:
                raise ValueError(f"{what} and {used[key]} share unit id {dev.unit_id} on link {dev.link!r}")
            used[key] = what

    def _modbus_devices(self):
        for i, c in enumerate(self.controllers):
            yield f"controllers[{i}] ({c.channel})", c
        if self.valve:
            yield "valve", self.valve
        if self.stage:
            yield "stage", self.stage

    @property
    def base_dir(self) -> str:
        """Where relative map and profile paths start: the rig file's folder."""
        return str(Path(self.source).parent)


def load_devices(path: str | Path) -> DevicesConfig:
    """The ``[devices]`` section of the rig file at ``path``."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc.strerror or exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    if "devices" not in data:
        raise ConfigError(f"{path}: no [devices] section")
    section = {"devices": {**data["devices"], "source": str(path)}}
    return config_from_dict(section, _RigDevices, source=str(path)).devices


@dataclass(frozen=True)
class _RigDevices:
    devices: DevicesConfig


def resolve(name: str, shipped: Path, base_dir: str, what: str) -> Path:
    """A shipped description by stem, or a file relative to the rig file."""
    candidate = Path(base_dir) / name
    if candidate.suffix == ".toml" and candidate.exists():
        return candidate
    stem = shipped / f"{name}.toml"
    if stem.exists():
        return stem
    have = ", ".join(sorted(p.stem for p in shipped.glob("*.toml")))
    raise ConfigError(f"{what} {name!r}: not a shipped one ({have}) nor a .toml file under {base_dir}")


def frame_profile(cfg: DevicesConfig) -> FrameProfile:
    """The frame's profile, with the rig file's timeout if it sets one."""
    assert cfg.frame is not None
    profile = load_config(resolve(cfg.frame.profile, PROFILES_DIR, cfg.base_dir, "frame profile"),
                          FrameProfile)
    if cfg.frame.timeout_s is not None:
        profile = replace(profile, serial=replace(profile.serial, timeout_s=cfg.frame.timeout_s))
    return profile


def register_map(cfg: DevicesConfig, name: str) -> RegisterMap:
    return load_config(resolve(name, MAPS_DIR, cfg.base_dir, "register map"), RegisterMap)


@dataclass(frozen=True)
class RigReading:
    """One poll of the rig. A device that failed has no value here and its error in ``errors``
    (keyed by the device's name: "frame", "cell", "drain valve", ...)."""

    time_s: float                                # time.time() when the poll started
    frame: FrameReading | None
    controllers: dict[str, ControllerReading]    # by channel
    valve_open: bool | None
    errors: dict[str, DeviceError]


@dataclass
class Devices:
    """The rig's drivers, as the service uses them. Cameras are opened lazily by ``camera``."""

    frame: SerialLoadFrame | None
    controllers: dict[str, ModbusPressureController]
    valve: ModbusValve | None
    stage: ModbusRotaryStage | None
    links: dict[str, ModbusLink]
    camera_configs: tuple[CameraConfig, ...]
    camera_factory: Callable[[CameraConfig], TetheredCamera]
    cameras: dict[str, TetheredCamera] = field(default_factory=dict)
    _pool: ThreadPoolExecutor | None = field(default=None, init=False, repr=False)

    def camera(self, name: str) -> TetheredCamera:
        if name not in self.cameras:
            cfg = next(c for c in self.camera_configs if c.name == name)
            self.cameras[name] = self.camera_factory(cfg)
        return self.cameras[name]

    def read(self) -> RigReading:
        """Frame, controllers and valve, once. Devices on different lines are read at the same
        time (a line carries one request at a time; three lines take as long as the slowest)."""
        started = time.time()
        values: dict[str, Any] = {}
        errors: dict[str, DeviceError] = {}

        def read_group(group: list[tuple[str, Callable[[], Any]]]) -> None:
            for name, read in group:
                try:
                    values[name] = read()
                except DeviceError as exc:
                    errors[name] = exc

        groups = self._poll_groups()
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=max(1, len(groups) - 1),
                                            thread_name_prefix="rig poll")
        others = [self._pool.submit(read_group, g) for g in groups[1:]]
        if groups:
            read_group(groups[0])
        for f in others:
            f.result()
        return RigReading(time_s=started, frame=values.get(self.frame.name) if self.frame else None,
                          controllers={ch: values[ch] for ch in self.controllers if ch in values},
                          valve_open=values.get(self.valve.name) if self.valve else None,
                          errors=errors)

    def _poll_groups(self) -> list[list[tuple[str, Callable[[], Any]]]]:
        """What ``read`` reads, one group per line, each group read in order."""
        by_link: dict[int, list[tuple[str, Callable[[], Any]]]] = {}
        for channel, c in self.controllers.items():
            by_link.setdefault(id(c.device.link), []).append((channel, c.read))
        if self.valve is not None:
            by_link.setdefault(id(self.valve.device.link), []).append(
                (self.valve.name, self.valve.state))
        groups = list(by_link.values())
        if self.frame is not None:
            groups.append([(self.frame.name, self.frame.read)])
        return groups

    def close(self) -> None:
        """Close every camera, the frame and every link, even when one of them fails to close
        (the first error is raised once all have been tried)."""
        closers: list[Callable[[], None]] = [cam.close for cam in self.cameras.values()]
        if self.frame is not None:
            closers.append(self.frame.close)
        closers += [link.close for link in self.links.values()]
        if self._pool is not None:
            closers.append(self._pool.shutdown)
        errors = []
        for close in closers:
            try:
                close()
            except Exception as exc:  # noqa: BLE001 — re-raised below, after the rest
                errors.append(exc)
        if errors:
            for other in errors[1:]:
                errors[0].add_note(f"also failed while closing: {other!r}")
            raise errors[0]


def gphoto2_camera(cfg: CameraConfig) -> TetheredCamera:
    return open_camera(port=cfg.port or None, serial=cfg.serial or None, name=cfg.name,
                       call_timeout_s=cfg.call_timeout_s, busy_retries=cfg.busy_retries)


def open_devices(cfg: DevicesConfig,
                 camera_factory: Callable[[CameraConfig], TetheredCamera] = gphoto2_camera) -> Devices:
    """Build every configured driver (nothing is opened until first used)."""
    links = {s.name: ModbusLink(s) for s in cfg.links}

    def build(what: str, make: Callable[[], Any]) -> Any:
        try:
            return make()
        except ValueError as exc:   # a map that does not fit the device kind, a bad unit id
            raise ConfigError(f"{cfg.source}: [devices.{what}] {exc}") from exc

    def device(dev, name: str) -> ModbusDevice:
        return ModbusDevice(links[dev.link], register_map(cfg, dev.map), dev.unit_id, name)

    frame = (build("frame", lambda: SerialLoadFrame(cfg.frame.port, frame_profile(cfg), cfg.frame.name))
             if cfg.frame else None)
    controllers = {c.channel: build(f"controllers ({c.channel})",
                                    lambda c=c: ModbusPressureController(device(c, c.channel)))
                   for c in cfg.controllers}
    v, st = cfg.valve, cfg.stage
    valve = (build("valve", lambda: ModbusValve(device(v, v.name), v.coil, v.open_when_energised))
             if v else None)
    stage = (build("stage", lambda: ModbusRotaryStage(device(st, st.name), st.tolerance_deg))
             if st else None)
    return Devices(frame, controllers, valve, stage, links, cfg.cameras, camera_factory)
