"""``photosoil devices --config config/rig.toml``: list what is attached, read each device once.

With ``--simulate`` the rig file's devices are stood in for by the simulated ones
(``photosoil_lab.sim.SimulatedDevices``: a frame on a pty, Modbus servers on loopback or a pty,
simulated cameras), each speaking the configured profile or map; the same drivers then talk to
them.
"""
from __future__ import annotations

import argparse
import glob
import logging
import sys
from typing import Callable

from drivers.errors import DeviceError
from photosoil_lab.rig_config import DevicesConfig, load_devices, open_devices
from photosoil_lab.sim import SimulatedDevices


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("devices", help="list attached devices and read each once",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="rig file with a [devices] section")
    p.add_argument("--simulate", action="store_true",
                   help="stand simulated devices in for the configured ones")
    p.set_defaults(func=run)


def run(args) -> int:
    # the drivers' errors carry what pymodbus would log, with the device's name on it
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    cfg = load_devices(args.config)
    out = sys.stdout
    sim = None
    if args.simulate:
        sim = SimulatedDevices(cfg)
        cfg, camera_factory = sim.config, sim.camera
    else:
        camera_factory = None
    try:
        print(f"photosoil devices: {args.config}" + (" (simulated)" if sim else ""), file=out)
        print("found", file=out)
        for line in _found(cfg, simulated=sim is not None):
            print(f"  {line}", file=out)
        print("devices", file=out)
        results = _read_all(cfg, camera_factory)
        width = max((len(name) for name, *_ in results), default=0)
        for name, where, ok, text in results:
            # a failure's message already names the device and the port
            print(f"  {name:<{width}}  " + (f"ok      {where}: {text}" if ok else f"FAILED  {text}"),
                  file=out)
        answered = sum(ok for _, _, ok, _ in results)
        print(f"{answered} of {len(results)} devices answered", file=out)
        return 0 if answered == len(results) else 1
    finally:
        if sim is not None:
            sim.close()


def _found(cfg: DevicesConfig, simulated: bool) -> list[str]:
    if simulated:
        ports = [p for p in ([cfg.frame.port] if cfg.frame else []) +
                 [link.serial_port for link in cfg.links if link.transport == "rtu"]]
        return [f"serial ports: {', '.join(ports) or 'none'}", "cameras: simulated"]
    ports = sorted(set(glob.glob("/dev/serial/by-id/*") + glob.glob("/dev/ttyUSB*") +
                       glob.glob("/dev/ttyACM*")))
    lines = [f"serial ports: {', '.join(ports) or 'none'}"]
    try:
        from drivers.gphoto2_backend import list_cameras
        cams = list_cameras()
        lines.append("cameras (gphoto2): " + (", ".join(f"{c.model} on {c.port}" for c in cams)
                                              or "none"))
    except DeviceError as exc:
        lines.append(f"cameras (gphoto2): {exc.what}")
    return lines


def _read_all(cfg: DevicesConfig, camera_factory) -> list[tuple[str, str, bool, str]]:
    devices = open_devices(cfg, camera_factory) if camera_factory else open_devices(cfg)
    results = []

    def attempt(name: str, where: str, read: Callable[[], str]) -> None:
        try:
            results.append((name, where, True, read()))
        except (DeviceError, ValueError) as exc:
            results.append((name, where, False, str(exc)))

    try:
        if devices.frame is not None:
            f = devices.frame

            def read_frame() -> str:
                r = f.read()
                return f"displacement {r.displacement_mm:.3f} mm, load {r.load_kN:.4f} kN"
            attempt(f.name, f"{f.profile.name} on {f.port}", read_frame)
        for channel, c in devices.controllers.items():
            def read_controller(c=c) -> str:
                r = c.read()
                return (f"pressure {r.pressure_kPa:.2f} kPa (target {r.target_kPa:.2f}), "
                        f"volume {r.volume_mm3:.0f} mm3, status {','.join(r.status) or '-'}")
            attempt(channel, f"{c.device.map.name} on {c.device.port}", read_controller)
        if devices.valve is not None:
            v = devices.valve
            attempt(v.name, f"{v.device.map.name} coil {v.point} on {v.device.port}",
                    lambda: "open" if v.state() else "closed")
        if devices.stage is not None:
            s = devices.stage
            attempt(s.name, f"{s.device.map.name} on {s.device.port}",
                    lambda: f"{s.position_deg():.2f} deg" + (", in position" if s.in_position() else ""))
        for cam_cfg in cfg.cameras:
            def read_camera(name=cam_cfg.name) -> str:
                cam = devices.camera(name)
                settings = ", ".join(f"{k} {v}" for k, v in cam.settings().items())
                return f"{cam.info.model} serial {cam.info.serial or '?'}: {settings}"
            attempt(cam_cfg.name, cam_cfg.port or (f"serial {cam_cfg.serial}" if cam_cfg.serial
                                                    else "gphoto2"), read_camera)
    finally:
        devices.close()
    return results
