"""Tethered cameras: one capture sequence shared by the gphoto2 driver and the simulated camera.

``TetheredCamera`` is the camera the service uses. It runs every step on a ``CameraBackend`` —
the handful of primitive operations a camera session offers — with a timeout on each call:

    capture(path) = drain pending events → trigger capture → file_get → save → delete on camera

(python-gphoto2's ``examples/time_lapse.py`` pattern). "I/O in progress" / "device busy", the
known libgphoto2 failures after many captures (python-gphoto2 #65, libgphoto2 #660), are
recovered by re-initialising the session and trying again, ``busy_retries`` times, then raised as
a ``CameraBusyError`` that says what to do. A call that does not return within ``call_timeout_s``
raises ``CameraError``; the camera refuses further calls until the stuck call has returned, and
then re-initialises. Settings changed through ``apply_settings`` are restored on ``close``.

``Gphoto2Backend`` is the real session (imports ``gphoto2`` only when used); ``list_cameras``
and ``open_camera`` find cameras by port (``usb:001,007``) or serial number. Several cameras can
be open at once, each on its own port.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

from drivers.errors import CameraBusyError, CameraError, DeviceStateError, NoCameraError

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
    recoverable busy states, ``CameraError`` for anything else."""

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
                 busy_retries: int = 2) -> None:
        self.backend = backend
        self.name = name
        self.call_timeout_s = call_timeout_s
        self.busy_retries = busy_retries
        self._lock = threading.Lock()
        self._stuck: threading.Thread | None = None
        self._stuck_what = ""
        self._original: dict[str, str] = {}   # config name -> value before apply_settings
        self._undeleted: list[tuple[str, str]] = []
        self._open = False
        self._call("init", backend.init)
        self._open = True

    @property
    def info(self) -> CameraInfo:
        return self.backend.info

    @property
    def port(self) -> str:
        return self.backend.info.port

    # --- the Camera interface ----------------------------------------------------------------
    def settings(self) -> dict[str, str]:
        with self._lock:
            available = self._call("list settings", self.backend.config_names)
            out = {}
            for logical, candidates in SETTING_NAMES.items():
                name = next((c for c in candidates if c in available), None)
                if name is not None:
                    out[logical] = self._call(f"read {name}", self.backend.get_config, name)
            return out

    def apply_settings(self, settings: Mapping[str, str]) -> dict[str, str]:
        """Set each logical setting, read it back, and return what the camera now reports."""
        with self._lock:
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
                result[logical] = back
            return result

    def capture(self, path: str | Path) -> Path:
        """Take one photo and save it at ``path`` (written whole, then renamed into place)."""
        path = Path(path)
        with self._lock:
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

    def close(self) -> None:
        with self._lock:
            if not self._open:
                return
            try:
                for name, value in self._original.items():
                    self._call(f"restore {name}", self.backend.set_config, name, value)
            finally:
                self._open = False
                self._call("exit", self.backend.exit)

    # --- sequencing --------------------------------------------------------------------------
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

    def _reinit(self) -> None:
        try:
            self._call("exit", self.backend.exit)
        except CameraError:
            pass  # a session in a bad state may refuse to close; init starts a fresh one
        self._call("init", self.backend.init)

    def _config_name(self, logical: str, available: set[str]) -> str:
        if logical not in SETTING_NAMES:
            raise ValueError(f"{self.name}: unknown setting {logical!r} "
                             f"(known: {', '.join(SETTING_NAMES)})")
        for candidate in SETTING_NAMES[logical]:
            if candidate in available:
                return candidate
        raise CameraError(self.name, self.port, f"camera has no {logical} setting "
                          f"(looked for {', '.join(SETTING_NAMES[logical])})")

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one backend call on a worker thread and wait at most ``call_timeout_s``."""
        if self._stuck is not None:
            if self._stuck.is_alive():
                raise CameraError(self.name, self.port,
                                  f"an earlier call ({self._stuck_what}) has not returned; "
                                  f"power-cycle the camera")
            self._stuck = None
            if what != "init":
                self._reinit()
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


def _save(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# --- gphoto2 ---------------------------------------------------------------------------------
# libgphoto2 result codes that re-initialising the session can cure
_BUSY_CODES = {-110,  # GP_ERROR_CAMERA_BUSY: "I/O in progress" (PTP Device Busy maps here too)
               -7,    # GP_ERROR_IO
               -10,   # GP_ERROR_TIMEOUT
               -34, -35}  # GP_ERROR_IO_READ / GP_ERROR_IO_WRITE


def _gphoto2(device: str = "camera", port: str = "gphoto2"):
    try:
        import gphoto2 as gp
    except ImportError as exc:
        raise CameraError(device, port, f"python-gphoto2 / libgphoto2 cannot be loaded ({exc})") from exc
    return gp


class Gphoto2Backend:
    """A real camera session through python-gphoto2, on one port."""

    def __init__(self, info: CameraInfo, name: str = "camera") -> None:
        self.info = info
        self.name = name
        self._gp = _gphoto2(name, info.port)
        self._camera = None

    def _error(self, what: str, exc: Exception) -> CameraError:
        code = getattr(exc, "code", None)
        cls = CameraBusyError if code in _BUSY_CODES else CameraError
        return cls(self.name, self.info.port, f"{what}: gphoto2 error {code} ({exc})")

    def _do(self, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except self._gp.GPhoto2Error as exc:
            raise self._error(what, exc) from exc

    def init(self) -> None:
        gp = self._gp
        camera = gp.Camera()

        def setup() -> None:
            ports = gp.PortInfoList()
            ports.load()
            camera.set_port_info(ports[ports.lookup_path(self.info.port)])
            if self.info.model:
                abilities = gp.CameraAbilitiesList()
                abilities.load()
                camera.set_abilities(abilities[abilities.lookup_model(self.info.model)])
            camera.init()

        self._do("init", setup)
        self._camera = camera

    def exit(self) -> None:
        if self._camera is not None:
            camera, self._camera = self._camera, None
            self._do("exit", camera.exit)

    def _cam(self):
        if self._camera is None:
            raise CameraError(self.name, self.info.port, "session is not initialised")
        return self._camera

    def wait_for_event(self, timeout_ms: int) -> str:
        gp = self._gp
        kind, _data = self._do("wait_for_event", lambda: self._cam().wait_for_event(timeout_ms))
        return {gp.GP_EVENT_TIMEOUT: "timeout", gp.GP_EVENT_FILE_ADDED: "file_added",
                gp.GP_EVENT_CAPTURE_COMPLETE: "capture_complete"}.get(kind, "other")

    def trigger_capture(self) -> tuple[str, str]:
        p = self._do("capture", lambda: self._cam().capture(self._gp.GP_CAPTURE_IMAGE))
        return p.folder, p.name

    def file_get(self, folder: str, name: str) -> bytes:
        f = self._do("file_get", lambda: self._cam().file_get(folder, name,
                                                                self._gp.GP_FILE_TYPE_NORMAL))
        return bytes(memoryview(f.get_data_and_size()))

    def file_delete(self, folder: str, name: str) -> None:
        self._do("file_delete", lambda: self._cam().file_delete(folder, name))

    def config_names(self) -> set[str]:
        root = self._do("get_config", lambda: self._cam().get_config())
        names: set[str] = set()
        stack = [root]
        while stack:
            w = stack.pop()
            names.add(w.get_name())
            stack.extend(w.get_child(i) for i in range(w.count_children()))
        return names

    def get_config(self, name: str) -> str:
        w = self._do(f"read {name}", lambda: self._cam().get_single_config(name))
        return str(w.get_value())

    def set_config(self, name: str, value: str) -> None:
        def set_() -> None:
            w = self._cam().get_single_config(name)
            w.set_value(value)
            self._cam().set_single_config(name, w)
        self._do(f"set {name}", set_)


def list_cameras(read_serials: bool = False) -> list[CameraInfo]:
    """Cameras gphoto2 autodetects now; with ``read_serials`` each is opened to read its serial."""
    gp = _gphoto2()
    try:
        found = gp.Camera.autodetect()
        pairs = [(found.get_name(i), found.get_value(i)) for i in range(found.count())]
    except gp.GPhoto2Error as exc:
        raise CameraError("camera", "gphoto2", f"autodetect failed: gphoto2 error {exc.code} ({exc})") from exc
    cameras = [CameraInfo(model=m, port=p) for m, p in pairs]
    if read_serials:
        cameras = [CameraInfo(c.model, c.port, _read_serial(c)) for c in cameras]
    return cameras


def _read_serial(info: CameraInfo) -> str:
    backend = Gphoto2Backend(info)
    try:
        backend.init()
        return backend.get_config("serialnumber") if "serialnumber" in backend.config_names() else ""
    except CameraError:
        return ""
    finally:
        try:
            backend.exit()
        except CameraError:
            pass


def open_camera(port: str | None = None, serial: str | None = None, name: str = "camera",
                call_timeout_s: float = 10.0, busy_retries: int = 2) -> TetheredCamera:
    """Open the camera on ``port``, or the one with serial number ``serial``, or the only one."""
    chosen = choose_camera(list_cameras(read_serials=serial is not None), port, serial, name)
    return TetheredCamera(Gphoto2Backend(chosen, name), name, call_timeout_s, busy_retries)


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
