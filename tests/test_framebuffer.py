"""The framebuffer projector against a regular file plus a fake sysfs folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.patterns import Pattern
from rig.config import FramebufferProjectorConfig, Geometry, V4l2CameraConfig
from rig.devices import Projector
from rig.drivers.framebuffer import FramebufferProjector, measure_latency, pack, read_geometry
from rig.drivers.testing import FakeVideoCapture
from rig.drivers.v4l2 import V4l2Camera
from rig.errors import DeviceError


def fake_fb(tmp_path: Path, w: int, h: int, bpp: int, stride: int, modes: str | None = None) -> tuple[Path, Path]:
    sysfs = tmp_path / "sys" / "fb1"
    sysfs.mkdir(parents=True)
    (sysfs / "virtual_size").write_text(f"{w},{h * 2 if modes else h}\n")
    (sysfs / "bits_per_pixel").write_text(f"{bpp}\n")
    (sysfs / "stride").write_text(f"{stride}\n")
    if modes:
        (sysfs / "modes").write_text(modes)
    dev = tmp_path / "fb1"
    dev.write_bytes(b"\xaa" * (stride * h))
    return dev, sysfs


def projector(dev: Path, sysfs: Path, **kw: object) -> FramebufferProjector:
    cfg = FramebufferProjectorConfig.model_validate({"driver": "framebuffer", "device": str(dev), **kw})
    return FramebufferProjector(cfg, sysfs_root=sysfs.parent)


def rows(dev: Path, stride: int, h: int) -> np.ndarray:
    return np.frombuffer(dev.read_bytes(), np.uint8).reshape(h, stride)


CHECK = Pattern("c", "checker", square=2)


def test_32bpp_with_padded_stride_and_black_on_connect_and_close(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 6, 4, 32, 32)  # 24 bytes of pixels + 8 of padding per row
    p = projector(dev, sysfs)
    assert isinstance(p, Projector)
    p.connect()
    assert not rows(dev, 32, 4).any()  # black, padding zeroed
    p.show(CHECK)
    r = rows(dev, 32, 4)
    img = CHECK.image(6, 4)
    np.testing.assert_array_equal(r[:, 0:24:4], img)  # B
    np.testing.assert_array_equal(r[:, 2:24:4], img)  # R
    assert not r[:, 3:24:4].any() and not r[:, 24:].any()  # X byte, padding
    assert p.current() is CHECK
    assert p.info().settings == {
        "width": 6,
        "height": 4,
        "bits_per_pixel": 32,
        "stride": 32,
        "geometry_from": f"sysfs {sysfs}",
        "pixel_format": "auto",
    }
    p.close()
    p.close()
    assert not rows(dev, 32, 4).any() and p.current() is None


def test_visible_size_from_modes(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 8, 2, 32, 32, modes="U:8x2p-60\n")
    g = read_geometry(sysfs)
    assert (g.width, g.height, g.stride) == (8, 2, 32)


def test_pack_formats() -> None:
    img = np.array([[0, 255]], np.uint8)
    assert pack(img, 8, 3) == b"\x00\xff\x00"
    assert pack(img, 16, 4) == b"\x00\x00\xff\xff"
    rgb = np.array([[[255, 128, 8]]], np.uint8)
    assert pack(rgb, 16, 2) == (((255 >> 3) << 11) | ((128 >> 2) << 5) | (8 >> 3)).to_bytes(2, "little")
    assert pack(rgb, 24, 4) == b"\x08\x80\xff\x00"
    assert pack(rgb, 24, 3, order="rgb") == b"\xff\x80\x08"
    assert pack(rgb, 32, 4) == b"\x08\x80\xff\x00"
    with pytest.raises(ValueError, match="exceeds stride"):
        pack(img, 32, 7)


def test_16bpp_device(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 4, 2, 16, 8)
    p = projector(dev, sysfs)
    p.connect()
    p.show(Pattern("w", "white"))
    assert dev.read_bytes() == b"\xff" * 16


def test_geometry_override_and_rgb_order(tmp_path: Path) -> None:
    dev = tmp_path / "fbX"
    dev.write_bytes(b"")
    cfg = FramebufferProjectorConfig(
        driver="framebuffer",
        device=str(dev),
        pixel_format="rgb",
        geometry=Geometry(width=3, height=2, bits_per_pixel=24),
    )
    p = FramebufferProjector(cfg, sysfs_root=tmp_path / "nowhere")
    p.connect()
    p.show(Pattern("w", "white"))
    assert dev.read_bytes() == b"\xff" * 18
    assert p.info().settings["geometry_from"] == "config"


def test_missing_sysfs_or_device_is_a_device_error(tmp_path: Path) -> None:
    p = FramebufferProjector(FramebufferProjectorConfig(driver="framebuffer", device="/dev/fb9"), sysfs_root=tmp_path)
    with pytest.raises(DeviceError, match=r"cannot read .*fb9/virtual_size"):
        p.connect()
    dev, sysfs = fake_fb(tmp_path, 4, 2, 32, 16)
    dev.unlink()
    with pytest.raises(DeviceError, match="cannot open"):
        projector(dev, sysfs).connect()
    with pytest.raises(DeviceError, match="not connected"):
        projector(dev, sysfs).show(CHECK)


def test_bad_sysfs_values(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 4, 2, 32, 8)
    with pytest.raises(DeviceError, match="stride 8 .* shorter than a row"):
        read_geometry(sysfs)
    (sysfs / "bits_per_pixel").write_text("12")
    with pytest.raises(DeviceError, match="12 bits per pixel"):
        read_geometry(sysfs)


def test_with_block_goes_dark_on_abort(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 4, 2, 32, 16)
    with pytest.raises(RuntimeError), projector(dev, sysfs) as p:
        p.show(Pattern("w", "white"))
        assert dev.read_bytes() == b"\xff\xff\xff\x00" * 8
        raise RuntimeError("abort")
    assert not any(dev.read_bytes())


@pytest.mark.parametrize("lag", [0, 1, 3])
def test_latency_measurement_counts_stale_frames(tmp_path: Path, lag: int) -> None:
    dev, sysfs = fake_fb(tmp_path, 4, 2, 32, 16)
    p = projector(dev, sysfs)
    p.connect()

    def source() -> np.ndarray:
        lit = p.current() is not None and p.current().kind == "white"  # type: ignore[union-attr]
        return np.full((2, 2, 3), 200 if lit else 12, np.uint8)

    fake = FakeVideoCapture(source, lag=lag)
    cam = V4l2Camera(V4l2CameraConfig(driver="v4l2"), open_capture=lambda dev: fake)
    cam.connect()
    assert measure_latency(p, cam, max_frames=6) == lag
    assert p.current() is not None and p.current().kind == "black"  # type: ignore[union-attr]


def test_latency_without_contrast_raises(tmp_path: Path) -> None:
    dev, sysfs = fake_fb(tmp_path, 4, 2, 32, 16)
    p = projector(dev, sysfs)
    p.connect()
    fake = FakeVideoCapture(lambda: np.full((2, 2, 3), 50, np.uint8))
    cam = V4l2Camera(V4l2CameraConfig(driver="v4l2"), open_capture=lambda dev: fake)
    cam.connect()
    with pytest.raises(DeviceError, match="aimed at the sample"):
        measure_latency(p, cam)


@pytest.fixture(params=["sim", "framebuffer"])
def any_projector(request: pytest.FixtureRequest, tmp_path: Path) -> Projector:
    from rig.sim.devices import SimProjector

    if request.param == "sim":
        return SimProjector()
    dev, sysfs = fake_fb(tmp_path, 8, 4, 32, 32)
    return projector(dev, sysfs)


def test_projector_conformance(any_projector: Projector) -> None:
    p = any_projector
    assert isinstance(p, Projector)
    p.connect()
    p.show(CHECK)
    assert p.current() == CHECK
    p.dark()
    cur = p.current()
    assert cur is not None and cur.kind == "black" and cur.lit_fraction == 0.0
    assert p.info().kind == "projector"
    p.close()
    p.close()
