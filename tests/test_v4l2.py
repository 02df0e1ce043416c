"""The V4L2 camera driver, run through its real code with a fake standing in for cv2.VideoCapture."""

from __future__ import annotations

import itertools
import logging
import os

import numpy as np
import pytest

from rig.config import V4l2CameraConfig
from rig.devices import Camera
from rig.drivers import v4l2
from rig.drivers.testing import FakeVideoCapture
from rig.drivers.v4l2 import V4l2Camera, fourcc_code, fourcc_str
from rig.errors import DeviceError, DeviceTimeout, ProtocolError

H, W = 6, 8


def cfg(**kw: object) -> V4l2CameraConfig:
    return V4l2CameraConfig.model_validate({"driver": "v4l2", "device": "/dev/video7", "width": W, "height": H, **kw})


def bgr_frames() -> FakeVideoCapture:
    counter = itertools.count()

    def source() -> np.ndarray:
        i = next(counter)
        f = np.zeros((H, W, 3), np.uint8)
        f[..., 0], f[..., 1], f[..., 2] = 10 + i, 20, 30 + i  # B, G, R
        return f

    fake = FakeVideoCapture(source)
    fake.props.update({3: W, 4: H})
    return fake


def camera(fake: FakeVideoCapture, **kw: object) -> V4l2Camera:
    opened: list[str | int] = []

    def open_capture(dev: str | int) -> FakeVideoCapture:
        opened.append(dev)
        return fake

    cam = V4l2Camera(cfg(**kw), open_capture=open_capture)
    cam.opened = opened  # type: ignore[attr-defined]
    return cam


def test_property_ids_match_opencv() -> None:
    import cv2

    for name in (
        "POS_MSEC",
        "FRAME_WIDTH",
        "FRAME_HEIGHT",
        "FPS",
        "FOURCC",
        "GAIN",
        "CONVERT_RGB",
        "AUTO_EXPOSURE",
        "EXPOSURE",
        "FOCUS",
        "BUFFERSIZE",
        "AUTOFOCUS",
        "WB_TEMPERATURE",
        "AUTO_WB",
    ):
        assert getattr(v4l2, f"CAP_PROP_{name}") == getattr(cv2, f"CAP_PROP_{name}"), name
    assert fourcc_code("YUYV") == cv2.VideoWriter_fourcc(*"YUYV")  # type: ignore[attr-defined]
    assert fourcc_str(fourcc_code("Y16 ")) == "Y16 "


def test_settings_order_and_values() -> None:
    fake = bgr_frames()
    cam = camera(fake, fps=30, exposure_us=3300, gain=4, white_balance_k=5000, focus=12, buffer_size=2)
    assert isinstance(cam, Camera)
    cam.connect()
    assert cam.opened == ["/dev/video7"]  # type: ignore[attr-defined]
    assert fake.sets == [
        (6, float(fourcc_code("YUYV"))),
        (16, 1.0),
        (38, 2.0),
        (3, 8.0),
        (4, 6.0),
        (5, 30.0),
        (21, 3.0),
        (21, 1.0),
        (15, 33.0),
        (14, 4.0),
        (44, 0.0),
        (45, 5000.0),
        (39, 0.0),
        (28, 12.0),
    ]
    assert cam.mismatches == []
    assert cam.readback["fourcc"] == "YUYV" and cam.readback["exposure"] == 33.0
    assert set(fake.gets) >= {6, 16, 38, 3, 4, 5, 21, 15, 14, 44, 45, 39, 28}


def test_minimal_config_still_turns_auto_wb_and_autofocus_off() -> None:
    fake = bgr_frames()
    cam = V4l2Camera(V4l2CameraConfig(driver="v4l2"), open_capture=lambda dev: fake)
    cam.connect()
    assert fake.sets == [(6, float(fourcc_code("YUYV"))), (16, 1.0), (38, 1.0), (44, 0.0), (39, 0.0)]


def test_exposure_quirk_is_honoured() -> None:
    fake = bgr_frames()
    fake.exposure_quirk = True
    cam = camera(fake, exposure_us=1000)
    cam.connect()
    assert fake.props[15] == 10.0 and cam.mismatches == []


def test_clamped_setting_fails_with_every_difference() -> None:
    fake = bgr_frames()
    fake.clamp[15] = (1.0, 20.0)
    fake.ignore.add(14)
    cam = camera(fake, exposure_us=3300, gain=4)
    with pytest.raises(DeviceError) as ei:
        cam.connect()
    assert str(ei.value) == (
        "camera /dev/video7: driver clamped or ignored settings: exposure: asked 33, got 20; gain: asked 4, got 0"
    )
    assert fake.released


def test_clamped_setting_warns_when_configured(caplog: pytest.LogCaptureFixture) -> None:
    fake = bgr_frames()
    fake.ignore.add(6)
    fake.props[6] = float(fourcc_code("MJPG"))
    cam = camera(fake, on_mismatch="warn")
    with caplog.at_level(logging.WARNING):
        cam.connect()
    assert cam.mismatches == ["fourcc: asked YUYV, got MJPG"]
    assert "clamped or ignored" in caplog.text
    assert cam.info().settings["mismatches"] == ["fourcc: asked YUYV, got MJPG"]


def test_cannot_open() -> None:
    fake = bgr_frames()
    fake.opened = False
    with pytest.raises(DeviceError, match=r"cannot open /dev/video7 through V4L2"):
        camera(fake).connect()


def test_8bit_frames_are_rgb_and_averaged() -> None:
    fake = bgr_frames()
    cam = camera(fake)
    cam.connect()
    f = cam.capture()
    assert f.shape == (H, W, 3) and f.dtype == np.uint8 and cam.bit_depth == 8
    assert tuple(f[0, 0]) == (30, 20, 10)  # R, G, B of read 0
    f = cam.capture(average=4)  # reads 1..4: B = 11..14 -> 12.5 -> rint 12; R = 31..34 -> 32
    assert tuple(f[2, 3]) == (32, 20, 12)


def test_grey_is_one_channel() -> None:
    fake = FakeVideoCapture(lambda: np.full((H, W, 3), 77, np.uint8))
    fake.props.update({3: W, 4: H})
    cam = camera(fake, fourcc="GREY")
    cam.connect()
    f = cam.capture()
    assert f.shape == (H, W, 1) and int(f[0, 0, 0]) == 77


@pytest.mark.parametrize(
    ("fourcc", "raw", "expected"), [("Y16", 40000, 40000), ("Y10", 1023, 65472), ("Y10", 512, 32768)]
)
def test_16bit_paths_read_raw_and_scale_to_full_scale(fourcc: str, raw: int, expected: int) -> None:
    fake = FakeVideoCapture(lambda: np.full((H, W), raw, np.uint16))
    fake.props.update({3: W, 4: H})
    cam = camera(fake, fourcc=fourcc)
    cam.connect()
    assert (16, 0.0) in fake.sets  # CONVERT_RGB off: raw 16-bit
    f = cam.capture()
    assert f.shape == (H, W, 1) and f.dtype == np.uint16 and cam.bit_depth == 16
    assert int(f[1, 1, 0]) == expected


def test_16bit_format_delivered_as_8bit_is_an_error() -> None:
    fake = FakeVideoCapture(lambda: np.zeros((H, W, 3), np.uint8))
    fake.props.update({3: W, 4: H})
    cam = camera(fake, fourcc="Y16")
    cam.connect()
    with pytest.raises(ProtocolError, match="arrived as uint8"):
        cam.capture()


def test_wrong_frame_size_is_an_error() -> None:
    fake = FakeVideoCapture(lambda: np.zeros((H + 1, W, 3), np.uint8))
    fake.props.update({3: W, 4: H})
    cam = camera(fake)
    cam.connect()
    with pytest.raises(ProtocolError, match="frame is 8x7, configured 8x6"):
        cam.capture()


def test_flush_discards_queued_frames() -> None:
    fake = bgr_frames()
    fake.lag = 2
    cam = camera(fake)
    cam.connect()
    cam.flush(3)
    assert fake.reads == 3
    assert int(cam.capture()[0, 0, 0]) == 30 + 1  # read 3 shows the frame produced 2 reads earlier


def test_failed_reads_are_retried_within_the_bound() -> None:
    fake = bgr_frames()
    fake.fail = {1, 2, 3}
    cam = camera(fake, read_retries=3)
    cam.connect()
    f = cam.capture()
    assert cam.failed_reads == 3 and int(f[0, 0, 0]) == 30  # read 4 is the first produced frame
    fake.fail = {5, 6, 7, 8}
    with pytest.raises(DeviceTimeout, match=r"failed to read 4 times in a row \(bound read_retries=3\)"):
        cam.capture()


def test_stalled_stream_repeating_a_frame_raises() -> None:
    fake = bgr_frames()
    cam = camera(fake, read_retries=2)
    cam.connect()
    cam.capture()
    fake.stall_from = 2
    with pytest.raises(DeviceTimeout, match="repeated a stale frame 3 times"):
        cam.capture()


def test_dropped_frames_are_counted(caplog: pytest.LogCaptureFixture) -> None:
    fake = bgr_frames()
    fake.skip = {2}
    cam = camera(fake, fps=30)
    cam.connect()
    with caplog.at_level(logging.WARNING):
        cam.capture(average=4)
    assert cam.dropped_frames == 1 and "1 frame(s) dropped" in caplog.text


def test_close_idempotent_and_not_connected() -> None:
    fake = bgr_frames()
    cam = camera(fake)
    with pytest.raises(DeviceError, match="not connected"):
        cam.capture()
    cam.connect()
    cam.close()
    cam.close()
    assert fake.released


@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("CBM_RIG_HARDWARE") != "1", reason="opt-in: set CBM_RIG_HARDWARE=1")
def test_real_camera_delivers_a_frame() -> None:
    dev = os.environ.get("CBM_RIG_CAMERA", "/dev/video0")
    cam = V4l2Camera(V4l2CameraConfig(driver="v4l2", device=dev, on_mismatch="warn"))
    with cam:
        cam.flush(4)
        f = cam.capture(average=2)
    assert f.ndim == 3 and f.dtype in (np.uint8, np.uint16)
