"""Radiometric calibration: what a pixel value means before anything is fitted to it.

- **Dark frame**: the mean of frames with the lens capped / projector off and no room light, subtracted
  from every frame (sensor offset and fixed-pattern).
- **Flat field**: the gain of every pixel (vignetting, projector falloff, dust) from frames of a uniform
  white reference target, normalized to 1 at the image centre; frames are divided by it.
- **Linearity**: a series of one static view at several exposures must scale with the exposure. `linearity`
  measures the exponent (1 = linear) and the worst relative deviation; `fit_response` recovers a monotone
  response curve (Debevec & Malik 1997, with a smoothness term) that `ResponseCurve.linearize` inverts.
- **Saturation**: clipped pixels per frame (any channel at the clip level); `merge_brackets` merges an
  exposure bracket into one linear frame, each pixel from its unclipped exposures weighted by exposure
  (shot-noise SNR grows with it); pixels clipped in every exposure are returned invalid, never guessed.
- **Black level b and ambient**: b is what an "off" projector pixel still emits relative to an "on" one,
  ``b = median((black - ambient) / (white - ambient))`` over well-lit pixels; the ambient frame (projector
  off) is recorded with its level relative to white.

All functions take float32 images (full scale 1) and return float32; no files, no printing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import lsqr

from cbm.errors import InputError
from cbm.radiometry import (
    CLIP_LEVEL,
    ResponseCurve,
    apply_flat,
    frame_stack,
    merge_brackets,
    subtract_dark,
)

__all__ = ["CLIP_LEVEL", "ResponseCurve", "apply_flat", "merge_brackets", "subtract_dark"]  # the apply side, from cbm


def dark_frame(frames: np.ndarray | list[np.ndarray]) -> np.ndarray:
    """The dark frame: the mean of dark frames, or their median when there are 3 or more (hot pixels, cosmics).

    Parameters
    ----------
    frames : ndarray, shape (K, H, W, C) or (H, W, C), or a list of (H, W, C)
        Float frames taken with the lens capped (or the light off).

    Returns
    -------
    ndarray, shape (H, W, C), float32

    Raises
    ------
    InputError
        When the frames are not a (K, H, W, C) stack.
    """
    s = frame_stack(frames, "dark frames")
    return (np.median(s, axis=0) if len(s) >= 3 else s.mean(axis=0)).astype(np.float32)


def flat_field(white: np.ndarray | list[np.ndarray], dark: np.ndarray | None = None,
               centre_frac: float = 0.1, min_gain: float = 0.05) -> np.ndarray:
    """The flat field: the per-pixel gain seen on a uniform white target, 1 at the image centre.

    Parameters
    ----------
    white : ndarray, shape (K, H, W, C) or (H, W, C), or a list of (H, W, C)
        Float frames of the white target (averaged).
    dark : ndarray, shape (H, W, C), optional
        Subtracted first.
    centre_frac : float
        The reference is the mean over the central `centre_frac` of each side.
    min_gain : float
        Gains below this (dead pixels, outside the target) are set to 1.

    Returns
    -------
    ndarray, shape (H, W, C), float32

    Raises
    ------
    InputError
        When the frames are not a stack, or the image centre is black.
    """
    s = frame_stack(white, "white reference frames")
    w = subtract_dark(s.mean(axis=0), dark)
    h, ww = w.shape[:2]
    dh, dw = max(1, int(h * centre_frac / 2)), max(1, int(ww * centre_frac / 2))
    ref = w[h // 2 - dh : h // 2 + dh + 1, ww // 2 - dw : ww // 2 + dw + 1].mean(axis=(0, 1))
    if np.any(ref <= 0):
        raise InputError("white reference: the image centre is black (no target, or no light)")
    g = w / ref
    return np.where(g >= min_gain, g, 1.0).astype(np.float32)


@dataclass(frozen=True)
class Saturation:
    """Clipped pixels of one frame."""

    mask: np.ndarray  # (H, W) bool, True = clipped in some channel
    fraction: float


def saturation(frame: np.ndarray, level: float = CLIP_LEVEL) -> Saturation:
    """Clipped pixels of one frame.

    Parameters
    ----------
    frame : ndarray, shape (H, W) or (H, W, C)
        Float values, full scale 1.
    level : float
        Values at or above it count as clipped (in any channel).

    Returns
    -------
    Saturation
        The (H, W) mask and the clipped fraction.
    """
    f = np.asarray(frame, np.float32)
    m = np.asarray((f >= level).any(axis=-1) if f.ndim == 3 else f >= level)
    return Saturation(m, float(m.mean()))


def saturation_per_frame(frames: np.ndarray, level: float = CLIP_LEVEL) -> np.ndarray:
    """(N,) clipped fraction of each frame of an (N, H, W, C) stack."""
    s = frame_stack(frames, "frames")
    return (s >= level).any(axis=-1).mean(axis=(1, 2))


@dataclass(frozen=True)
class Linearity:
    """How a camera's values scale with exposure."""

    exponent: float  # v ~ t^exponent; 1 = linear
    max_rel_dev: float  # worst (median over pixels) relative deviation from proportionality
    linear: bool
    pixels: int

    def message(self) -> str:
        if self.linear:
            return f"camera response is linear (exponent {self.exponent:.3f}, deviation {self.max_rel_dev:.1%})"
        return (f"camera response is NOT linear (exponent {self.exponent:.3f}, deviation {self.max_rel_dev:.1%}): "
                "check gamma/tone settings or fit a response curve from an exposure series")


def _series_samples(series: np.ndarray, exposures: np.ndarray, dark: np.ndarray | None, n: int,
                    level: float, low: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values (K, S), usable (K, S), exposures (K,)) of up to ``n`` evenly spread pixels that are neither dark
    (``low``) nor clipped (``level``) at two exposures at least."""
    s = frame_stack(series, "exposure series")
    t = np.asarray(exposures, np.float64).reshape(-1)
    if len(t) != len(s) or len(t) < 2 or np.any(t <= 0):
        raise InputError(f"exposures: expected {len(s)} (>= 2) positive values, got {t.tolist()}")
    g = subtract_dark(s, dark).mean(axis=-1).reshape(len(s), -1)  # (K, P)
    idx = np.linspace(0, g.shape[1] - 1, min(n, g.shape[1])).astype(np.int64)
    g = g[:, idx].astype(np.float64)
    ok = (g > low) & (g < level)
    cols = ok.sum(axis=0) >= 2
    if cols.sum() < 10:
        raise InputError("exposure series: too few pixels that are neither dark nor clipped at two exposures")
    return g[:, cols], ok[:, cols], t


def linearity(series: np.ndarray, exposures: np.ndarray, *, dark: np.ndarray | None = None,
              tolerance: float = 0.02, level: float = CLIP_LEVEL, low: float = 0.01,
              samples: int = 4000) -> Linearity:
    """Check that frames of one static view at several exposures scale with the exposure.

    Parameters
    ----------
    series : ndarray, shape (K, H, W, C)
        The same view at K >= 2 exposures.
    exposures : ndarray, shape (K,)
        Positive exposure times (any unit).
    dark : ndarray, shape (H, W, C), optional
        Subtracted first.
    tolerance : float
        Largest deviation of the exponent from 1, and of the values from proportionality, still called linear.
    level, low : float
        Values at or above `level` (clipped) or at or below `low` (dark) are not used.
    samples : int
        Pixels used, evenly spread.

    Returns
    -------
    Linearity

    Raises
    ------
    InputError
        When the exposures do not match the series, or too few pixels are usable at two exposures.
    """
    g, ok, t = _series_samples(series, exposures, dark, samples, level, low)
    lg, lt = np.log(np.where(ok, g, 1.0)), np.log(t)[:, None]
    # shared exponent, one intercept per pixel: centre each pixel's samples, then one slope
    cnt = ok.sum(axis=0)
    mt = (lt * ok).sum(axis=0) / cnt
    mg = (lg * ok).sum(axis=0) / cnt
    dt, dg = (lt - mt) * ok, (lg - mg) * ok
    beta = float((dt * dg).sum() / max((dt * dt).sum(), 1e-30))
    # deviation from proportionality: per pixel the best k in v = k t, then the worst relative residual
    k = (g * t[:, None] * ok).sum(axis=0) / (t[:, None] ** 2 * ok).sum(axis=0)
    rel = np.where(ok, np.abs(g - k * t[:, None]) / np.maximum(k * t[:, None], 1e-12), 0.0).max(axis=0)
    dev = float(np.median(rel))
    return Linearity(beta, dev, abs(beta - 1) < tolerance and dev < tolerance, int(g.shape[1]))


def fit_response(series: np.ndarray, exposures: np.ndarray, *, knots: int = 33, smooth: float = 10.0,
                 dark: np.ndarray | None = None, samples: int = 2000, level: float = CLIP_LEVEL,
                 low: float = 0.002) -> ResponseCurve:
    """Fit the camera's inverse response from an exposure series (Debevec & Malik).

    g(v) = ln E + ln t on `knots` piecewise-linear knots over [0, 1], with a second-difference smoothness
    term and g(1) = 0 (linear value 1 at full scale); mid-range values weigh most.

    Parameters
    ----------
    series : ndarray, shape (K, H, W, C)
        The same view at K >= 2 exposures.
    exposures : ndarray, shape (K,)
        Positive exposure times.
    knots : int
        Knots of the curve.
    smooth : float
        Weight of the smoothness term.
    dark : ndarray, shape (H, W, C), optional
        Subtracted first.
    samples : int
        Pixels used, evenly spread.
    level, low : float
        Clipped and dark limits of the values used.

    Returns
    -------
    ResponseCurve
        Monotone; maps a camera value to a linear value.

    Raises
    ------
    InputError
        As `linearity`.
    """
    g, ok, t = _series_samples(series, exposures, dark, samples, level, low)
    kk, p = g.shape
    x = np.linspace(0.0, 1.0, knots)
    rows, cols_i, vals, rhs = [], [], [], []
    r = 0
    wts = 1.0 - np.abs(2 * g - 1)  # the hat weight of Debevec & Malik: trust mid-range values most
    for j in range(p):
        for k in range(kk):
            if not ok[k, j]:
                continue
            pos = g[k, j] * (knots - 1)
            i0 = min(int(pos), knots - 2)
            f = pos - i0
            w = wts[k, j] + 1e-3
            rows += [r, r, r]
            cols_i += [i0, i0 + 1, knots + j]
            vals += [w * (1 - f), w * f, -w]
            rhs.append(w * np.log(t[k]))
            r += 1
    for i in range(1, knots - 1):
        rows += [r, r, r]
        cols_i += [i - 1, i, i + 1]
        vals += [smooth, -2 * smooth, smooth]
        rhs.append(0.0)
        r += 1
    rows.append(r)
    cols_i.append(knots - 1)
    vals.append(100.0)
    rhs.append(0.0)
    r += 1
    a = coo_matrix((vals, (rows, cols_i)), shape=(r, knots + p)).tocsr()
    sol = lsqr(a, np.asarray(rhs), atol=1e-12, btol=1e-12, iter_lim=20000)[0]
    lin = np.exp(sol[:knots] - sol[knots - 1])
    lin = np.maximum.accumulate(lin)  # monotone
    lin[0] = 0.0  # a dark value is dark
    return ResponseCurve(x, lin)


def black_level(white: np.ndarray, black: np.ndarray, ambient: np.ndarray | None = None,
                min_signal: float = 0.05) -> tuple[float, np.ndarray]:
    """The projector's black level b: how much light it leaks when showing black.

    The median over well-lit, unclipped pixels of (black - ambient) / (white - ambient).

    Parameters
    ----------
    white, black : ndarray, shape (H, W, C)
        Frames under the projector's full white and full black.
    ambient : ndarray, shape (H, W, C), optional
        The projector-off frame (default: none).
    min_signal : float
        Pixels whose white - ambient is not above this, or whose white is clipped, are not used.

    Returns
    -------
    b : float
    per_channel : ndarray, shape (C,)
        NaN for a channel without a usable pixel.

    Raises
    ------
    InputError
        When fewer than 10 pixels are usable.
    """
    w = np.asarray(white, np.float32)
    b = np.asarray(black, np.float32)
    a = np.zeros_like(w) if ambient is None else np.asarray(ambient, np.float32)
    sig = w - a
    good = (sig > min_signal) & (w < CLIP_LEVEL)
    if good.sum() < 10:
        raise InputError(f"black level: fewer than 10 pixels lit above {min_signal} of full scale in the white frame")
    ratio = np.where(good, (b - a) / np.where(good, sig, 1.0), np.nan)
    per = np.array([float(np.nanmedian(ratio[..., c])) if good[..., c].any() else float("nan")
                    for c in range(ratio.shape[-1])])
    return float(np.nanmedian(ratio)), per


def ambient_stats(ambient: np.ndarray, white: np.ndarray | None = None) -> dict[str, float]:
    """Level of the ambient (projector off) frame, and relative to a white frame when given."""
    a = np.asarray(ambient, np.float32)
    out = {"mean": float(a.mean()), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    if white is not None:
        w = np.asarray(white, np.float32)
        out["relative_to_white"] = float(a.mean() / max(float(w.mean()), 1e-12))
    return out


def patch_gains(frames: np.ndarray, box: tuple[int, int, int, int], dark: np.ndarray | None = None
                ) -> np.ndarray:
    """(N, C) mean value of a white reference patch (u0, v0, u1, v1) in each frame (light intensity x cos)."""
    s = subtract_dark(frame_stack(frames, "frames"), dark)
    u0, v0, u1, v1 = box
    if not (0 <= u0 < u1 <= s.shape[2] and 0 <= v0 < v1 <= s.shape[1]):
        raise InputError(f"white patch box {box} is outside the {s.shape[2]}x{s.shape[1]} frame")
    return s[:, v0:v1, u0:u1].mean(axis=(1, 2)).astype(np.float32)
