"""Errors raised by every driver: each names the device, the port and what came back.

The service catches ``DeviceError`` and decides (retry later, pause the test, alarm); the
subclasses say *why*, so that a caller can tell a silent device from one that answered nonsense::

    frame (tinius-olsen-ascii) on /dev/ttyUSB0: no reply to 'RL' within 0.5 s; got b''
    cell (modbus rtu /dev/ttyUSB1 unit 1): exception response 2 (illegal data address) to
        read holding registers 0..3; got b'\\x01\\x83\\x02\\xc0\\xf1'
"""
from __future__ import annotations

__all__ = [
    "DeviceError", "DeviceConnectionError", "DeviceTimeout", "DeviceReplyError",
    "DeviceRejected", "DeviceStateError", "CameraError", "CameraBusyError", "CameraLostError",
    "CameraRefusedError", "NoCameraError",
]


class DeviceError(RuntimeError):
    """A device did not do what was asked. ``device`` and ``port`` say which; ``received``
    holds the bytes that came back (``b""`` for silence, ``None`` when not applicable)."""

    def __init__(self, device: str, port: str, what: str, received: bytes | None = None) -> None:
        self.device = device
        self.port = port
        self.what = what
        self.received = received
        got = "" if received is None else f"; got {received!r}"
        super().__init__(f"{device} on {port}: {what}{got}")


class DeviceConnectionError(DeviceError):
    """The link is down: the port cannot be opened, or it broke during a transaction."""


class DeviceTimeout(DeviceError):
    """The device did not answer (completely) within the timeout."""


class DeviceReplyError(DeviceError):
    """The device answered, but not with anything the profile or map recognises."""


class DeviceRejected(DeviceError):
    """The device answered with an explicit refusal (Modbus exception, ``ERR`` reply)."""


class DeviceStateError(DeviceError):
    """A command was accepted but the read-back disagrees (valve, stage, camera setting)."""


class CameraError(DeviceError):
    """A camera operation failed (gphoto2 error, timeout, failed recovery)."""


class CameraBusyError(CameraError):
    """The camera reported "I/O in progress" / "device busy": recoverable by re-initialising."""


class CameraLostError(CameraError):
    """The camera cannot be reached on its port (unplugged, switched off, claimed by another
    program): found again (by serial number) and re-opened, with back-off."""


class CameraRefusedError(CameraError, DeviceRejected):
    """The camera answered, refusing the request (a setting value it does not offer, a file it
    does not have): the session is fine and is kept."""


class NoCameraError(CameraError):
    """No camera is attached, or none matches the requested port or serial number."""
