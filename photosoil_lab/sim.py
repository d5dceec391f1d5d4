"""The one place that builds simulated rigs from ``tests/fakes``: the world for ``photosoil demo``
and the simulated devices for ``photosoil devices --simulate`` and the device benchmark.

Nothing else in the product imports the simulation. An install without ``tests/fakes`` raises
``SimulationUnavailable``.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

from drivers.camera import CameraInfo, TetheredCamera
from photosoil_lab.config import ConfigError
from photosoil_lab.rig_config import CameraConfig, DevicesConfig, frame_profile, register_map

__all__ = ["SimulationUnavailable", "simulated_world", "SimulatedDevices"]


class SimulationUnavailable(ConfigError):
    """The simulation is not installed (no ``tests/fakes``: not a source checkout). A
    ``ConfigError``, so that the command line reports it and exits 2, as for a rig file it
    cannot use."""


def _fakes(command: str):
    try:
        import tests.fakes.camera_sim as camera_sim
        import tests.fakes.clock as clock
        import tests.fakes.loadframe_sim as loadframe_sim
        import tests.fakes.modbus_sim as modbus_sim
        import tests.fakes.world as world
    except ImportError as exc:   # installed without the tests package
        raise SimulationUnavailable(f"{command} needs the simulation (tests/fakes): run it from "
                                    f"a source checkout ({exc})") from exc
    return camera_sim, clock, loadframe_sim, modbus_sim, world


def simulated_world(world_toml: str | Path | None = None, targets_toml: str | Path | None = None,
                    clock=None):
    world = _fakes("photosoil demo")[-1]
    return world.load_world(world_toml, targets_toml, clock=clock)


class SimulatedDevices:
    """The fakes for every device a rig file configures, and the config rewritten to reach them.

    Each fake speaks the configured profile or map at the configured baud rate. The simulated
    devices share this machine's CPU with the drivers, so every reply timeout is raised to at
    least ``min_timeout_s``: a busy machine must not turn a happy path into a timeout.
    """

    def __init__(self, cfg: DevicesConfig, clock_speed: float = 1.0,
                 min_timeout_s: float = 2.0) -> None:
        self._closers: list[Callable[[], None]] = []
        try:
            self._start(cfg, clock_speed, min_timeout_s)
        except BaseException:
            self.close()
            raise

    def _start(self, cfg: DevicesConfig, clock_speed: float, min_timeout_s: float) -> None:
        camera_sim, clock, loadframe_sim, modbus_sim, world = _fakes("the simulated devices")
        self.world = world.default_world(clock=clock.SimClock(speed=clock_speed))
        self._backends = {
            c.name: camera_sim.SimCameraBackend(
                self.world, camera=i, scale=0.02, name=c.name,
                info=CameraInfo("Simulated DSLR", c.port or f"sim:{i}", c.serial or f"SIM{i:04d}"))
            for i, c in enumerate(cfg.cameras)}
        frame = cfg.frame
        if frame is not None:
            profile = frame_profile(cfg)
            if profile.name not in loadframe_sim.DIALECTS:
                raise ConfigError(f"{cfg.source}: [devices.frame] profile {profile.name!r}: no "
                                  f"simulated frame speaks it (simulated: "
                                  f"{', '.join(loadframe_sim.DIALECTS)})")
            sim = loadframe_sim.LoadFrameSim(self.world, profile.name,
                                             baudrate=profile.serial.baudrate)
            self._closers.append(sim.close)
            self.frame_sim = sim
            timeout_s = max(frame.timeout_s or profile.serial.timeout_s, min_timeout_s)
            frame = replace(frame, port=sim.path, timeout_s=timeout_s)
        links = []
        self.modbus_sims = {}
        for link in cfg.links:
            SimUnit = modbus_sim.SimUnit
            units = [SimUnit(c.unit_id, register_map(cfg, c.map), "controller", channel=c.channel)
                     for c in cfg.controllers if c.link == link.name]
            if cfg.valve and cfg.valve.link == link.name:
                v = cfg.valve
                units.append(SimUnit(v.unit_id, register_map(cfg, v.map), "valve", coil=v.coil,
                                     open_when_energised=v.open_when_energised))
            if cfg.stage and cfg.stage.link == link.name:
                units.append(SimUnit(cfg.stage.unit_id, register_map(cfg, cfg.stage.map), "stage"))
            msim = modbus_sim.ModbusSim(self.world, units, transport=link.transport,
                                        baudrate=link.baudrate)
            self._closers.append(msim.close)
            self.modbus_sims[link.name] = msim
            link = replace(link, timeout_s=max(link.timeout_s, min_timeout_s))
            links.append(replace(link, host="127.0.0.1", tcp_port=msim.tcp_port)
                         if link.transport == "tcp" else replace(link, serial_port=msim.path))
        self.config = replace(cfg, frame=frame, links=tuple(links))

    def camera(self, cam_cfg: CameraConfig) -> TetheredCamera:
        """The camera ``cam_cfg`` names; unplugged and replugged, it is found again by serial."""
        return TetheredCamera(self._backends[cam_cfg.name], cam_cfg.name,
                              cam_cfg.call_timeout_s, cam_cfg.busy_retries,
                              discover=lambda: [b for b in self._backends.values() if b.plugged])

    def close(self) -> None:
        """Stop every fake, even when one of them fails to stop (the first error is raised)."""
        errors = []
        for close in reversed(self._closers):
            try:
                close()
            except Exception as exc:  # noqa: BLE001 — re-raised below, after the rest
                errors.append(exc)
        self._closers.clear()
        if errors:
            for other in errors[1:]:
                errors[0].add_note(f"also failed while closing: {other!r}")
            raise errors[0]
