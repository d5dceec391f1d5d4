"""Tethered cameras: one capture sequence shared by the gphoto2 driver and the simulated camera.

``TetheredCamera`` is the camera the service uses. It runs every step on a ``CameraBackend`` —
the handful of primitive operations a camera session offers — with a timeout on each call:

    capture(path) = drain pending events → trigger capture → file_get → save → delete on camera

(python-gphoto2's ``examples/time_lapse.py`` pattern). Recovery, by what went wrong:
- "I/O in progress" / "device busy" (``CameraBusyError``; python-gphoto2 #65, libgphoto2 #660):
  re-initialise the session and try again, ``busy_retries`` times, then a ``CameraBusyError``
  that says what to do;
- a call that does not return within ``call_timeout_s``: ``CameraError``; further calls are
  refused until the stuck call has returned, then the session is re-opened;
- any other camera error but a refusal (``CameraRefusedError``: a setting it does not offer),
  e.g. the cable pulled: the session is re-opened on the next call, with back-off. A replugged
  camera comes back on a new USB port, so ``discover`` (when given) lists the cameras attached
  now and the one with this camera's serial number is taken; the settings applied through
  ``apply_settings`` are applied again. Calls during the back-off fail at once, saying why.
Settings changed through ``apply_settings`` are restored on ``close``.

The gphoto2 session is ``drivers.gphoto2_backend.Gphoto2Backend``; ``list_cameras`` and
``open_camera`` there find cameras by port (``usb:001,007``) or serial number (they are also
importable from here). Several cameras can be open at once, each on its own port.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

from drivers.backoff import Backoff
from drivers.errors import (CameraBusyError, CameraError, CameraLostError, CameraRefusedError,
                            DeviceStateError, NoCameraError)

__all__ = ["Camera", "CameraBackend", "CameraInfo", "TetheredCamera", "Gphoto2Backend",
           "list_cameras", "open_camera", "choose_camera", "SETTING_NAMES"]

# logical setting -> config names that cameras use for it (Canon first, then Nikon/Sony)
SETTING_NAMES: dict[str, tuple[str, ...]] = {
    "iso": ("iso", "isospeed"),
    "shutter": ("shutterspeed", "shutterspeed2", "exposuretime"),
    "aperture": ("aperture", "f-number", "fnumber"),
    "image_format": ("imageformat", "imagequality"),
    "capture_target": ("capturetarget",),
}
MAX_DRAIN_EVENTS = 100


@dataclass(frozen=True)
class CameraInfo:
    model: str
    port: str          # gphoto2 port, e.g. "usb:001,007"
    serial: str = ""   # empty when not read


@runtime_checkable
class Camera(Protocol):
    """What the service may ask of a camera."""

    info: CameraInfo

    def settings(self) -> dict[str, str]: ...
    def apply_settings(self, settings: Mapping[str, str]) -> dict[str, str]: ...
    def capture(self, path: str | Path) -> Path: ...
    def close(self) -> None: ...


@runtime_checkable
class CameraBackend(Protocol):
    """The primitive operations of one camera session. Errors: ``CameraBusyError`` for the
    recoverable busy states, ``CameraLostError`` when the camera is not on its port,
    ``CameraRefusedError`` for a refused request, ``CameraError`` for anything else."""

    info: CameraInfo

    def init(self) -> None: ...
    def exit(self) -> None: ...
    def wait_for_event(self, timeout_ms: int) -> str: ...  # "timeout" when nothing is pending
    def trigger_capture(self) -> tuple[str, str]: ...       # (folder, name) on the camera
    def file_get(self, folder: str, name: str) -> bytes: ...
    def file_delete(self, folder: str, name: str) -> None: ...
    def config_names(self) -> set[str]: ...
    def get_config(self, name: str) -> str: ...
    def set_config(self, name: str, value: str) -> None: ...


class TetheredCamera:
    def __init__(self, backend: CameraBackend, name: str = "camera", call_timeout_s: float = 10.0,
                 busy_retries: int = 2,
                 discover: Callable[[], Sequence[CameraBackend]] | None = None,
                 backoff: Backoff | None = None) -> None:
        self.backend = backend
        self.name = name
        self.call_timeout_s = call_timeout_s
        self.busy_retries = busy_retries
        self._discover = discover
        self._backoff = backoff or Backoff(initial_s=0.5, max_s=10.0)
        self._lock = threading.Lock()
        self._stuck: threading.Thread | None = None
        self._stuck_what = ""
        self._original: dict[str, str] = {}   # config name -> value before apply_settings
        self._applied: dict[str, str] = {}    # config name -> value apply_settings set
        self._undeleted: list[tuple[str, str]] = []
        self._suspect: CameraError | None = None  # why the session must be re-opened
        self._serial = backend.info.serial
        self._open = False
        self._call("init", backend.init)
        self._learn_serial()
        self._open = True

    @property
    def info(self) -> CameraInfo:
        return replace(self.backend.info, serial=self._serial)

    @property
    def port(self) -> str:
        return self.backend.info.port

    # --- the Camera interface ----------------------------------------------------------------
    def settings(self) -> dict[str, str]:
        with self._lock:
            return self._guarded(self._read_settings)

    def apply_settings(self, settings: Mapping[str, str]) -> dict[str, str]:
        """Set each logical setting, read it back, and return what the camera now reports."""
        with self._lock:
            return self._guarded(self._apply, settings)

    def capture(self, path: str | Path) -> Path:
        """Take one photo and save it at ``path`` (written whole, then renamed into place)."""
        with self._lock:
            return self._guarded(self._capture, Path(path))

    def close(self) -> None:
        with self._lock:
            if not self._open:
                return
            self._open = False
            try:
                if self._original:
                    self._ensure_session()
                    for name, value in self._original.items():
                        self._call(f"restore {name}", self.backend.set_config, name, value)
            finally:
                if self._stuck is None or not self._stuck.is_alive():
                    try:
                        self._call("exit", self.backend.exit)
                    except CameraError:
                        if self._suspect is None:
                            raise  # a lost camera's session cannot be closed cleanly: expected

    # --- sequencing --------------------------------------------------------------------------
    def _guarded(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one operation on a working session; a camera error other than a refusal makes
        the next operation re-open the session."""
        self._ensure_session()
        try:
            return fn(*args)
        except CameraRefusedError:
            raise
        except CameraError as exc:
            self._suspect = exc
            raise

    def _read_settings(self) -> dict[str, str]:
        available = self._call("list settings", self.backend.config_names)
        out = {}
        for logical, candidates in SETTING_NAMES.items():
            name = next((c for c in candidates if c in available), None)
            if name is not None:
                out[logical] = self._call(f"read {name}", self.backend.get_config, name)
        return out

    def _apply(self, settings: Mapping[str, str]) -> dict[str, str]:
        available = self._call("list settings", self.backend.config_names)
        result = {}
        for logical, value in settings.items():
            name = self._config_name(logical, available)
            before = self._call(f"read {name}", self.backend.get_config, name)
            self._original.setdefault(name, before)
            self._call(f"set {name}={value!r}", self.backend.set_config, name, str(value))
            back = self._call(f"read {name}", self.backend.get_config, name)
            if back != str(value):
                raise DeviceStateError(self.name, self.port,
                                       f"{logical} ({name}) set to {value!r} but reads back {back!r}")
            self._applied[name] = back
            result[logical] = back
        return result

    def _capture(self, path: Path) -> Path:
        last: CameraBusyError | None = None
        for attempt in range(1 + self.busy_retries):
            if attempt:
                self._reinit()
            try:
                return self._capture_once(path)
            except CameraBusyError as exc:
                last = exc
        assert last is not None
        raise CameraBusyError(self.name, self.port,
                              f"still busy after {1 + self.busy_retries} attempts, re-initialised "
                              f"before each retry (last: {last.what}); unplug and replug the "
                              f"camera or power-cycle it")

    def _capture_once(self, path: Path) -> Path:
        self._retry_deletes()
        self._drain()
        folder, name = self._call("capture", self.backend.trigger_capture)
        data = self._call(f"file_get {folder}/{name}", self.backend.file_get, folder, name)
        _save(path, data)
        try:
            self._call(f"delete {folder}/{name}", self.backend.file_delete, folder, name)
        except CameraError:
            self._undeleted.append((folder, name))  # the photo is safe; the card is tidied next time
        return path

    def _drain(self) -> None:
        for _ in range(MAX_DRAIN_EVENTS):
            if self._call("wait_for_event", self.backend.wait_for_event, 10) == "timeout":
                return
        raise CameraError(self.name, self.port,
                          f"event queue still not empty after {MAX_DRAIN_EVENTS} events")

    def _retry_deletes(self) -> None:
        pending, self._undeleted = self._undeleted, []
        for folder, name in pending:
            try:
                self._call(f"delete {folder}/{name}", self.backend.file_delete, folder, name)
            except CameraError:
                self._undeleted.append((folder, name))

    # --- sessions ----------------------------------------------------------------------------
    def _ensure_session(self) -> None:
        if self._stuck is not None:
            if self._stuck.is_alive():
                raise CameraError(self.name, self.port,
                                  f"an earlier call ({self._stuck_what}) has not returned; "
                                  f"power-cycle the camera")
            self._stuck = None
        if self._suspect is None:
            return
        since = f"'{self._suspect.what}'"
        if not self._backoff.ready():
            raise CameraLostError(self.name, self.port,
                                  self._backoff.refusal(f"not re-opened since {since}"))
        looked_for = f"serial {self._serial}" if self._serial else f"port {self.port}"
        try:
            self._reopen()
        except CameraError as exc:
            cause = f"looked for {looked_for}: {exc.what}"
            self._backoff.failed(cause)
            raise CameraLostError(self.name, self.port, f"re-opening after {since} failed "
                                  f"({cause}); next attempt in {self._backoff.wait_s():.2f} s") from exc
        self._backoff.succeeded()
        self._suspect = None

    def _reopen(self) -> None:
        try:
            self._call("exit", self.backend.exit)
        except CameraError:
            pass  # a session in a bad state may refuse to close; init starts a fresh one
        backend = self.backend
        if self._discover is not None:
            found = list(self._discover())
            by_serial = bool(self._serial)
            info = choose_camera([b.info for b in found], None if by_serial else self.port,
                                 self._serial or None, self.name)
            backend = next(b for b in found if b.info == info)
        self._call("init", backend.init)
        self.backend = backend
        self._learn_serial()
        for name, value in self._applied.items():
            self._call(f"set {name}={value!r}", backend.set_config, name, value)

    def _reinit(self) -> None:
        try:
            self._call("exit", self.backend.exit)
        except CameraError:
            pass
        self._call("init", self.backend.init)

    def _learn_serial(self) -> None:
        """Read the body's serial number (opened by port): the port changes on replug."""
        if not self._serial and "serialnumber" in self._call("list settings",
                                                             self.backend.config_names):
            self._serial = self._call("read serialnumber", self.backend.get_config, "serialnumber")

    def _config_name(self, logical: str, available: set[str]) -> str:
        if logical not in SETTING_NAMES:
            raise ValueError(f"{self.name}: unknown setting {logical!r} "
                             f"(known: {', '.join(SETTING_NAMES)})")
        for candidate in SETTING_NAMES[logical]:
            if candidate in available:
                return candidate
        raise CameraRefusedError(self.name, self.port, f"camera has no {logical} setting "
                                 f"(looked for {', '.join(SETTING_NAMES[logical])})")

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one backend call on a worker thread and wait at most ``call_timeout_s``."""
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["value"] = fn(*args)
            except BaseException as exc:  # noqa: BLE001 — handed to the caller's thread
                box["error"] = exc

        worker = threading.Thread(target=run, name=f"{self.name}: {what}", daemon=True)
        worker.start()
        worker.join(self.call_timeout_s)
        if worker.is_alive():
            self._stuck, self._stuck_what = worker, what
            raise CameraError(self.name, self.port,
                              f"{what} did not return within {self.call_timeout_s} s")
        if "error" in box:
            raise box["error"]
        return box.get("value")


def choose_camera(cameras: list[CameraInfo], port: str | None, serial: str | None,
                  name: str = "camera") -> CameraInfo:
    """The one camera of ``cameras`` on ``port`` or with ``serial`` (or the only one)."""
    where = port or (f"serial {serial}" if serial else "usb")
    if not cameras:
        raise NoCameraError(name, where, "no camera found (gphoto2 autodetect saw none): check the "
                            "USB cable and that the camera is on, and that no other program "
                            "(e.g. gvfs-gphoto2-volume-monitor) has claimed it")
    if port is not None:
        chosen = [c for c in cameras if c.port == port]
    elif serial is not None:
        chosen = [c for c in cameras if c.serial == serial]
    else:
        chosen = cameras if len(cameras) == 1 else []
    if len(chosen) != 1:
        seen = "; ".join(f"{c.model} on {c.port}" + (f" serial {c.serial}" if c.serial else "")
                         for c in cameras)
        raise NoCameraError(name, where, f"no camera matches (found: {seen}); "
                            "name one by port or serial")
    return chosen[0]


def _save(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def __getattr__(name: str) -> Any:
    # the gphoto2 session lives in its own module; these names stay importable from here
    if name in ("Gphoto2Backend", "list_cameras", "open_camera"):
        from drivers import gphoto2_backend
        return getattr(gphoto2_backend, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
