"""The camera through OpenCV's V4L2 backend (`cv2.VideoCapture(device, cv2.CAP_V4L2)`).

Order matters to V4L2: pixel format (FOURCC), then size, then frame rate, then controls. Controls persist
in the device between runs, so every one that affects radiometry is set explicitly: manual exposure (with
the UVC quirk of selecting aperture priority, 3, before manual, 1, so that the exposure value sticks), fixed
gain, auto white balance and autofocus off. `set()` may silently clamp or ignore a value, so each one is
read back and compared; a difference fails the connect (`on_mismatch: fail`) or is logged and kept in
`mismatches` (`warn`).

Frames: 8-bit formats are decoded by OpenCV to BGR and converted here to RGB (GREY to one channel);
Y16/Y10 are read raw (`CAP_PROP_CONVERT_RGB = 0`) as 16-bit single channel, Y10 scaled to full scale
(`<< 6`) so that uint16 full scale is 1.0 as everywhere in cbm. The capture object is injected
(`open_capture`), so tests run this code with a fake standing in for `cv2.VideoCapture`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from rig.config import V4l2CameraConfig
from rig.devices import DeviceInfo
from rig.errors import DeviceError, DeviceTimeout, ProtocolError

log = logging.getLogger(__name__)

# cv2 property ids (stable numbers of OpenCV's videoio API; cv2 itself is imported only to open a device)
CAP_PROP_POS_MSEC = 0
CAP_PROP_FRAME_WIDTH = 3
CAP_PROP_FRAME_HEIGHT = 4
CAP_PROP_FPS = 5
CAP_PROP_FOURCC = 6
CAP_PROP_GAIN = 14
CAP_PROP_CONVERT_RGB = 16
CAP_PROP_AUTO_EXPOSURE = 21
CAP_PROP_EXPOSURE = 15
CAP_PROP_FOCUS = 28
CAP_PROP_BUFFERSIZE = 38
CAP_PROP_AUTOFOCUS = 39
CAP_PROP_WB_TEMPERATURE = 45
CAP_PROP_AUTO_WB = 44

SIXTEEN_BIT = {"Y16 ": 16, "Y10 ": 10, "Y12 ": 12}
V4L2_AUTO_EXPOSURE_MANUAL = 1
V4L2_AUTO_EXPOSURE_APERTURE_PRIORITY = 3


class VideoCaptureLike(Protocol):
    """The part of `cv2.VideoCapture` the driver uses."""

    def isOpened(self) -> bool: ...  # noqa: N802 (OpenCV's names)
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def grab(self) -> bool: ...
    def release(self) -> None: ...


def fourcc_code(s: str) -> int:
    s = (s + "    ")[:4]
    return ord(s[0]) | (ord(s[1]) << 8) | (ord(s[2]) << 16) | (ord(s[3]) << 24)


def fourcc_str(code: float) -> str:
    c = int(code)
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4))


def _open_cv2(device: str | int) -> VideoCaptureLike:
    import cv2

    # OpenCV logs its own warning for a device it cannot open; connect() raises a clearer error
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        cap: VideoCaptureLike = cv2.VideoCapture(device, cv2.CAP_V4L2)
    finally:
        cv2.utils.logging.setLogLevel(level)
    return cap


class V4l2Camera:
    """`rig.devices.Camera` on a V4L2 device."""

    driver = "v4l2"

    def __init__(
        self, config: V4l2CameraConfig, *, open_capture: Callable[[str | int], VideoCaptureLike] | None = None
    ) -> None:
        self.config = config
        self._open_capture = open_capture or _open_cv2  # looked up now: tests may stand in for OpenCV
        self._cap: VideoCaptureLike | None = None
        self.fourcc = (config.fourcc + "    ")[:4]
        self.readback: dict[str, float | str] = {}
        self.mismatches: list[str] = []
        self.failed_reads = 0
        self.dropped_frames = 0
        self._last_ts: float | None = None

    # ---------------------------------------------------------------------------------- connect
    def _planned(self) -> list[tuple[str, int, float]]:
        """(name, property, value) in the order V4L2 wants them."""
        c = self.config
        out: list[tuple[str, int, float]] = [("fourcc", CAP_PROP_FOURCC, float(fourcc_code(self.fourcc)))]
        out.append(("convert_rgb", CAP_PROP_CONVERT_RGB, 0.0 if self.fourcc in SIXTEEN_BIT else 1.0))
        out.append(("buffer_size", CAP_PROP_BUFFERSIZE, float(c.buffer_size)))
        if c.width is not None and c.height is not None:
            out += [("width", CAP_PROP_FRAME_WIDTH, float(c.width)), ("height", CAP_PROP_FRAME_HEIGHT, float(c.height))]
        if c.fps is not None:
            out.append(("fps", CAP_PROP_FPS, c.fps))
        if c.exposure_us is not None:
            # UVC quirk: select aperture priority, then manual, or the manual exposure may not stick
            out.append(("auto_exposure(3)", CAP_PROP_AUTO_EXPOSURE, float(V4L2_AUTO_EXPOSURE_APERTURE_PRIORITY)))
            out.append(("auto_exposure", CAP_PROP_AUTO_EXPOSURE, float(V4L2_AUTO_EXPOSURE_MANUAL)))
            out.append(("exposure", CAP_PROP_EXPOSURE, c.exposure_us / c.exposure_unit_us))
        if c.gain is not None:
            out.append(("gain", CAP_PROP_GAIN, c.gain))
        out.append(("auto_wb", CAP_PROP_AUTO_WB, 0.0))
        if c.white_balance_k is not None:
            out.append(("wb_temperature", CAP_PROP_WB_TEMPERATURE, c.white_balance_k))
        out.append(("autofocus", CAP_PROP_AUTOFOCUS, 0.0))
        if c.focus is not None:
            out.append(("focus", CAP_PROP_FOCUS, c.focus))
        return out

    def connect(self) -> None:
        """Open the device, apply every setting in order, read each back and compare."""
        if self._cap is not None:
            return
        dev = self.config.device
        cap = self._open_capture(dev)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"camera: cannot open {dev} through V4L2 (missing device, busy, or no permission)",
                              device="camera")
        self._cap = cap
        planned = self._planned()
        for _name, prop, value in planned:
            cap.set(prop, value)  # the return value is unreliable; the read-back below is the check
        self.readback, self.mismatches = {}, []
        for name, prop, value in planned:
            if name.endswith("(3)"):
                continue
            got = cap.get(prop)
            self.readback[name] = fourcc_str(got) if prop == CAP_PROP_FOURCC else got
            if not self._same(prop, value, got):
                shown = (fourcc_str(value), fourcc_str(got)) if prop == CAP_PROP_FOURCC else (f"{value:g}", f"{got:g}")
                self.mismatches.append(f"{name}: asked {shown[0]}, got {shown[1]}")
        if self.mismatches:
            msg = f"camera {dev}: driver clamped or ignored settings: " + "; ".join(self.mismatches)
            if self.config.on_mismatch == "fail":
                self.close()
                raise DeviceError(msg, device="camera")
            log.warning("%s", msg)
        if self.fourcc == "MJPG":
            log.warning("camera %s: MJPG is lossy 8-bit compression; prefer YUYV or Y16 for radiometry", dev)
        self._last_ts = None

    def _same(self, prop: int, asked: float, got: float) -> bool:
        if prop == CAP_PROP_FOURCC:
            return int(asked) == int(got)
        if not math.isfinite(got):
            return False
        return abs(got - asked) <= self.config.tolerance * max(1.0, abs(asked))

    # ----------------------------------------------------------------------------------- frames
    @property
    def bit_depth(self) -> int:
        return 16 if self.fourcc in SIXTEEN_BIT else 8

    def missing_capability(self, name: str) -> str | None:
        """`rig.devices.ConfiguredCapabilities`: exposure control needs a manual exposure."""
        if name == "exposure_control" and self.config.exposure_us is None:
            return "set camera.exposure_us: exposure brackets need a manual exposure"
        return None

    def set_exposure_scale(self, scale: float) -> None:
        """Exposure `scale` times the configured `exposure_us` (exposure brackets); read back, then the
        configured number of frames discarded, since queued frames still carry the old exposure."""
        c = self.config
        if c.exposure_us is None:
            raise DeviceError("camera: exposure brackets need a manual exposure (set camera.exposure_us)",
                              device="camera")
        cap = self._require()
        asked = c.exposure_us * scale / c.exposure_unit_us
        cap.set(CAP_PROP_EXPOSURE, asked)
        got = cap.get(CAP_PROP_EXPOSURE)
        if not self._same(CAP_PROP_EXPOSURE, asked, got):
            raise DeviceError(f"camera {c.device}: exposure x{scale:g}: asked {asked:g}, driver gave {got:g} "
                              "(outside the camera's range or the frame interval)", device="camera")
        if c.discard:
            self.flush(c.discard)

    def _require(self) -> VideoCaptureLike:
        if self._cap is None:
            raise DeviceError("camera: not connected (call connect() first)", device="camera")
        return self._cap

    def flush(self, n: int) -> None:
        """Discard n queued frames (grab without decoding); failed grabs count against the retry bound."""
        cap = self._require()
        failures = 0
        done = 0
        while done < n:
            if cap.grab():
                done += 1
                failures = 0
                self._note_timestamp(cap)
            else:
                failures += 1
                self.failed_reads += 1
                if failures > self.config.read_retries:
                    raise DeviceTimeout(
                        f"camera {self.config.device}: {failures} failed grabs in a row while discarding stale frames",
                        command="grab",
                        device="camera",
                    )

    def _note_timestamp(self, cap: VideoCaptureLike) -> bool:
        """Track the driver's frame timestamp: False when it did not advance (a repeated, stale frame);
        gaps over 1.5 frame intervals count as dropped frames."""
        ts = cap.get(CAP_PROP_POS_MSEC)
        prev, self._last_ts = self._last_ts, ts
        if prev is None or not math.isfinite(ts) or ts <= 0:
            return True
        if ts <= prev:
            return False
        fps = self.config.fps
        if fps:
            interval = 1000.0 / fps
            missed = int(round((ts - prev) / interval)) - 1
            if missed > 0:
                self.dropped_frames += missed
                log.warning("camera %s: %d frame(s) dropped", self.config.device, missed)
        return True

    def _read_one(self) -> np.ndarray:
        cap = self._require()
        failures = 0
        while True:
            ok, frame = cap.read()
            fresh = self._note_timestamp(cap) if ok else False
            if ok and frame is not None and fresh:
                return self._convert(frame)
            failures += 1
            self.failed_reads += 1
            if failures > self.config.read_retries:
                why = "repeated a stale frame" if ok and frame is not None else "failed to read"
                raise DeviceTimeout(
                    f"camera {self.config.device}: {why} {failures} times in a row "
                    f"(bound read_retries={self.config.read_retries})",
                    command="read",
                    device="camera",
                )

    def _convert(self, frame: np.ndarray) -> np.ndarray:
        """Driver frame -> (H, W, C) in the camera's integer dtype, RGB order."""
        c = self.config
        if c.width is not None and (frame.shape[1], frame.shape[0]) != (c.width, c.height):
            raise ProtocolError(
                f"camera {c.device}: frame is {frame.shape[1]}x{frame.shape[0]}, configured {c.width}x{c.height}",
                command="read",
                device="camera",
            )
        if self.fourcc in SIXTEEN_BIT:
            if frame.dtype != np.uint16:
                raise ProtocolError(
                    f"camera {c.device}: {self.fourcc.strip()} frame arrived as {frame.dtype}, "
                    "expected uint16 (the driver ignored CONVERT_RGB=0?)",
                    command="read",
                    device="camera",
                )
            img = frame.reshape(frame.shape[0], frame.shape[1], 1)
            shift = 16 - SIXTEEN_BIT[self.fourcc]
            return (img << shift) if shift else img.copy()
        if frame.dtype != np.uint8:
            raise ProtocolError(f"camera {c.device}: frame arrived as {frame.dtype}, expected uint8", command="read",
                                device="camera")
        if frame.ndim == 2:
            return frame[:, :, None].copy()
        if self.fourcc in ("GREY", "Y8  ", "Y800"):
            return np.ascontiguousarray(frame[:, :, :1])
        return np.ascontiguousarray(frame[:, :, ::-1])  # OpenCV's BGR -> RGB

    def capture(self, average: int = 1) -> np.ndarray:
        """One frame (H, W, C), the rounded mean of `average` frames, in uint8 or uint16."""
        if average < 1:
            raise ValueError(f"average must be >= 1, got {average}")
        first = self._read_one()
        if average == 1:
            return first
        acc = first.astype(np.float64)
        for _ in range(average - 1):
            f = self._read_one()
            if f.shape != first.shape:
                raise ProtocolError(f"camera {self.config.device}: frame shape changed {first.shape} -> {f.shape}",
                                    device="camera")
            acc += f
        return np.rint(acc / average).astype(first.dtype)

    def info(self) -> DeviceInfo:
        c = self.config
        return DeviceInfo(
            "camera",
            "v4l2",
            f"V4L2 {c.device} {self.fourcc.strip()}",
            {
                **self.readback,
                "bit_depth": self.bit_depth,
                "mismatches": list(self.mismatches),
                "failed_reads": self.failed_reads,
                "dropped_frames": self.dropped_frames,
            },
        )

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def __enter__(self) -> V4l2Camera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
