"""The simulated load frame: a device behind a pty that speaks a shipped profile byte for byte.

Each dialect is written from the protocol's description, not from the profile file, so that a
wrong template or reply pattern in a profile shows up as a failing test. The frame moves the
world's platen and reads the world's load; it keeps its own load tare and set speed, as a real
frame's controller does.

The pty passes bytes at once, so the frame keeps a real line's time itself (``LinePacing``):
a command is taken when its last byte would have arrived at the frame's baud rate, the reply
starts ``turnaround_s`` later and is handed over when its last byte would have gone out. The
frame does one command at a time, in order, as a frame's controller does.

Faults honoured (``sim.faults``): delay, no_reply, garble — on commands that have a reply. A
delayed reply is worked out when the command arrives and sent late, so it carries the values of
that moment. ``unplug()`` / ``plug()`` model a pulled USB cable; ``restart()`` a power cycle (the
platen stops, tare and speed are forgotten).
"""
from __future__ import annotations

import os
import re
import select
import shutil
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

from tests.fakes.faults import FaultPlan, LinePacing, OwnerCalls, VirtualSerialPort, garble

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


class TiniusOlsenDialect:
    """19200 8N1, CR. RL → load in kN ("12.3456"), RP → position in µm (integer), WV#.# speed in
    mm/min, WR run down (compression), WF run up, WS stop, WP zero position, WZ zero load.
    Write commands are not answered; unknown commands are ignored."""

    terminator = b"\r"
    baudrate = 19200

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
    baudrate = 115200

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
                 faults: FaultPlan | None = None, baudrate: int | None = None,
                 turnaround_s: float = 0.005) -> None:
        if profile not in DIALECTS:
            raise ValueError(f"no simulated frame speaks {profile!r} (known: {', '.join(DIALECTS)})")
        self.world = world
        self.profile = profile
        self.dialect = DIALECTS[profile]()
        self.pacing = LinePacing(baudrate or self.dialect.baudrate, turnaround_s=turnaround_s)
        self.faults = faults or FaultPlan()
        self.commands: list[str] = []   # every command received, in order
        self.unknown: list[str] = []
        self.tare_kN = 0.0
        self.speed_mm_per_min = 0.0
        self.direction = 0
        self._dir = tempfile.mkdtemp(prefix="photosoil-frame-")
        self.port = VirtualSerialPort(Path(self._dir) / "ttyFRAME0")
        self._calls = OwnerCalls(f"the simulated frame ({profile})")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"frame-sim {profile}", daemon=True)
        self._thread.start()

    @property
    def path(self) -> str:
        return self.port.path

    # --- transport faults (run on the sim thread, which owns the fds) --------------------------
    def unplug(self) -> None:
        self._calls.call(self.port.unplug)

    def plug(self) -> None:
        self._calls.call(self.port.plug)

    def restart(self) -> None:
        def power_cycle() -> None:
            self.port.unplug()
            self.tare_kN, self.speed_mm_per_min, self.direction = 0.0, 0.0, 0
            self.world.set_platen_rate(0.0)
            self.port.plug()
        self._calls.call(power_cycle)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._calls.wake()
        self._thread.join(timeout=5)
        self.port.unplug()
        self._calls.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "LoadFrameSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the device loop ---------------------------------------------------------------------
    def _run(self) -> None:
        term, pace = self.dialect.terminator, self.pacing
        rx = b""                                   # received, not yet a whole command
        rx_end = 0.0                               # when the last byte so far came off the wire
        commands: deque[tuple[float, str]] = deque()  # whole commands, each with its arrival
        reply: tuple[float, bytes] | None = None   # the reply going out: (all sent by, bytes)
        busy_until = 0.0
        while not self._stop.is_set():
            fd = self.port.master_fd
            if reply is not None:
                due: float | None = reply[0]
            elif commands:
                due = max(commands[0][0], busy_until)
            else:
                due = None
            timeout = 0.5 if due is None else max(0.0, due - time.monotonic())
            watch = [self._calls.wake_fd] + ([fd] if fd is not None else [])
            ready, _, _ = select.select(watch, [], [], timeout)
            if self._calls.wake_fd in ready:
                self._calls.run_pending()
                rx, commands, reply = b"", deque(), None
                continue
            if fd is None:
                continue
            now = time.monotonic()
            if fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    data = b""
                rx_end = max(now, rx_end) + pace.wire_s(len(data))
                rx += data
                while term in rx:
                    line, rx = rx.split(term, 1)
                    arrived = rx_end - pace.wire_s(len(rx))
                    commands.append((arrived, line.decode("ascii", errors="replace").strip()))
            if reply is not None and now >= reply[0]:
                self._write(fd, reply[1])
                reply = None
            if reply is None and commands and now >= max(commands[0][0], busy_until):
                _, cmd = commands.popleft()
                out, delay_s = self._answer(cmd)   # worked out now, whenever it is sent
                start = now + pace.turnaround_s + delay_s
                busy_until = now + pace.turnaround_s
                if out is not None:
                    reply = (start + pace.wire_s(len(out)), out)

    def _answer(self, cmd: str) -> tuple[bytes | None, float]:
        """The reply to ``cmd`` (None: none) and how much later than usual it is sent."""
        self.commands.append(cmd)
        reply = self.dialect.handle(self, cmd)
        if reply is None:
            return None, 0.0
        out = reply.encode("ascii") + self.dialect.terminator
        if self.faults.take("no_reply") is not None:
            return None, 0.0
        if self.faults.take("garble") is not None:
            out = garble(out, keep_suffix=self.dialect.terminator)
        delay = self.faults.take("delay")
        return out, 0.0 if delay is None else float(delay.get("seconds", 1.0))

    @staticmethod
    def _write(fd: int, data: bytes) -> None:
        try:
            os.write(fd, data)
        except OSError:
            pass  # unplugged meanwhile
