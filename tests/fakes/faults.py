"""Fault injection for the simulated devices, and the unpluggable virtual serial port.

A test arms a fault on a fake's ``faults`` plan; the fake consumes it on the next request(s)::

    frame_sim.faults.arm("garble", count=2)        # the next two replies are garbled
    modbus_sim.faults.arm("exception", code=6)     # next request: exception response 6
    modbus_sim.faults.arm("no_reply", count=-1)    # silent until faults.clear()

Kinds (each fake's docstring says which it honours):
    delay (seconds=)   the reply is sent late
    no_reply           the request is received and not answered
    garble             the reply's bytes are corrupted (the line terminator kept, so a
                       serial driver sees a wrong reply rather than silence)
    exception (code=)  Modbus exception response
    busy               camera: "I/O in progress" on capture
    hang (seconds=)    camera: the next capture call blocks (that long, or until unhang())

Dropped connections and restarts are methods of each fake (``unplug``/``plug``,
``drop_connections``, ``restart``), because they act on the transport rather than on one reply.

Also here: ``VirtualSerialPort`` (a pty behind a stable symlink), ``LinePacing`` (how long bytes
take on a serial line, which a pty does not model) and ``OwnerCalls`` (hand work to the thread
that owns a fake's file descriptors).
"""
from __future__ import annotations

import os
import queue
import termios
import threading
import tty
from pathlib import Path
from typing import Any, Callable

KINDS = ("delay", "no_reply", "garble", "exception", "busy", "hang")


class FaultPlan:
    """Thread-safe counters of armed faults. ``count=-1`` keeps a fault armed until cleared."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._armed: dict[str, tuple[int, dict[str, Any]]] = {}
        self.fired: dict[str, int] = {}   # how many times each kind took effect

    def arm(self, kind: str, count: int = 1, **params: Any) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown fault {kind!r}: expected one of {KINDS}")
        if count == 0 or count < -1:
            raise ValueError(f"fault count {count}: expected a positive number, or -1 for always")
        with self._lock:
            self._armed[kind] = (count, params)

    def take(self, kind: str) -> dict[str, Any] | None:
        """Consume one occurrence of ``kind``: its parameters, or None when it is not armed."""
        with self._lock:
            if kind not in self._armed:
                return None
            count, params = self._armed[kind]
            if count == 1:
                del self._armed[kind]
            elif count > 1:
                self._armed[kind] = (count - 1, params)
            self.fired[kind] = self.fired.get(kind, 0) + 1
            return params

    def clear(self, kind: str | None = None) -> None:
        with self._lock:
            if kind is None:
                self._armed.clear()
            else:
                self._armed.pop(kind, None)


def garble(data: bytes, keep_suffix: bytes = b"") -> bytes:
    """Line noise: every byte of ``data`` (but a trailing ``keep_suffix``) flipped to junk."""
    kept = keep_suffix if keep_suffix and data.endswith(keep_suffix) else b""
    body = data[:len(data) - len(kept)]
    return (bytes((b ^ 0xA5) | 0x80 for b in body) or b"\xff") + kept


class VirtualSerialPort:
    """A pty reached through a stable symlink, as a USB adapter through /dev/serial/by-id/.

    The driver opens ``path`` with pyserial exactly as it would open the real adapter; the fake
    reads and writes ``master_fd``. ``unplug`` removes the link and closes the pty (the driver's
    open port then fails with an I/O error); ``plug`` makes a fresh pty at the same path. The
    fake keeps its own slave fd open so the master does not see a hang-up between driver opens.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self.master_fd: int | None = None
        self._slave_fd: int | None = None
        self.plug()

    @property
    def plugged(self) -> bool:
        return self.master_fd is not None

    def plug(self) -> None:
        if self.plugged:
            return
        master, slave = os.openpty()
        tty.setraw(slave)
        tmp = self.path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        self.master_fd, self._slave_fd = master, slave

    def flush_input(self) -> None:
        """Throw away what was written to the device side and not yet read."""
        if self._slave_fd is not None:
            termios.tcflush(self._slave_fd, termios.TCIFLUSH)

    def unplug(self) -> None:
        if os.path.lexists(self.path):
            os.unlink(self.path)
        for fd in (self.master_fd, self._slave_fd):
            if fd is not None:
                os.close(fd)
        self.master_fd = self._slave_fd = None


class LinePacing:
    """The timing of a serial line, which a pty does not have (it passes bytes at once).

    Each byte takes ``bits_per_byte`` bit times (start, 8 data, stop); a device starts its reply
    ``turnaround_s`` after the request's last byte (it must parse it and fetch the values); on
    Modbus RTU a frame ends with ``gap_chars`` character times of silence, which neither side
    may break (a real receiver needs it to see the frame end).
    """

    def __init__(self, baudrate: int, bits_per_byte: int = 10, turnaround_s: float = 0.005,
                 gap_chars: float = 0.0) -> None:
        if baudrate <= 0:
            raise ValueError(f"baud rate {baudrate}: expected > 0")
        self.baudrate = baudrate
        self.char_s = bits_per_byte / baudrate
        self.turnaround_s = turnaround_s
        self.gap_s = gap_chars * self.char_s

    def wire_s(self, n_bytes: int) -> float:
        return n_bytes * self.char_s


class OwnerCalls:
    """Run functions on the one thread that owns some file descriptors, and wait for them.

    A fake's I/O thread selects on ``wake_fd`` besides its ports and calls ``run_pending()``
    when it is readable; another thread's ``call(fn)`` returns once ``fn`` has run there (so no
    fd is closed under a ``select``), re-raising what ``fn`` raised.
    """

    def __init__(self, owner: str) -> None:
        self.owner = owner
        self._queue: queue.Queue = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()

    @property
    def wake_fd(self) -> int:
        return self._wake_r

    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> None:
        done = threading.Event()
        box: dict[str, BaseException] = {}
        self._queue.put((fn, done, box))
        self.wake()
        if not done.wait(timeout=timeout_s):
            raise RuntimeError(f"{self.owner} did not act on the request within {timeout_s} s")
        if "error" in box:
            raise box["error"]

    def wake(self) -> None:
        os.write(self._wake_w, b"x")

    def run_pending(self) -> None:
        os.read(self._wake_r, 64)
        while not self._queue.empty():
            fn, done, box = self._queue.get()
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 — handed to the caller
                box["error"] = exc
            finally:
                done.set()

    def close(self) -> None:
        os.close(self._wake_r)
        os.close(self._wake_w)
