"""Files of the calibration (the only calib module that touches them): frame lists from a folder or an
`.lp`, frames read as linear float32, the lights JSON report, `.lp` output, small JSON documents.

Sessions are read by the `rig calib` command (calib does not import rig); it hands the frame paths here.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.sphere import LightCalibration
from cbm.errors import InputError

IMAGE_EXTS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")
LIGHTS_SCHEMA = "cbm-rig.calib-lights/1"
ARM_SCHEMA = "cbm-rig.calib-arm/1"


@dataclass(frozen=True)
class FrameList:
    """Images to calibrate: names for the report, paths, and nominal directions when the source has them."""

    names: tuple[str, ...]
    paths: tuple[Path, ...]
    nominal: np.ndarray | None = None
    source: str = ""


def list_folder(folder: str | os.PathLike[str]) -> FrameList:
    """The images of a folder, sorted by name."""
    p = Path(folder)
    if not p.is_dir():
        raise InputError(f"{p}: no such folder")
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS
                   and not f.name.startswith("."))
    if not files:
        raise InputError(f"{p}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
    return FrameList(tuple(f.name for f in files), tuple(files), None, str(p))


def list_lp(path: str | os.PathLike[str]) -> FrameList:
    """The images an `.lp` lists (its directions are kept only as nominal ones for the report)."""
    from cbm.io.lp import read_lp

    lp = read_lp(path, intensities=False)
    return FrameList(lp.names, lp.paths, lp.directions, str(path))


def read_frame(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a frame as linear values.

    Parameters
    ----------
    path : path-like
        An image file; 8-bit sRGB files are decoded to linear.

    Returns
    -------
    ndarray, shape (H, W, C), float32
        Full scale 1.

    Raises
    ------
    InputError
        When the file cannot be read as an image.
    """
    from cbm.io.images import image_encoding, read_image, srgb_to_linear, to_float

    img = to_float(read_image(path))
    if img.dtype != np.float32:
        img = img.astype(np.float32)
    if image_encoding(path) == "srgb":
        img = srgb_to_linear(img)
    return img


class LazyFrames(Sequence[np.ndarray | None]):
    """Frames read when indexed (None where unreadable; the error kept in `errors`), so that a calibration
    of many large frames holds one at a time. `subtract` (e.g. the ambient frame) is removed from each."""

    def __init__(self, paths: Sequence[Path], subtract: np.ndarray | None = None) -> None:
        self.paths = list(paths)
        self.subtract = subtract
        self.errors = [""] * len(self.paths)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):  # type: ignore[no-untyped-def, override]
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        try:
            f = read_frame(self.paths[i])
        except (InputError, OSError) as exc:
            self.errors[i] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return None
        if self.subtract is not None and self.subtract.shape == f.shape:
            f = np.clip(f - self.subtract, 0.0, None).astype(np.float32)
        return f


def read_frames(paths: Sequence[Path], subtract: np.ndarray | None = None
                ) -> tuple[list[np.ndarray | None], list[str]]:
    """Frames (None where unreadable) and the per-frame read errors ("" when read)."""
    frames: list[np.ndarray | None] = []
    errors: list[str] = []
    for p in paths:
        try:
            f = read_frame(p)
            if subtract is not None and subtract.shape == f.shape:
                f = np.clip(f - subtract, 0.0, None).astype(np.float32)
            frames.append(f)
            errors.append("")
        except (InputError, OSError) as exc:
            frames.append(None)
            errors.append(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    return frames, errors


def write_float_image(path: str | os.PathLike[str], img: np.ndarray) -> None:
    """A float32 calibration image (dark frame, flat field) as EXR/TIFF, atomically."""
    from cbm.io.images import write_image

    write_image(path, np.asarray(img, np.float32))


def read_stack(frames: FrameList) -> np.ndarray:
    """Read every frame of a list (see `read_frame`).

    Parameters
    ----------
    frames : FrameList

    Returns
    -------
    ndarray, shape (N, H, W, C), float32

    Raises
    ------
    InputError
        When a frame is unreadable or the frames differ in size.
    """
    imgs = [read_frame(p) for p in frames.paths]
    shapes = {i.shape for i in imgs}
    if len(shapes) != 1:
        raise InputError(f"{frames.source}: frames differ in size: {sorted(shapes)}")
    return np.stack(imgs).astype(np.float32)


def list_frames(path: str | os.PathLike[str]) -> FrameList:
    """A folder of images or an `.lp` listing them."""
    p = Path(path)
    if p.is_dir():
        return list_folder(p)
    if p.suffix.lower() == ".lp":
        return list_lp(p)
    raise InputError(f"{p}: expected a folder of images or an .lp file")


def _r(x: float | None, nd: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def lights_report(cal: LightCalibration, frames: FrameList, read_errors: Sequence[str] = (),
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The lights JSON: per light its direction, reason, residuals (angle to nominal, spread between spheres)
    and highlights; the rejected frames with their reasons; the outlines."""
    lights = []
    for f in cal.frames:
        nominal = None if frames.nominal is None else [round(float(v), 9) for v in frames.nominal[f.index]]
        detail = f.detail
        if read_errors and read_errors[f.index]:
            detail = read_errors[f.index]
        lights.append({
            "index": f.index, "name": f.name, "file": str(frames.paths[f.index]), "ok": f.ok, "reason": f.reason,
            "detail": detail,
            "direction": [round(float(v), 9) for v in f.direction] if f.ok else None,
            "nominal": nominal,
            "residual_deg": _r(f.nominal_error_deg) if f.nominal_error_deg is not None else None,
            "spread_deg": _r(f.spread_deg),
            "highlights": [{"ok": h.ok, "reason": h.reason, "u": _r(h.u, 4), "v": _r(h.v, 4), "area_px": h.area_px,
                            "contrast": _r(h.contrast, 5), "saturated_px": h.saturated_px} for h in f.highlights],
        })
    ok = [x for x in lights if x["ok"]]
    res = [float(f.nominal_error_deg) for f in cal.frames if f.ok and f.nominal_error_deg is not None]
    spreads = [float(f.spread_deg) for f in cal.frames if f.ok]
    return {
        "schema": LIGHTS_SCHEMA, "source": frames.source, "frames": len(lights), "accepted": len(ok),
        "outline_error": cal.outline_error or None,
        "outlines": [o.to_dict() for o in cal.outlines],
        "summary": {"rms_to_nominal_deg": _r(float(np.sqrt(np.mean(np.square(res))))) if res else None,
                    "max_to_nominal_deg": _r(max(res)) if res else None,
                    "max_spread_deg": _r(max(spreads)) if spreads else None},
        "rejected": [{"index": x["index"], "name": x["name"], "reason": x["reason"], "detail": x["detail"]}
                     for x in lights if not x["ok"]],
        "lights": lights, **(extra or {}),
    }


def write_json(path: str | os.PathLike[str], doc: dict[str, Any]) -> None:
    """Write a JSON document atomically (temporary file, fsync, rename)."""
    from cbm.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike[str], schema: str | None = None) -> dict[str, Any]:
    """Read a calibration JSON document (lights, arm, radiometry).

    Parameters
    ----------
    path : path-like
    schema : str, optional
        The document's expected ``schema`` field (e.g. `ARM_SCHEMA`).

    Returns
    -------
    dict

    Raises
    ------
    InputError
        When the file is missing, is not a JSON object, or has another schema.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    from cbm.io.jsondoc import read_json_object

    doc = read_json_object(p)
    if schema is not None and doc.get("schema") != schema:
        raise InputError(f"{p}: schema: expected {schema!r}, got {doc.get('schema')!r}")
    return doc


def write_lights_lp(path: str | os.PathLike[str], cal: LightCalibration, frames: FrameList) -> int:
    """Write the accepted frames' directions as an `.lp` (names relative to its folder); returns the count.
    Rejected frames are left out: their images have no measured light."""
    from cbm.io.lp import write_lp

    p = Path(path)
    folder = p.resolve().parent
    names, dirs = [], []
    for f in cal.frames:
        if f.ok:
            names.append(Path(os.path.relpath(frames.paths[f.index].resolve(), folder)).as_posix())
            dirs.append(f.direction)
    if not names:
        raise InputError(f"{p}: no light was measured in any frame; nothing to write")
    write_lp(p, names, np.asarray(dirs))
    return len(names)
