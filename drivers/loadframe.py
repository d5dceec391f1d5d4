"""Load frame over a serial line, driven by a command profile.

Load frames share no protocol, so a frame is described by a ``FrameProfile`` (shipped in
``drivers/profiles/*.toml``, loaded with ``photosoil_lab.config.load_config``): the port settings,
the terminator, and for each action the command template, the pattern of its reply and the unit
and scale of the value in it. One engine, ``SerialLoadFrame``, runs any profile.

Sign convention (the product's, whatever the frame's): a positive rate compresses the specimen
(the specimen shortens), displacement is positive in compression, load is positive in compression.

Each transaction: open the port if needed (with back-off), discard stale input, write the
command and terminator, then (if the command has a reply) read up to the reply terminator within
``timeout_s``. A reply that does not match the pattern, or silence, is retried ``retries`` times,
then raised with the bytes that came back. After a timeout the next command first waits one more
``timeout_s`` and discards what arrives, so a late reply is not taken as the answer to the next
question (a reply later than twice the timeout still could be: ASCII frames carry no sequence ids).
POSIX only (the reply wait selects on the port's file descriptor), as is gphoto2.
"""
from __future__ import annotations

import re
import select
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import serial

from drivers import units
from drivers.backoff import Backoff
from drivers.errors import (DeviceConnectionError, DeviceError, DeviceRejected, DeviceReplyError,
                            DeviceTimeout)

PROFILES_DIR = Path(__file__).parent / "profiles"

try:
    import termios
    # pyserial lets termios.error (not an OSError) through from tcflush on a dead port
    _LINK_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # not POSIX
    _LINK_ERRORS = (serial.SerialException, OSError)

__all__ = ["LoadFrame", "FrameReading", "FrameProfile", "FrameCommand", "SerialSettings",
           "SerialLoadFrame", "PROFILES_DIR"]


@dataclass(frozen=True)
class FrameReading:
    displacement_mm: float  # platen displacement since the last zero, compression positive
    load_kN: float          # axial load, compression positive


@runtime_checkable
class LoadFrame(Protocol):
    """What the service may ask of a load frame."""

    def read(self) -> FrameReading: ...
    def set_rate(self, mm_per_min: float) -> None: ...  # signed; 0 holds
    def hold(self) -> None: ...                          # stop the platen, keep control
    def stop(self) -> None: ...                          # stop the platen, end of motion
    def zero_displacement(self) -> None: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class SerialSettings:
    baudrate: int = 9600
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    terminator: str = "\r"        # appended to every command
    reply_terminator: str = "\r"  # ends every reply
    encoding: str = "ascii"
    timeout_s: float = 0.5        # longest wait for one reply
    retries: int = 1              # a silent or unrecognised reply is asked again this many times

    def __post_init__(self) -> None:
        if self.timeout_s <= 0 or self.retries < 0:
            raise ValueError("timeout_s must be > 0 and retries >= 0")
        if not self.reply_terminator:
            raise ValueError("reply_terminator must not be empty: replies could not be delimited")


@dataclass(frozen=True)
class FrameCommand:
    """One action: ``send`` is a ``str.format`` template (fields ``speed`` = |rate| and ``rate``
    = signed rate, both in ``unit`` divided by ``scale``); ``reply`` is a regex the whole reply must
    match, with a group named ``value`` for readings; device value × ``scale`` = value in ``unit``."""

    send: str
    reply: str | None = None
    unit: str | None = None
    scale: float = 1.0
    resolution: float | None = None  # smallest step the device accepts (set_speed), in unit/scale

    def __post_init__(self) -> None:
        if self.resolution is not None and self.resolution <= 0:
            raise ValueError("resolution must be > 0")
        if self.reply is not None:
            try:
                re.compile(self.reply)
            except re.error as exc:
                raise ValueError(f"reply pattern {self.reply!r} is not a valid regex: {exc}") from None
        try:
            self.send.format(speed=1.0, rate=1.0)
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"command template {self.send!r} uses an unknown field or format "
                             f"({exc}); allowed fields: speed, rate") from None
        if self.unit is not None:
            units.quantity(self.unit)
        if self.scale == 0:
            raise ValueError("scale must not be 0")

    def format(self, speed: float = 0.0, rate: float = 0.0) -> str:
        return self.send.format(speed=speed, rate=rate)


@dataclass(frozen=True)
class FrameProfile:
    name: str
    serial: SerialSettings
    read_displacement: FrameCommand
    read_load: FrameCommand
    set_speed: FrameCommand           # sets the speed; the direction comes from compress/extend
    compress: FrameCommand            # start moving in compression at the set speed
    extend: FrameCommand              # start moving in extension at the set speed
    stop: FrameCommand
    zero_displacement: FrameCommand
    hold: FrameCommand | None = None  # defaults to ``stop``
    zero_load: FrameCommand | None = None
    error_reply: str | None = None    # regex of an explicit refusal, e.g. '^ERR'
    confirm_writes: bool = False      # follow each unanswered command with read_displacement:
                                      # proves the frame is alive and has taken the command
    description: str = ""

    def __post_init__(self) -> None:
        for name, quantity in (("read_displacement", "length"), ("read_load", "force"),
                               ("set_speed", "rate")):
            cmd: FrameCommand = getattr(self, name)
            if cmd.unit is None:
                raise ValueError(f"{name}: a unit is required (a {quantity})")
            units.check_unit(cmd.unit, quantity)
        for name in ("read_displacement", "read_load"):
            cmd = getattr(self, name)
            if cmd.reply is None or "(?P<value>" not in cmd.reply:
                raise ValueError(f"{name}: reply must be a regex with a group named 'value'")
        if self.error_reply is not None:
            re.compile(self.error_reply)


class SerialLoadFrame:
    """A load frame on a serial port, run by ``profile``. Thread-safe (one transaction at a time)."""

    def __init__(self, port: str, profile: FrameProfile, name: str = "frame",
                 backoff: Backoff | None = None) -> None:
        self.port = port
        self.profile = profile
        self.name = name
        self._backoff = backoff or Backoff()
        self._serial: serial.Serial | None = None
        self._lock = threading.Lock()
        self._late_reply_possible = False  # after a timeout: the reply may still be on its way
        s = profile.serial
        self._term = s.terminator.encode(s.encoding)
        self._reply_term = s.reply_terminator.encode(s.encoding)
        self._error = re.compile(profile.error_reply) if profile.error_reply else None

    @property
    def device(self) -> str:
        return f"{self.name} ({self.profile.name})"

    # --- the LoadFrame interface -------------------------------------------------------------
    def read(self) -> FrameReading:
        p = self.profile
        return FrameReading(displacement_mm=self._read_value(p.read_displacement),
                            load_kN=self._read_value(p.read_load))

    def set_rate(self, mm_per_min: float) -> None:
        if mm_per_min == 0:
            self.hold()
            return
        cmd = self.profile.set_speed
        device_rate = units.from_base(mm_per_min, cmd.unit or "mm/min") / cmd.scale
        if cmd.resolution is not None:
            steps = abs(device_rate) / cmd.resolution
            if abs(steps - round(steps)) > 0.01 or round(steps) == 0:
                # rounding a shearing rate silently would double or zero it
                raise ValueError(f"{self.device}: rate {mm_per_min} mm/min cannot be sent; the "
                                 f"profile's set_speed has a resolution of {cmd.resolution} {cmd.unit}")
        self._transact(cmd, speed=abs(device_rate), rate=device_rate)
        self._transact(self.profile.compress if mm_per_min > 0 else self.profile.extend)

    def hold(self) -> None:
        self._transact(self.profile.hold or self.profile.stop)

    def stop(self) -> None:
        self._transact(self.profile.stop)

    def zero_displacement(self) -> None:
        self._transact(self.profile.zero_displacement)

    def zero_load(self) -> None:
        if self.profile.zero_load is None:
            raise DeviceError(self.device, self.port, "this profile has no zero_load command")
        self._transact(self.profile.zero_load)

    def close(self) -> None:
        with self._lock:
            self._close()

    # --- engine ------------------------------------------------------------------------------
    def _read_value(self, cmd: FrameCommand) -> float:
        match = self._transact(cmd)
        assert match is not None  # reading commands always have a reply pattern
        try:
            raw = float(match.group("value"))
        except ValueError:
            raise DeviceReplyError(self.device, self.port,
                                   f"reply to {cmd.format()!r} has a value that is not a number",
                                   match.string.encode()) from None
        return units.to_base(raw * cmd.scale, cmd.unit or "1")

    def _transact(self, cmd: FrameCommand, speed: float = 0.0, rate: float = 0.0) -> re.Match | None:
        text = cmd.format(speed=speed, rate=rate)
        request = text.encode(self.profile.serial.encoding) + self._term
        shown = repr(text)
        pattern = re.compile(cmd.reply) if cmd.reply is not None else None
        if pattern is None and self.profile.confirm_writes:
            confirm = self.profile.read_displacement
            request += confirm.format().encode(self.profile.serial.encoding) + self._term
            pattern = re.compile(confirm.reply or "")
            shown = f"{text!r} + {confirm.format()!r}"
        attempts = 1 + self.profile.serial.retries
        with self._lock:
            last: DeviceError | None = None
            for _ in range(attempts):
                port = self._ensure_open()
                try:
                    if self._late_reply_possible:
                        self._discard_late_reply(port)
                    port.reset_input_buffer()
                    port.write(request)
                    if pattern is None:
                        return None
                    raw = self._read_reply(port)
                except _LINK_ERRORS as exc:
                    cause = f"link broke during {shown} ({exc})"
                    self._broken(cause)
                    raise DeviceConnectionError(self.device, self.port, cause) from exc
                if not raw.endswith(self._reply_term):
                    self._late_reply_possible = True
                    last = DeviceTimeout(self.device, self.port,
                                         f"no complete reply to {shown} within "
                                         f"{self.profile.serial.timeout_s} s "
                                         f"({attempts} attempt{'s' if attempts > 1 else ''})", raw)
                    continue
                reply = raw[:-len(self._reply_term)].decode(
                    self.profile.serial.encoding, errors="replace").strip("\r\n")
                if self._error is not None and self._error.search(reply):
                    raise DeviceRejected(self.device, self.port, f"refused {shown}", raw)
                match = pattern.fullmatch(reply)
                if match is None:
                    last = DeviceReplyError(self.device, self.port,
                                            f"reply to {shown} does not match {pattern.pattern!r}",
                                            raw)
                    continue
                return match
            assert last is not None
            raise last

    def _read_reply(self, port: serial.Serial) -> bytes:
        """Bytes up to and including the reply terminator, or what came before the timeout."""
        buf = b""
        deadline = time.monotonic() + self.profile.serial.timeout_s
        while self._reply_term not in buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return buf
            ready, _, _ = select.select([port.fileno()], [], [], remaining)
            if ready:
                buf += port.read(max(1, port.in_waiting))
        end = buf.index(self._reply_term) + len(self._reply_term)
        return buf[:end]

    def _discard_late_reply(self, port: serial.Serial) -> None:
        """After a timeout, give the late reply ``timeout_s`` more to arrive, and throw it away."""
        end = time.monotonic() + self.profile.serial.timeout_s
        while (remaining := end - time.monotonic()) > 0:
            ready, _, _ = select.select([port.fileno()], [], [], remaining)
            if ready:
                port.read(max(1, port.in_waiting))
        self._late_reply_possible = False

    def _ensure_open(self) -> serial.Serial:
        if self._serial is not None:
            return self._serial
        if not self._backoff.ready():
            raise DeviceConnectionError(self.device, self.port, self._backoff.refusal("port not open"))
        s = self.profile.serial
        try:
            self._serial = serial.Serial(self.port, baudrate=s.baudrate, bytesize=s.bytesize,
                                         parity=s.parity, stopbits=s.stopbits, timeout=s.timeout_s,
                                         write_timeout=s.timeout_s, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            cause = f"cannot open the port ({exc})"
            self._backoff.failed(cause)
            raise DeviceConnectionError(self.device, self.port, cause) from exc
        self._backoff.succeeded()
        return self._serial

    def _broken(self, cause: str) -> None:
        self._close()
        self._backoff.failed(cause)

    def _close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
            self._serial = None
