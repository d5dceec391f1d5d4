"""The simulated load frame: a device behind a pty that speaks a shipped profile byte for byte.

Each dialect is written from the protocol's description, not from the profile file, so that a
wrong template or reply pattern in a profile shows up as a failing test. The frame moves the
world's platen and reads the world's load; it keeps its own load tare and set speed, as a real
frame's controller does.

Faults honoured (``sim.faults``): delay, no_reply, garble — on commands that have a reply.
``unplug()`` / ``plug()`` model a pulled USB cable; ``restart()`` a power cycle (the platen stops,
tare and speed are forgotten).
"""
from __future__ import annotations

import os
import queue
import re
import select
import shutil
import tempfile
import threading
import time
from pathlib import Path

from tests.fakes.faults import FaultPlan, VirtualSerialPort, garble

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


class TiniusOlsenDialect:
    """19200 8N1, CR. RL → load in kN ("12.3456"), RP → position in µm (integer), WV#.# speed in
    mm/min, WR run down (compression), WF run up, WS stop, WP zero position, WZ zero load.
    Write commands are not answered; unknown commands are ignored."""

    terminator = b"\r"

    def handle(self, sim: "LoadFrameSim", cmd: str) -> str | None:
        w = sim.world
        if cmd == "RL":
            return f"{w.axial_load_kN() - sim.tare_kN:.4f}"
        if cmd == "RP":
            return f"{round(w.platen_displacement_mm() * 1000):d}"
        if cmd.startswith("WV") and re.fullmatch(r"\d+\.\d", cmd[2:]):
            sim.speed_mm_per_min = float(cmd[2:])
            if sim.direction:
                w.set_platen_rate(sim.direction * sim.speed_mm_per_min)
        elif cmd in ("WR", "WF", "WS"):
            sim.direction = {"WR": 1, "WF": -1, "WS": 0}[cmd]
            w.set_platen_rate(sim.direction * sim.speed_mm_per_min)
        elif cmd == "WP":
            w.zero_platen()
        elif cmd == "WZ":
            sim.tare_kN = w.axial_load_kN()
        else:
            sim.unknown.append(cmd)
        return None


class ScpiDialect:
    """LF. MEAS:DISP? → "DISP <µm> UM", MEAS:LOAD? → "LOAD <N> N"; RATE <signed mm/min>, RUN,
    HOLD, STOP, TARE:DISP, TARE:LOAD → "OK"; anything else → "ERR <code> <text>"."""

    terminator = b"\n"

    def handle(self, sim: "LoadFrameSim", cmd: str) -> str | None:
        w = sim.world
        if cmd == "MEAS:DISP?":
            return f"DISP {w.platen_displacement_mm() * 1000:.3f} UM"
        if cmd == "MEAS:LOAD?":
            return f"LOAD {(w.axial_load_kN() - sim.tare_kN) * 1000:.3f} N"
        if cmd.startswith("RATE "):
            if not _NUMBER.fullmatch(cmd[5:]):
                return "ERR 2 BAD VALUE"
            sim.speed_mm_per_min = float(cmd[5:])
            if sim.direction:
                w.set_platen_rate(sim.speed_mm_per_min)
            return "OK"
        if cmd == "RUN":
            sim.direction = 1
            w.set_platen_rate(sim.speed_mm_per_min)
            return "OK"
        if cmd in ("HOLD", "STOP"):
            sim.direction = 0
            w.set_platen_rate(0.0)
            return "OK"
        if cmd == "TARE:DISP":
            w.zero_platen()
            return "OK"
        if cmd == "TARE:LOAD":
            sim.tare_kN = w.axial_load_kN()
            return "OK"
        sim.unknown.append(cmd)
        return "ERR 1 UNKNOWN COMMAND"


DIALECTS = {"tinius-olsen-ascii": TiniusOlsenDialect, "scpi-style-lf": ScpiDialect}


class LoadFrameSim:
    """A simulated frame on a virtual serial port; ``path`` is what the driver opens."""

    def __init__(self, world, profile: str = "tinius-olsen-ascii",
                 faults: FaultPlan | None = None) -> None:
        if profile not in DIALECTS:
            raise ValueError(f"no simulated frame speaks {profile!r} (known: {', '.join(DIALECTS)})")
        self.world = world
        self.profile = profile
        self.dialect = DIALECTS[profile]()
        self.faults = faults or FaultPlan()
        self.commands: list[str] = []   # every command received, in order
        self.unknown: list[str] = []
        self.tare_kN = 0.0
        self.speed_mm_per_min = 0.0
        self.direction = 0
        self._dir = tempfile.mkdtemp(prefix="photosoil-frame-")
        self.port = VirtualSerialPort(Path(self._dir) / "ttyFRAME0")
        self._requests: queue.Queue = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"frame-sim {profile}", daemon=True)
        self._thread.start()

    @property
    def path(self) -> str:
        return self.port.path

    # --- transport faults (run on the sim thread, which owns the fds) --------------------------
    def unplug(self) -> None:
        self._request(self.port.unplug)

    def plug(self) -> None:
        self._request(self.port.plug)

    def restart(self) -> None:
        def power_cycle() -> None:
            self.port.unplug()
            self.tare_kN, self.speed_mm_per_min, self.direction = 0.0, 0.0, 0
            self.world.set_platen_rate(0.0)
            self.port.plug()
        self._request(power_cycle)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5)
        self.port.unplug()
        os.close(self._wake_r)
        os.close(self._wake_w)
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "LoadFrameSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, fn) -> None:
        done = threading.Event()
        self._requests.put((fn, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout=5):
            raise RuntimeError("the simulated frame did not act on the request within 5 s")

    # --- the device loop ---------------------------------------------------------------------
    def _run(self) -> None:
        inbuf = b""
        pending: tuple[float, bytes] | None = None   # a delayed reply: (due, bytes)
        term = self.dialect.terminator
        while not self._stop.is_set():
            fd = self.port.master_fd
            timeout = 0.5 if pending is None else max(0.0, pending[0] - time.monotonic())
            watch = [self._wake_r] + ([fd] if fd is not None else [])
            ready, _, _ = select.select(watch, [], [], timeout)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
                while not self._requests.empty():
                    fn, done = self._requests.get()
                    fn()
                    inbuf, pending = b"", None
                    done.set()
                continue
            if fd is None:
                continue
            if pending is not None and time.monotonic() >= pending[0]:
                self._write(fd, pending[1])
                pending = None
            if fd in ready:
                try:
                    inbuf += os.read(fd, 4096)
                except OSError:
                    continue
            while pending is None and term in inbuf:
                line, inbuf = inbuf.split(term, 1)
                pending = self._answer(fd, line.decode("ascii", errors="replace").strip())

    def _answer(self, fd: int, cmd: str) -> tuple[float, bytes] | None:
        self.commands.append(cmd)
        reply = self.dialect.handle(self, cmd)
        if reply is None:
            return None
        out = reply.encode("ascii") + self.dialect.terminator
        if self.faults.take("no_reply") is not None:
            return None
        if self.faults.take("garble") is not None:
            out = garble(out, keep_suffix=self.dialect.terminator)
        delay = self.faults.take("delay")
        if delay is not None:
            return (time.monotonic() + float(delay.get("seconds", 1.0)), out)
        self._write(fd, out)
        return None

    @staticmethod
    def _write(fd: int, data: bytes) -> None:
        try:
            os.write(fd, data)
        except OSError:
            pass  # unplugged meanwhile
