"""How many full readings per second one process sustains against the simulated devices.

A full reading is what the service polls, ``Devices.read()``: the load frame (displacement and
load), every pressure/volume controller (pressure, volume, status; the target as read back) and
the drainage valve's state, through the real drivers, over the pty and loopback links the fakes
serve. The rig is the one ``config/rig.toml`` describes (controllers on an RS-485 bus at 19200
baud, valve on TCP, frame on its own port at its profile's baud rate). The fakes pace the serial
lines as real ones run: 10 bits a byte at the configured baud rate, 5 ms device turnaround, and
3.5 characters of silence after each Modbus RTU frame; TCP on loopback is not paced.

    python tests/benchmarks/bench_devices.py [--config config/rig.toml] [--seconds 5]

The service needs at least 10 full readings per second. The "one after the other" column reads
the same devices without the poll's threads, for comparison.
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

from photosoil_lab.rig_config import load_devices, open_devices  # noqa: E402
from photosoil_lab.sim import SimulatedDevices  # noqa: E402


def sequential_reading(devices) -> None:
    devices.frame.read()
    for c in devices.controllers.values():
        c.read()
    devices.valve.state()


def parallel_reading(devices) -> None:
    r = devices.read()
    if r.errors:
        raise RuntimeError(f"a reading failed: {r.errors}")


def bench(config: Path, seconds: float, transport: str | None, read) -> tuple[int, float]:
    cfg = load_devices(config)
    if transport:   # the same devices, every link of this kind (the fakes supply the ports)
        cfg = replace(cfg, links=tuple(replace(link, transport=transport, host="127.0.0.1",
                                               serial_port="simulated") for link in cfg.links))
    sim = SimulatedDevices(cfg)
    devices = open_devices(sim.config, sim.camera)
    try:
        read(devices)   # connect everything before timing
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            read(devices)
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
    cfg = load_devices(args.config)
    bauds = ", ".join(f"{link.name} {link.baudrate}" for link in cfg.links if link.transport == "rtu")
    print(f"full reading = frame + {len(cfg.controllers)} controllers + valve state, against the "
          f"simulated devices (RTU baud: {bauds or 'none'})")
    print(f"  {'':58s} {'Devices.read()':>16s} {'one after the other':>20s}")
    for label, transport in (("as configured (controllers RTU over a pty, valve TCP)", None),
                             ("every Modbus link RTU over a pty", "rtu"),
                             ("every Modbus link TCP on loopback", "tcp")):
        n, dt = bench(args.config, args.seconds, transport, parallel_reading)
        m, dt_seq = bench(args.config, args.seconds, transport, sequential_reading)
        print(f"  {label:58s} {n / dt:11.1f} /s {m / dt_seq:15.1f} /s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
