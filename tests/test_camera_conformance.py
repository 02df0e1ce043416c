"""One conformance suite over every camera driver (rig.devices.Camera): the simulated camera and the V4L2
driver on a fake capture object at the OpenCV boundary. A new camera driver adds itself to `CAMERAS`."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest

from cbm.patterns import WHITE
from cbm.synth.scene import make_scene
from rig.config import V4l2CameraConfig
from rig.devices import Camera, ConfiguredCapabilities, ExposureControl, SettingsReadback
from rig.drivers.testing import FakeVideoCapture
from rig.drivers.v4l2 import V4l2Camera
from rig.errors import DeviceError
from rig.sim.devices import SimArm, SimCamera, SimProjector


def _sim() -> Camera:
    arm, proj = SimArm(), SimProjector()
    proj.connect()
    proj.show(WHITE)
    return SimCamera(make_scene("stone", (12, 16), seed=2), arm, proj, seed=2)


def _v4l2() -> Camera:
    rng = np.random.default_rng(0)
    fake = FakeVideoCapture(lambda: rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))
    return V4l2Camera(V4l2CameraConfig(driver="v4l2", exposure_us=10000), open_capture=lambda dev: fake)


CAMERAS: dict[str, Callable[[], Camera]] = {"sim": _sim, "v4l2": _v4l2}


@pytest.fixture(params=sorted(CAMERAS))
def camera(request: pytest.FixtureRequest) -> Iterator[Camera]:
    cam = CAMERAS[request.param]()
    yield cam
    cam.close()


def test_is_a_camera(camera: Camera) -> None:
    assert isinstance(camera, Camera)
    camera.connect()
    camera.connect()  # connecting twice is harmless
    assert camera.info().kind == "camera" and camera.bit_depth in (8, 10, 12, 16)


def test_frames_are_integer_images_within_the_bit_depth(camera: Camera) -> None:
    camera.connect()
    camera.flush(2)
    one = camera.capture()
    four = camera.capture(average=4)
    for img in (one, four):
        assert img.ndim == 3 and img.shape[2] in (1, 3) and img.shape[:2] == (12, 16)
        assert img.dtype.kind == "u" and int(img.max()) <= 2**camera.bit_depth - 1 <= np.iinfo(img.dtype).max
    assert one.dtype == four.dtype and one.shape == four.shape
    assert int(one.max()) > 0  # a lit sample is not black


def test_capabilities_are_protocols(camera: Camera) -> None:
    camera.connect()
    if isinstance(camera, ExposureControl) and not (
            isinstance(camera, ConfiguredCapabilities) and camera.missing_capability("exposure_control")):
        camera.set_exposure_scale(0.5)
        assert camera.capture().shape[:2] == (12, 16)
    if isinstance(camera, SettingsReadback):
        assert camera.mismatches == []  # the fake honours every setting


def test_close_is_idempotent_and_errors_name_the_camera(camera: Camera) -> None:
    camera.connect()
    camera.close()
    camera.close()
    if isinstance(camera, V4l2Camera):
        with pytest.raises(DeviceError) as exc:
            camera.capture()
        assert exc.value.device == "camera"


def test_a_sim_fault_names_the_camera() -> None:
    cam = SimCamera(make_scene("stone", (8, 8)), SimArm(), SimProjector())  # nothing shown yet
    with pytest.raises(DeviceError, match="projector shows nothing") as exc:
        cam.capture()
    assert exc.value.device == "camera"
