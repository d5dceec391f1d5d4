"""The real camera session: libgphoto2 through python-gphoto2 (imported only when used).

``Gphoto2Backend`` is one camera's session, the ``drivers.camera.CameraBackend`` that
``TetheredCamera`` sequences; it turns gphoto2 result codes into the driver's errors (busy:
re-initialise; lost: find again; refused: the session is fine). ``list_cameras`` autodetects,
``open_camera`` opens one by port or serial number.
"""
from __future__ import annotations

from typing import Any, Callable

from drivers.camera import CameraInfo, TetheredCamera, choose_camera
from drivers.errors import CameraBusyError, CameraError, CameraLostError, CameraRefusedError

__all__ = ["Gphoto2Backend", "list_cameras", "open_camera", "discover"]

# libgphoto2 result codes that re-initialising the session can cure
_BUSY_CODES = {-110,  # GP_ERROR_CAMERA_BUSY: "I/O in progress" (PTP Device Busy maps here too)
               -7,    # GP_ERROR_IO
               -10,   # GP_ERROR_TIMEOUT
               -34, -35}  # GP_ERROR_IO_READ / GP_ERROR_IO_WRITE
# ... that say the camera is not (or no longer) on its port: find it again
_LOST_CODES = {-52,   # GP_ERROR_IO_USB_FIND: "Could not find the requested device on the USB port"
               -53,   # GP_ERROR_IO_USB_CLAIM: claimed by another program
               -31,   # GP_ERROR_IO_INIT
               -5,    # GP_ERROR_UNKNOWN_PORT
               -105}  # GP_ERROR_MODEL_NOT_FOUND
# ... and that are the camera refusing a request, its session unharmed
_REFUSED_CODES = {-2,    # GP_ERROR_BAD_PARAMETERS (a value the setting does not offer)
                  -6,    # GP_ERROR_NOT_SUPPORTED
                  -107, -108}  # GP_ERROR_DIRECTORY_NOT_FOUND / GP_ERROR_FILE_NOT_FOUND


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
        cls = (CameraBusyError if code in _BUSY_CODES else CameraLostError if code in _LOST_CODES
               else CameraRefusedError if code in _REFUSED_CODES else CameraError)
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


def discover(name: str = "camera") -> list[Gphoto2Backend]:
    """A session (not yet initialised) for each camera attached now, serial numbers read."""
    return [Gphoto2Backend(info, name) for info in list_cameras(read_serials=True)]


def open_camera(port: str | None = None, serial: str | None = None, name: str = "camera",
                call_timeout_s: float = 10.0, busy_retries: int = 2) -> TetheredCamera:
    """Open the camera on ``port``, or the one with serial number ``serial``, or the only one.
    If it is unplugged and plugged in again it is found by its serial number on its new port."""
    chosen = choose_camera(list_cameras(read_serials=serial is not None), port, serial, name)
    return TetheredCamera(Gphoto2Backend(chosen, name), name, call_timeout_s, busy_retries,
                          discover=lambda: discover(name))
