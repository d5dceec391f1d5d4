"""The simulated tethered camera: a ``drivers.camera.CameraBackend`` over the world's renderer.

It behaves the way the gphoto2 failures reported upstream describe, so that the shared capture
sequence in ``drivers.camera.TetheredCamera`` is tested against them:
- every capture leaves a "capture_complete" event queued; capturing again with events still
  pending fails with "I/O in progress" (so the sequence must drain events first);
- photos stay on the card until deleted; a full card (``card_capacity``) reports "device busy"
  on capture, as libgphoto2 #660 does after 32 captures (so the sequence must delete);
- settings accept only their listed choices, like a real camera's radio widgets.

The photo is rendered when the shutter fires, from the world at the stage's current angle, and
stored as PNG. Errors name the camera as the rig file does (``name``), like the gphoto2 backend.
Faults honoured (``faults``): busy (the next N captures fail "I/O in progress"), hang (seconds=:
the next capture blocks that long, or until ``unhang()``). ``unplug()`` ends the session: calls
fail with an I/O error and a new session cannot be opened ("could not find the device");
``plug()`` brings the camera back on a new port, as a replugged USB camera is renumbered.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import replace
from typing import Callable

import cv2
import numpy as np

from drivers.camera import CameraInfo
from drivers.errors import CameraBusyError, CameraError, CameraLostError, CameraRefusedError
from tests.fakes.faults import FaultPlan

CHOICES = {
    "iso": ("100", "200", "400", "800", "1600"),
    "shutterspeed": ("1/250", "1/125", "1/60", "1/30", "1/15", "1/8", "1/4"),
    "aperture": ("4", "5.6", "8", "11", "16", "22"),
    "imageformat": ("Large Fine JPEG", "RAW", "RAW + Large Fine JPEG"),
    "capturetarget": ("Internal RAM", "Memory card"),
}
DEFAULTS = {"iso": "100", "shutterspeed": "1/60", "aperture": "8", "imageformat": "Large Fine JPEG",
            "capturetarget": "Internal RAM"}


class SimCameraBackend:
    def __init__(self, world, camera: int = 0, info: CameraInfo | None = None,
                 faults: FaultPlan | None = None, scale: float = 0.05, card_capacity: int = 32,
                 render: Callable[[], np.ndarray] | None = None, name: str = "camera") -> None:
        self.world = world
        self.camera = camera
        self.name = name
        self.info = info or CameraInfo("Simulated DSLR", f"sim:{camera}", f"SIM{camera:04d}")
        self._first_port = self.info.port
        self.replugs = 0
        self.faults = faults or FaultPlan()
        self.scale = scale
        self.card_capacity = card_capacity
        self._render = render or (lambda: world.render_current_view(scale=self.scale, camera=camera))
        self.card: dict[tuple[str, str], bytes] = {}
        self.config = dict(DEFAULTS, serialnumber=self.info.serial)
        self.events: deque[str] = deque()
        self.session = False
        self.plugged = True
        self.inits = 0
        self.shots = 0
        self.capture_angles: list[float] = []   # stage angle when each shutter fired
        self._lock = threading.Lock()
        self._unhang = threading.Event()

    def _error(self, what: str, code: int, text: str, cls: type[CameraError] = CameraError):
        return cls(self.name, self.info.port, f"{what}: gphoto2 error {code} ({text})")

    def _check(self, what: str) -> None:
        if not self.plugged:   # what libgphoto2 says when the cable is pulled mid-session
            raise self._error(what, -7, "I/O problem", CameraBusyError)
        if not self.session:
            raise self._error(what, -1, "session is not initialised")

    def unplug(self) -> None:
        self.plugged = False

    def plug(self) -> None:
        """Back on the USB bus, under a new device number: a new port (listed with the serial
        number, as ``list_cameras(read_serials=True)`` lists a camera)."""
        if not self.plugged:
            self.plugged = True
            self.session = False
            self.replugs += 1
            self.info = replace(self.info, port=f"{self._first_port}.{self.replugs}",
                                serial=self.config.get("serialnumber", self.info.serial))

    def unhang(self) -> None:
        """Let a hung capture return now."""
        self._unhang.set()

    # --- CameraBackend -------------------------------------------------------------------------
    def init(self) -> None:
        if not self.plugged:
            raise self._error("init", -52, "Could not find the requested device on the USB port",
                              CameraLostError)
        self.session = True
        self.inits += 1
        self.events.clear()

    def exit(self) -> None:
        self.session = False

    def wait_for_event(self, timeout_ms: int) -> str:
        self._check("wait_for_event")
        if self.events:
            return self.events.popleft()
        time.sleep(min(timeout_ms, 2) / 1000)
        return "timeout"

    def trigger_capture(self) -> tuple[str, str]:
        self._check("capture")
        hang = self.faults.take("hang")
        if hang is not None:
            self._unhang.clear()
            self._unhang.wait(float(hang.get("seconds", 1.0)))
        if self.events:
            raise self._error("capture", -110, "I/O in progress", CameraBusyError)
        if self.faults.take("busy") is not None:
            raise self._error("capture", -110, "I/O in progress", CameraBusyError)
        if len(self.card) >= self.card_capacity:
            raise self._error("capture", -110, "PTP Device Busy", CameraBusyError)
        self.capture_angles.append(self.world.stage_angle_deg())
        ok, png = cv2.imencode(".png", self._render())
        assert ok
        self.shots += 1
        key = ("/store_00020001/DCIM/100SIMCM", f"IMG_{self.shots:04d}.png")
        self.card[key] = png.tobytes()
        self.events.append("capture_complete")
        return key

    def file_get(self, folder: str, name: str) -> bytes:
        self._check("file_get")
        try:
            return self.card[(folder, name)]
        except KeyError:
            raise self._error("file_get", -108, "File not found", CameraRefusedError) from None

    def file_delete(self, folder: str, name: str) -> None:
        self._check("file_delete")
        if self.card.pop((folder, name), None) is None:
            raise self._error("file_delete", -108, "File not found", CameraRefusedError)

    def config_names(self) -> set[str]:
        self._check("get_config")
        return set(self.config)

    def get_config(self, name: str) -> str:
        self._check(f"read {name}")
        if name not in self.config:
            raise self._error(f"read {name}", -2, "Bad parameters", CameraRefusedError)
        return self.config[name]

    def set_config(self, name: str, value: str) -> None:
        self._check(f"set {name}")
        if value not in CHOICES.get(name, ()):
            raise self._error(f"set {name}", -2, "Bad parameters", CameraRefusedError)
        self.config[name] = value
