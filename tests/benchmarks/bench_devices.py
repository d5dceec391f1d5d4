"""How many full readings per second one process sustains against the simulated devices.

A full reading is what the service polls: the load frame (displacement and load), every
pressure/volume controller (pressure, volume, target, status) and the drainage valve's state,
through the real drivers, over the pty and loopback links the fakes serve. The rig is the one
``config/rig.toml`` describes (controllers on an RTU bus, valve on TCP, frame on its own port).

    python tests/benchmarks/bench_devices.py [--config config/rig.toml] [--seconds 5]

The service needs at least 10 full readings per second.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from photosoil_lab.cmd_devices import SimulatedDevices  # noqa: E402
from photosoil_lab.rig_config import load_devices, open_devices  # noqa: E402


def full_reading(devices) -> None:
    devices.frame.read()
    for c in devices.controllers.values():
        c.read()
    devices.valve.state()


def bench(config: Path, seconds: float, transport: str | None) -> tuple[int, float]:
    cfg = load_devices(config)
    if transport:   # the same devices, every link of this kind (the fakes supply the ports)
        cfg = replace(cfg, links=tuple(replace(link, transport=transport, host="127.0.0.1",
                                               serial_port="simulated") for link in cfg.links))
    sim = SimulatedDevices(cfg)
    devices = open_devices(sim.config, sim.camera)
    try:
        full_reading(devices)   # connect everything before timing
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            full_reading(devices)
            n += 1
        return n, time.perf_counter() - t0
    finally:
        devices.close()
        sim.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "rig.toml")
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    n_ctrl = len(load_devices(args.config).controllers)
    print(f"full reading = frame + {n_ctrl} controllers + valve state, against the simulated devices")
    for label, transport in (("as configured (controllers RTU over a pty, valve TCP)", None),
                             ("every Modbus link RTU over a pty", "rtu"),
                             ("every Modbus link TCP on loopback", "tcp")):
        n, dt = bench(args.config, args.seconds, transport)
        print(f"  {label}: {n / dt:.1f} full readings/s ({n} in {dt:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
