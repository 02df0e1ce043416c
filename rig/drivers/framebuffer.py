"""The projector as a Linux framebuffer (`/dev/fbN`), no desktop needed.

Geometry, bits per pixel and stride come from sysfs (`/sys/class/graphics/fbN/{virtual_size, modes,
bits_per_pixel, stride}`; the folder is injectable, and `geometry:` in the config overrides it). Patterns
are packed into the framebuffer's pixel format (8-bit grey, RGB565, 24-bit BGR/RGB, 32-bit BGRX/RGBX),
each row padded to the stride, and written at offset 0 in one `pwrite`. The projector shows black on
`dark()`, on `close()` and on leaving a `with` block (abort included). An "off" pattern is shown as black:
a framebuffer cannot turn the lamp off.

`measure_latency(projector, camera)` alternates white and black and counts the frames the camera still
delivers from before each change: the number of frames to discard after a pattern change.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbm.patterns import BLACK, WHITE, Pattern
from rig.config import FramebufferProjectorConfig
from rig.devices import Camera, DeviceInfo, Projector
from rig.errors import DeviceError


@dataclass(frozen=True)
class FbGeometry:
    width: int
    height: int
    bits_per_pixel: int
    stride: int
    source: str  # "sysfs <folder>" or "config"


def _read(folder: Path, name: str) -> str:
    try:
        return (folder / name).read_text().strip()
    except OSError as exc:
        raise DeviceError(f"projector: cannot read {folder / name}: {exc.strerror or exc}",
                          device="projector") from None


def read_geometry(folder: str | Path) -> FbGeometry:
    """Visible size (first of `modes`, else `virtual_size`), bits per pixel and stride from sysfs."""
    f = Path(folder)
    try:
        modes = (f / "modes").read_text().split()
    except OSError:
        modes = []
    try:
        if modes:  # e.g. "U:1920x1080p-0"
            size = modes[0].split(":")[-1].split("p")[0].split("i")[0]
            w, h = (int(v) for v in size.split("x"))
        else:
            w, h = (int(v) for v in _read(f, "virtual_size").split(","))
        bpp = int(_read(f, "bits_per_pixel"))
        stride = int(_read(f, "stride"))
    except ValueError as exc:
        raise DeviceError(f"projector: unreadable framebuffer geometry in {f}: {exc}", device="projector") from None
    if bpp not in (8, 16, 24, 32):
        raise DeviceError(f"projector: {bpp} bits per pixel in {f} is not supported (8, 16, 24, 32)",
                          device="projector")
    if stride < w * bpp // 8:
        raise DeviceError(f"projector: stride {stride} in {f} is shorter than a row ({w} px x {bpp} bpp)",
                          device="projector")
    return FbGeometry(w, h, bpp, stride, f"sysfs {f}")


def pack(img: np.ndarray, bits_per_pixel: int, stride: int, order: str = "bgr") -> bytes:
    """(H, W) uint8 grey or (H, W, 3) uint8 RGB -> framebuffer bytes, rows padded to `stride`."""
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError(f"expected (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
    rgb = np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img
    h, w = rgb.shape[:2]
    if bits_per_pixel == 8:
        px = rgb[:, :, 1:2] if img.ndim == 3 else img[:, :, None]
    elif bits_per_pixel == 16:  # RGB565, little endian
        r, g, b = (rgb[:, :, i].astype(np.uint16) for i in range(3))
        v = ((r >> 3) << 11) | ((g >> 2) << 5) | (b >> 3)
        px = v.astype("<u2").view(np.uint8).reshape(h, w, 2)
    else:
        chans = rgb[:, :, ::-1] if order == "bgr" else rgb
        if bits_per_pixel == 32:
            chans = np.concatenate([chans, np.zeros((h, w, 1), np.uint8)], axis=2)
        px = chans
    row = px.reshape(h, -1)
    if row.shape[1] > stride:
        raise ValueError(f"row of {row.shape[1]} bytes exceeds stride {stride}")
    out = np.zeros((h, stride), np.uint8)
    out[:, : row.shape[1]] = row
    return out.tobytes()


class FramebufferProjector:
    """`rig.devices.Projector` on /dev/fbN."""

    driver = "framebuffer"

    def __init__(self, config: FramebufferProjectorConfig, *, sysfs_root: str | Path = "/sys/class/graphics") -> None:
        self.config = config
        self._sysfs_root = Path(sysfs_root)
        self.geometry: FbGeometry | None = None
        self._fd = -1
        self._pattern: Pattern | None = None
        self.writes = 0

    @property
    def sysfs_folder(self) -> Path:
        if self.config.sysfs is not None:
            return Path(self.config.sysfs)
        return self._sysfs_root / Path(self.config.device).name

    def connect(self) -> None:
        if self._fd >= 0:
            return
        g = self.config.geometry
        if g is not None:
            stride = g.stride or g.width * g.bits_per_pixel // 8
            if stride < g.width * g.bits_per_pixel // 8:
                raise DeviceError(f"projector: configured stride {stride} is shorter than a row", device="projector")
            self.geometry = FbGeometry(g.width, g.height, g.bits_per_pixel, stride, "config")
        else:
            self.geometry = read_geometry(self.sysfs_folder)
        try:
            self._fd = os.open(self.config.device, os.O_RDWR)
        except OSError as exc:
            raise DeviceError(f"projector: cannot open {self.config.device}: {exc.strerror or exc}",
                              device="projector") from None
        self.dark()

    def _write(self, data: bytes) -> None:
        try:
            n = os.pwrite(self._fd, data, 0)
        except OSError as exc:
            raise DeviceError(f"projector: write to {self.config.device} failed: {exc.strerror or exc}",
                              device="projector") from None
        if n != len(data):
            raise DeviceError(f"projector: short write to {self.config.device} ({n} of {len(data)} bytes)",
                              device="projector")
        self.writes += 1

    def frame_bytes(self, pattern: Pattern) -> bytes:
        g = self.geometry
        if g is None:
            raise DeviceError("projector: not connected (call connect() first)", device="projector")
        order = "rgb" if self.config.pixel_format == "rgb" else "bgr"
        return pack(pattern.image(g.width, g.height), g.bits_per_pixel, g.stride, order)

    def show(self, pattern: Pattern) -> None:
        if self._fd < 0:
            raise DeviceError("projector: not connected (call connect() first)", device="projector")
        self._write(self.frame_bytes(pattern))
        self._pattern = pattern

    def dark(self) -> None:
        self.show(BLACK)

    def current(self) -> Pattern | None:
        return self._pattern

    def info(self) -> DeviceInfo:
        g = self.geometry
        ident = f"framebuffer {self.config.device}"
        if g is None:
            return DeviceInfo("projector", "framebuffer", ident, {})
        return DeviceInfo(
            "projector",
            "framebuffer",
            f"{ident} {g.width}x{g.height} {g.bits_per_pixel}bpp",
            {
                "width": g.width,
                "height": g.height,
                "bits_per_pixel": g.bits_per_pixel,
                "stride": g.stride,
                "geometry_from": g.source,
                "pixel_format": self.config.pixel_format,
            },
        )

    def close(self) -> None:
        """Black, then close (idempotent)."""
        if self._fd < 0:
            return
        try:
            self.dark()
        finally:
            os.close(self._fd)
            self._fd = -1
            self._pattern = None

    def __enter__(self) -> FramebufferProjector:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def measure_latency(
    projector: Projector, camera: Camera, *, max_frames: int = 12, repeats: int = 2, min_contrast: float = 0.05
) -> int:
    """Frames the camera still shows from before a pattern change (the discard count after a change).

    Alternates black -> white -> black `repeats` times; after each change reads `max_frames` frames and
    finds the first whose mean crossed halfway from the previous level to the new one (the last frame).
    Leaves the projector showing black.

    Parameters
    ----------
    projector : Projector
        Connected; it must light what the camera sees.
    camera : Camera
        Connected.
    max_frames : int
        Frames read after each change; a latency of ``max_frames - 1`` or more is an error.
    repeats : int
        Black/white cycles; the worst latency seen is returned.
    min_contrast : float
        Least white-black difference, as a fraction of the camera's full scale.

    Returns
    -------
    int
        Frames to discard after each pattern change.

    Raises
    ------
    DeviceError
        When white and black differ by less than `min_contrast` (projector off, not aimed at the sample,
        or covered) or the camera takes too many frames to follow.
    """
    full = float(2**camera.bit_depth - 1)
    worst = 0
    projector.show(BLACK)
    camera.flush(max_frames)
    level = float(camera.capture().mean())
    for _ in range(repeats):
        for pattern in (WHITE, BLACK):
            projector.show(pattern)
            means = [float(camera.capture().mean()) for _ in range(max_frames)]
            after = means[-1]
            if abs(after - level) < min_contrast * full:
                raise DeviceError(
                    f"projector latency: white and black differ by {abs(after - level):.0f} of "
                    f"{full:.0f}; is the projector on and aimed at the sample?"
                , device="projector")
            mid = (level + after) / 2
            k = next(i for i, m in enumerate(means) if (m > mid) == (after > level))
            if k == max_frames - 1:
                raise DeviceError(
                    f"projector latency: the camera took {k} frames to follow a change; "
                    f"raise max_frames above {max_frames}"
                , device="projector")
            worst = max(worst, k)
            level = after
    projector.show(BLACK)
    return worst
