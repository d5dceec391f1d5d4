"""The shared capture sequence against the simulated camera, and the real gphoto2 code path as
far as this machine allows."""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from drivers.backoff import Backoff
from drivers.camera import CameraInfo, Gphoto2Backend, TetheredCamera, list_cameras, open_camera
from drivers.errors import (CameraBusyError, CameraError, CameraLostError, CameraRefusedError,
                            DeviceStateError, NoCameraError)
from tests.fakes.camera_sim import SimCameraBackend
from tests.fakes.clock import SimClock
from tests.fakes.world import default_world

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def world():
    return default_world(clock=SimClock(speed=None))


def flat(value: int = 128):
    """A cheap stand-in image for the tests about sequencing, not about pixels."""
    return lambda: np.full((8, 12), value, np.uint8)


def test_a_capture_is_the_world_seen_from_the_stage(world, tmp_path):
    backend = SimCameraBackend(world, scale=0.02)
    cam = TetheredCamera(backend, "cam0", call_timeout_s=20)
    world.set_stage_target_deg(0.0)
    world.clock.advance(20)
    a = cam.capture(tmp_path / "a.png")
    world.set_stage_target_deg(90.0)
    world.clock.advance(20)
    b = cam.capture(tmp_path / "b.png")
    cam.close()
    img_a, img_b = (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (a, b))
    assert img_a.dtype == np.uint8 and img_a.shape == world.render_current_view(0.02).shape
    assert np.array_equal(img_b, world.render_current_view(0.02))   # at 90°, where it stands now
    assert not np.array_equal(img_a, img_b)
    assert backend.capture_angles == [0.0, 90.0]
    assert backend.card == {}                       # each photo deleted from the camera
    assert not list(tmp_path.glob("*.part"))


def test_many_captures_keep_the_camera_clean(world, tmp_path):
    # the fake refuses to capture with events pending, and jams when its card is full (32):
    # only drain-before-capture and delete-after-save get through 40 shots
    backend = SimCameraBackend(world, render=flat(), card_capacity=32)
    cam = TetheredCamera(backend, "cam0", call_timeout_s=5)
    for i in range(40):
        cam.capture(tmp_path / f"{i:02d}.png")
    assert len(list(tmp_path.glob("*.png"))) == 40
    assert backend.card == {} and backend.inits == 1


def test_a_busy_camera_is_reinitialised_and_retried(world, tmp_path):
    backend = SimCameraBackend(world, render=flat())
    cam = TetheredCamera(backend, "cam0", call_timeout_s=5, busy_retries=2)
    backend.faults.arm("busy", count=2)
    cam.capture(tmp_path / "ok.png")
    assert (tmp_path / "ok.png").exists()
    assert backend.inits == 3    # opened once, re-initialised before each of two retries


def test_a_camera_that_stays_busy_is_a_clear_failure(world, tmp_path):
    backend = SimCameraBackend(world, render=flat())
    cam = TetheredCamera(backend, "cam0", call_timeout_s=5, busy_retries=2)
    backend.faults.arm("busy", count=3)
    with pytest.raises(CameraBusyError) as info:
        cam.capture(tmp_path / "x.png")
    msg = str(info.value)
    assert "cam0 on sim:0" in msg and "still busy after 3 attempts" in msg
    assert "I/O in progress" in msg and "power-cycle" in msg
    assert not (tmp_path / "x.png").exists()
    cam.capture(tmp_path / "y.png")   # the fault has passed: the next capture works


def test_a_hung_call_times_out_and_the_camera_recovers_after(world, tmp_path):
    backend = SimCameraBackend(world, render=flat())
    cam = TetheredCamera(backend, "cam0", call_timeout_s=0.2)
    backend.faults.arm("hang", seconds=20)       # until unhang()
    t0 = time.monotonic()
    with pytest.raises(CameraError, match="capture did not return within 0.2 s"):
        cam.capture(tmp_path / "x.png")
    assert time.monotonic() - t0 < 5             # the timeout, not the hang
    with pytest.raises(CameraError, match=r"an earlier call \(capture\) has not returned"):
        cam.capture(tmp_path / "x.png")
    inits = backend.inits
    backend.unhang()
    _eventually(lambda: cam.capture(tmp_path / "y.png"), match="has not returned")
    assert (tmp_path / "y.png").exists()
    assert backend.inits == inits + 1   # re-initialised once the stuck call came back


def test_an_unplugged_camera_is_found_again_by_serial_on_its_new_port(world, tmp_path):
    other = SimCameraBackend(world, camera=1, render=flat(), name="cam1")
    backend = SimCameraBackend(world, camera=0, render=flat(), name="cam0")
    cam = TetheredCamera(backend, "cam0", call_timeout_s=5, backoff=Backoff(0.5, 0.5),
                         discover=lambda: [b for b in (other, backend) if b.plugged])
    cam.apply_settings({"iso": "400"})
    cam.capture(tmp_path / "a.png")
    backend.unplug()
    with pytest.raises(CameraError, match="cam0 on sim:0: "):
        cam.capture(tmp_path / "b.png")
    # still unplugged: re-opening says what it looked for and what it found; calls during the
    # back-off that follows fail at once, repeating that
    with pytest.raises(CameraLostError, match=r"^cam0 on sim:0: re-opening after .* failed \(looked "
                                              r"for serial SIM0000: no camera matches \(found: "
                                              r"Simulated DSLR on sim:1 serial SIM0001\)"):
        cam.capture(tmp_path / "b.png")
    with pytest.raises(CameraLostError, match=r"not re-opened since .*looked for serial SIM0000"):
        cam.capture(tmp_path / "b.png")
    backend.plug()
    assert backend.info.port == "sim:0.1"        # a replugged camera is renumbered
    backend.config["iso"] = "100"                # and may have forgotten its settings
    _eventually(lambda: cam.capture(tmp_path / "c.png"), match="next attempt in|no camera matches")
    assert (tmp_path / "c.png").exists() and cam.port == "sim:0.1"
    assert backend.config["iso"] == "400"        # applied again on re-opening
    assert other.inits == 0                      # the other camera was left alone


def test_a_camera_opened_by_port_learns_its_serial_to_be_found_again(world, tmp_path):
    backend = SimCameraBackend(world, render=flat(), name="cam0",
                               info=CameraInfo("Simulated DSLR", "sim:0"))   # serial not known
    backend.config["serialnumber"] = "032021001234"
    cam = TetheredCamera(backend, "cam0", backoff=Backoff(0.01, 0.05),
                         discover=lambda: [backend] if backend.plugged else [])
    assert cam.info.serial == "032021001234"
    backend.unplug()
    backend.plug()
    _eventually(lambda: cam.capture(tmp_path / "a.png"), match="cam0")
    assert cam.port == "sim:0.1"


def test_errors_name_the_camera_as_the_rig_file_does(world):
    backend = SimCameraBackend(world, render=flat(), name="cam0")
    cam = TetheredCamera(backend, "cam0")
    with pytest.raises(CameraRefusedError, match=r"^cam0 on sim:0: set iso: gphoto2 error -2"):
        cam.apply_settings({"iso": "123"})


def test_settings_are_applied_read_back_and_restored(world):
    backend = SimCameraBackend(world, render=flat())
    cam = TetheredCamera(backend, "cam0")
    assert cam.settings()["iso"] == "100"
    assert cam.apply_settings({"iso": "400", "shutter": "1/125", "aperture": "11",
                               "image_format": "RAW", "capture_target": "Memory card"}) == {
        "iso": "400", "shutter": "1/125", "aperture": "11", "image_format": "RAW",
        "capture_target": "Memory card"}
    assert backend.config["shutterspeed"] == "1/125"
    with pytest.raises(CameraRefusedError, match="set iso: gphoto2 error -2"):
        cam.apply_settings({"iso": "123"})   # refused: the session is kept
    with pytest.raises(ValueError, match="unknown setting 'whitebalance'"):
        cam.apply_settings({"whitebalance": "auto"})
    cam.close()
    assert backend.config["iso"] == "100" and backend.config["capturetarget"] == "Internal RAM"
    assert not backend.session and backend.inits == 1


def test_a_setting_the_camera_silently_ignores_is_caught(world):
    class Stubborn(SimCameraBackend):
        def set_config(self, name, value):
            super().set_config(name, value)
            self.config[name] = "100"  # e.g. ISO locked by the mode dial
    cam = TetheredCamera(Stubborn(world, render=flat()), "cam0")
    with pytest.raises(DeviceStateError, match="iso \\(iso\\) set to '800' but reads back '100'"):
        cam.apply_settings({"iso": "800"})


def test_several_cameras_at_once(world, tmp_path):
    cams = [TetheredCamera(SimCameraBackend(world, camera=i, render=flat(10 * i)), f"cam{i}")
            for i in range(3)]
    errors = []

    def shoot(cam):
        try:
            for k in range(5):
                cam.capture(tmp_path / f"{cam.name}-{k}.png")
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)
    threads = [threading.Thread(target=shoot, args=(c,)) for c in cams]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert errors == []
    assert {c.port for c in cams} == {"sim:0", "sim:1", "sim:2"}
    assert cv2.imread(str(tmp_path / "cam2-4.png"), cv2.IMREAD_UNCHANGED)[0, 0] == 20


# --- the real gphoto2 path ----------------------------------------------------------------------
def test_gphoto2_loads_and_lists_no_camera_on_this_machine():
    pytest.importorskip("gphoto2")
    cameras = list_cameras()
    if cameras:
        pytest.skip(f"a camera is attached: {cameras}")
    with pytest.raises(NoCameraError, match="no camera found .* autodetect saw none"):
        open_camera(name="cam0")
    with pytest.raises(NoCameraError, match="cam0 on usb:001,005"):
        open_camera(port="usb:001,005", name="cam0")


def test_gphoto2_session_on_a_port_with_nothing_there_fails_clearly():
    pytest.importorskip("gphoto2")
    backend = Gphoto2Backend(CameraInfo(model="", port="usb:999,999"), name="cam0")
    with pytest.raises(CameraError, match=r"cam0 on usb:999,999: init: gphoto2 error -?\d+"):
        backend.init()


def test_the_fake_and_the_real_backend_offer_the_same_interface(world):
    from drivers.camera import Camera, CameraBackend
    assert isinstance(SimCameraBackend(world, render=flat()), CameraBackend)
    pytest.importorskip("gphoto2")
    assert isinstance(Gphoto2Backend(CameraInfo("", "usb:999,999")), CameraBackend)
    assert isinstance(TetheredCamera(SimCameraBackend(world, render=flat())), Camera)


def test_a_camera_is_chosen_by_port_or_serial():
    from drivers.camera import choose_camera
    cams = [CameraInfo("Nikon DSC D7000", "usb:001,005", "6034121"),
            CameraInfo("Canon EOS 80D", "usb:001,009", "032021001234")]
    assert choose_camera(cams, "usb:001,009", None).model == "Canon EOS 80D"
    assert choose_camera(cams, None, "6034121").port == "usb:001,005"
    with pytest.raises(NoCameraError, match=r"cam2 on serial 999: no camera matches \(found: "
                                            r"Nikon DSC D7000 on usb:001,005 serial 6034121; "):
        choose_camera(cams, None, "999", "cam2")
    with pytest.raises(NoCameraError, match="name one by port or serial"):
        choose_camera(cams, None, None)
    assert choose_camera(cams[:1], None, None) == cams[0]


def _eventually(fn, match: str, within_s: float = 5.0):
    """``fn()`` once it stops failing with a CameraError matching ``match``."""
    import re
    deadline = time.monotonic() + within_s
    while True:
        try:
            return fn()
        except CameraError as exc:
            if not re.search(match, str(exc)) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)
