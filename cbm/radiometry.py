"""The apply side of radiometric calibration: what `calib.radiometry` estimates (dark frame, flat field,
camera response curve), applied to frames before separation, and exposure brackets merged into one linear
frame. `calib` estimates; `cbm` (separation, the session reader) and `rig` apply.

All functions take float32 images (full scale 1) and return float32; no files, no printing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cbm.errors import InputError

CLIP_LEVEL = 0.999  # a frame value at or above this (full scale 1) is taken as clipped



def frame_stack(frames: np.ndarray | list[np.ndarray], name: str) -> np.ndarray:
    """(K, H, W, C) float32 frames from one frame or a stack; `name` goes into the error."""
    s = np.asarray(frames, np.float32)
    if s.ndim == 3:
        s = s[None]
    if s.ndim != 4 or s.shape[0] == 0:
        raise InputError(f"{name}: expected (K, H, W, C) frames, got shape {s.shape}")
    return s


def subtract_dark(frame: np.ndarray, dark: np.ndarray | None) -> np.ndarray:
    """frame - dark (no dark: the frame as float32)."""
    f = np.asarray(frame, np.float32)
    if dark is None:
        return f
    if dark.shape != f.shape[-3:]:
        raise InputError(f"dark frame {dark.shape} does not match frame {f.shape}")
    return (f - dark).astype(np.float32)


def apply_flat(frame: np.ndarray, flat: np.ndarray | None, dark: np.ndarray | None = None) -> np.ndarray:
    """(frame - dark) / flat, for one frame (H, W, C) or a stack (N, H, W, C)."""
    f = subtract_dark(frame, dark)
    if flat is None:
        return f
    if flat.shape != f.shape[-3:]:
        raise InputError(f"flat field {flat.shape} does not match frame {f.shape}")
    return (f / flat).astype(np.float32)


@dataclass(frozen=True)
class ResponseCurve:
    """Inverse camera response: frame value v in [0, 1] -> linear value, 1 at v = 1 (monotone)."""

    values: np.ndarray  # (K,) increasing frame values
    linear: np.ndarray  # (K,) linear values

    def linearize(self, frames: np.ndarray) -> np.ndarray:
        f = np.asarray(frames, np.float32)
        return np.interp(f, self.values, self.linear).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"values": np.round(self.values, 6).tolist(), "linear": np.round(self.linear, 6).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResponseCurve:
        v, lin = np.asarray(d["values"], np.float64), np.asarray(d["linear"], np.float64)
        if v.shape != lin.shape or v.ndim != 1 or len(v) < 2 or np.any(np.diff(v) <= 0) or np.any(np.diff(lin) < 0):
            raise InputError("response curve: expected increasing 'values' and non-decreasing 'linear' lists")
        return cls(v, lin)


def merge_brackets(frames: np.ndarray, exposures: np.ndarray, *, dark: np.ndarray | None = None,
                   response: ResponseCurve | None = None, level: float = CLIP_LEVEL,
                   low: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Merge an exposure bracket (K, H, W, C) at relative exposures (K,) into one linear frame.

    Returns (H, W, C) float32 in units of the exposure-1 frame, and (H, W) bool valid (False where every
    exposure clipped: those pixels hold the shortest exposure's value, to be treated as missing)."""
    s = frame_stack(frames, "bracket")
    t = np.asarray(exposures, np.float64).reshape(-1)
    if len(t) != len(s) or np.any(~np.isfinite(t)) or np.any(t <= 0):
        raise InputError(f"exposures: expected {len(s)} positive values, got {t.tolist()}")
    clipped = (s >= level).any(axis=-1, keepdims=True)
    lin = s if response is None else response.linearize(s)
    lin = subtract_dark(lin, dark)
    w = np.where(clipped | (s < low), 0.0, t[:, None, None, None]).astype(np.float32)
    # values below `low` carry little signal but are kept when nothing better exists
    w_low = np.where(clipped, 0.0, 1e-6 * t[:, None, None, None]).astype(np.float32)
    w = w + w_low
    num = (w * lin / t[:, None, None, None].astype(np.float32)).sum(axis=0)
    den = w.sum(axis=0)
    k0 = int(np.argmin(t))
    out = np.where(den > 0, num / np.maximum(den, 1e-30), lin[k0] / np.float32(t[k0]))
    return out.astype(np.float32), (den[..., 0] > 0)
