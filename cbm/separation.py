"""Direct/global separation from shifted high-frequency checkerboards (Nayar et al., SIGGRAPH 2006).

A camera pixel lit by a checkerboard of lit fraction ``alpha`` (per pixel, per pattern) and projector black
level ``b`` records ``I = (b + (1 - b) alpha) Ld + (b + (1 - b) abar) Lg``, where ``abar`` is the pattern's
mean lit fraction (the global light integrates over many projector pixels). Two estimators:

``maxmin``
    the paper's: over the K shifts, ``Lmax = Ld + (1+b)/2 Lg`` and ``Lmin = b Ld + (1+b)/2 Lg``. Needs no
    knowledge of the pattern (any frame order), but uses 2 of the K samples and is biased by noise (max up,
    min down, growing with K) and by blur (a pixel that is never fully lit or dark).
``lstsq``
    when ``alpha`` is known (simulator, or projector-camera mapping), solve the 2-unknown linear model over
    all K frames per pixel (batched 2x2 normal equations, saturated samples dropped), weighted by a
    Poisson-Gaussian noise model learned from the residuals (`estimate_noise_model`). Unbiased, uses every
    frame, and models blur exactly through ``alpha``. ``abar`` is the checkerboard's 1/2.

Ambient light (a projector-off frame) is subtracted from every frame; the black level ``b`` is measured as
the median of ``(black - ambient) / (white - ambient)`` over well-exposed pixels, or given.

Per-pixel failures are a mask plus reason bits (`REASON_*`), never NaN: `direct` is clipped at 0 and every
output is finite for any input. Invalid pixels keep a best-effort finite value. Known failure conditions of
the whole capture are detected from the frames and reported as warnings (`WARN_*` codes in
``info["warning_codes"]``, sentences in `Separation.warnings`); see docs/decisions/separation.md for how
each is detected.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from cbm.errors import InputError

__all__ = [
    "REASONS", "WARNINGS", "Separation", "separate", "separate_many", "estimate_noise_sigma",
    "estimate_noise_model", "estimate_noise_from_pairs",
    "REASON_NONFINITE", "REASON_SATURATED", "REASON_NEVER_LIT", "REASON_NEVER_DARK", "REASON_LOW_CONTRAST",
    "REASON_ILL_CONDITIONED",
]

# ---- reason bits (Separation.reasons): why a pixel is invalid ----------------------------------------------
REASON_NONFINITE = 1  # NaN/inf (or |x| > MAX_ABS) in some input frame at this pixel (treated as 0)
REASON_SATURATED = 2  # saturated in some frame (maxmin); lstsq: so many frames that the rest cannot separate
REASON_NEVER_LIT = 4  # lit fraction known: the pixel is never (nearly) fully lit across the shifts
REASON_NEVER_DARK = 8  # lit fraction known: never (nearly) fully dark across the shifts
REASON_LOW_CONTRAST = 16  # the lit/dark contrast is within what noise alone produces (e.g. cast shadow)
REASON_ILL_CONDITIONED = 32  # lstsq: the usable frames' lit fractions do not tell direct from global apart
REASONS = {
    REASON_NONFINITE: "nonfinite", REASON_SATURATED: "saturated", REASON_NEVER_LIT: "never_lit",
    REASON_NEVER_DARK: "never_dark", REASON_LOW_CONTRAST: "low_contrast",
    REASON_ILL_CONDITIONED: "ill_conditioned",
}

# ---- warning codes (info["warning_codes"]) ----------------------------------------------------------------
WARN_SATURATION = "saturation"
WARN_NONLINEAR = "nonlinear"
WARN_BLUR = "blur"
WARN_COARSE_CHECKER = "coarse_checker"
WARN_UNSETTLED = "unsettled"
WARN_LOW_CONTRAST = "low_contrast"
WARN_BLACK_LEVEL = "black_level"
WARNINGS = (WARN_SATURATION, WARN_NONLINEAR, WARN_BLUR, WARN_COARSE_CHECKER, WARN_UNSETTLED,
            WARN_LOW_CONTRAST, WARN_BLACK_LEVEL)

METHODS = ("auto", "maxmin", "lstsq")
DEFAULT_SATURATION = 0.998  # of full scale, for inputs that clip at 1.0
# thresholds of the detectors, calibrated on the simulator (bench/separation.py) -- see the decision note
BLUR_RATIO_LIMIT = 0.11  # estimated sigma / square; the estimate reads 0.107-0.125 at a true s/8
COARSE_CORR_LIMIT = 0.2  # lag-1 correlation of least-squares residuals (white noise: ~0)
COARSE_AMP_LIMIT = 0.01  # ... and their structured part's rms relative to the direct level (clean sim: <= 0.005)
SETTLE_CORR_LIMIT = 0.3  # lag-1 correlation of complementary-pair-sum differences (white noise: ~0)
NONLINEAR_LIMIT = 0.03  # |mean(checker) / mean(white, black) - 1| that a linear camera cannot produce
MIN_ALPHA_LIT = {"maxmin": 0.9, "lstsq": 0.6}  # max_k alpha below this: never lit
MAX_ABS = 1e4  # a sample beyond this many times full scale is corrupt
PATTERN_MEAN = 0.5  # mean lit fraction of a checkerboard: what the (wide) global transport sees
MIN_LIT_SPREAD = 0.2  # lstsq: the usable samples' lit fractions must span at least this much
MIN_REL_DET = 1e-2  # lstsq: det / (S_cc S_mm) of the usable samples (sharp: ~0.5, blur s/2: ~0.04)
TILE_PIXELS = 1 << 15  # lstsq works on row tiles of about this many pixels to bound memory
WORKERS = min(4, os.cpu_count() or 1)  # threads over the tiles


@dataclass(frozen=True)
class Separation:
    """Result of `separate`.

    Attributes
    ----------
    direct : (H, W, C) float32, >= 0, finite
    global_ : (H, W, C) float32, finite (noise may make it slightly negative where the global light is ~0)
    valid : (H, W) bool, True where the pixel was separated reliably
    reasons : (H, W) uint8, OR of the `REASON_*` bits of an invalid pixel (0 where valid)
    warnings : human-readable sentences about the whole capture
    info : ``method`` (used), ``method_fallback`` (why auto left lstsq, or None), ``K``, ``black_level``,
        ``black_level_source``, ``saturation``, ``ambient_subtracted``, ``noise_sigma`` (+ ``_source``),
        ``noise_model`` (``var0``, ``gain``; lit fractions known), ``mask_fraction``, ``saturated_fraction``,
        ``reason_counts`` (pixels per reason), ``warning_codes`` and ``diagnostics`` (the detector values)
    """

    direct: np.ndarray
    global_: np.ndarray
    valid: np.ndarray
    reasons: np.ndarray
    warnings: tuple[str, ...]
    info: dict[str, Any] = field(default_factory=dict)


# ---- input checking ---------------------------------------------------------------------------------------
def _as_stack(stack: Any) -> np.ndarray:
    a = np.asarray(stack)
    if a.ndim == 3:  # (K, H, W): single channel
        a = a[..., None]
    if a.ndim != 4:
        raise InputError(f"stack must be (K, H, W, C) frames of one light position, got shape {a.shape}")
    if a.shape[0] < 2:
        raise InputError(f"separation needs at least 2 shifted-pattern frames (8 or more recommended), "
                         f"got a stack of {a.shape[0]}")
    if min(a.shape[1:3]) < 1 or a.shape[3] < 1:
        raise InputError(f"stack has an empty image axis: shape {a.shape}")
    if a.dtype.kind in "ui":
        raise InputError(f"stack dtype {a.dtype}: convert integer frames with cbm.io.images.to_float first")
    if a.dtype.kind not in "f":
        raise InputError(f"stack dtype {a.dtype} is not a float image type")
    return a.astype(np.float32, copy=False)


def _as_frame(x: Any, name: str, shape: tuple[int, int, int]) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x)
    if a.dtype.kind not in "f":
        raise InputError(f"{name}: expected a float image in full-scale-1 units, got dtype {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[:2] != shape[:2] or a.shape[2] not in (1, shape[2]):
        raise InputError(f"{name} frame has shape {a.shape}, expected {shape} like the stack")
    return np.broadcast_to(a.astype(np.float32, copy=False), shape)


def _as_lit(x: Any, shape: tuple[int, int, int]) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, np.float32)
    if a.ndim == 4 and a.shape[3] == 1:
        a = a[..., 0]
    if a.shape != shape:
        raise InputError(f"lit_fraction has shape {a.shape}, expected (K, H, W) = {shape}")
    lo, hi = float(a.min()), float(a.max())
    if np.isfinite(lo) and np.isfinite(hi) and lo >= 0.0 and hi <= 1.0:
        return a  # the usual case: no copy
    return np.clip(np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)


def _finite(a: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(a with non-finite or absurd values replaced by 0, (H, W) bool of pixels that had any) -- no copy if
    clean. |x| > MAX_ABS (in full-scale units) is corrupt data, not light, and would overflow float32 sums."""
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(a) <= MAX_ABS)
    if not bad.any():
        return a, None
    px = bad.any(axis=-1)
    while px.ndim > 2:
        px = px.any(axis=0)
    return np.where(bad, np.float32(0), a).astype(np.float32), px


# ---- statistics of noise-only samples (for the contrast test) ---------------------------------------------
@lru_cache(maxsize=64)
def _noise_order_stats(k: int) -> tuple[float, float]:
    """(99th percentile of the range of k iid N(0,1), std of the min of k//2 iid N(0,1))."""
    rng = np.random.default_rng(12345)
    z = rng.standard_normal((20000, k))
    rng_q99 = float(np.quantile(z.max(1) - z.min(1), 0.99))
    half = max(1, k // 2)
    sd_min = float(z[:, :half].min(1).std())
    return rng_q99, sd_min


def _sub(img: np.ndarray, target: int = 1 << 16) -> np.ndarray:
    """A regular subsample of an (H, W, ...) image of about `target` pixels (for robust statistics)."""
    step = max(1, int(np.ceil(np.sqrt(img.shape[0] * img.shape[1] / target))))
    return img[::step, ::step]


def _band(img: np.ndarray, target: int = 1 << 16) -> np.ndarray:
    """A band of whole rows of an (H, W, ...) image, about `target` pixels (neighbours kept)."""
    rows = max(3, target // max(img.shape[1], 1))
    r0 = max(0, (img.shape[0] - rows) // 2)
    return img[r0:r0 + rows]


def estimate_noise_sigma(image: np.ndarray) -> float:
    """Robust per-sample noise sigma of one (H, W[, C]) image (Immerkaer's Laplacian-difference operator,
    median absolute response, so edges and texture in a minority of pixels do not inflate it)."""
    a = np.asarray(image, np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[0] < 3 or a.shape[1] < 3:
        return 0.0
    resp = (a[:-2, :-2] - 2 * a[:-2, 1:-1] + a[:-2, 2:]
            - 2 * a[1:-1, :-2] + 4 * a[1:-1, 1:-1] - 2 * a[1:-1, 2:]
            + a[2:, :-2] - 2 * a[2:, 1:-1] + a[2:, 2:])
    # the operator has unit weights of squared sum 36; median |N(0, s^2)| = 0.6745 s
    return float(np.median(np.abs(resp)) / (6.0 * 0.6745))


def _design(lit: np.ndarray, b: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """c_k = b + (1-b) alpha_k (direct) and m_k = b + (1-b) abar (global) for lit (K, H, W). abar is the
    checkerboard's mean lit fraction, a property of the pattern, not of the pixels in view (so a crop or one
    pixel gives the same answer as the whole image)."""
    k = lit.shape[0]
    bb = np.asarray(b, np.float32)
    if bb.ndim == 3:
        bb = bb[None]
    abar = np.full((k, 1, 1, 1), PATTERN_MEAN, np.float32)
    return bb + (1.0 - bb) * lit[..., None], bb + (1.0 - bb) * abar


def estimate_noise_from_pairs(stack: np.ndarray, pairs: list[tuple[int, int]], ok_px: np.ndarray
                              ) -> tuple[float, float] | None:
    """Camera noise ``var(I) = var0 + gain * I`` without the pattern, from complementary frame pairs.

    Each pair sums to the same full-white image, so the difference of two pair sums is pure noise with
    variance ``4 var0 + gain * (sum of the 4 levels) ~ 4 var0 + 2 gain * S`` (S the mean pair sum): binned by
    S and fitted by a non-negative line. Blind to model misfit (unlike residuals), but needs a settled rig.
    """
    if len(pairs) < 2:
        return None
    step = _subsample(stack.shape, target=1 << 14)
    sl = (slice(None, None, step), slice(None, None, step))
    ok = ok_px[sl]
    sums = np.asarray([stack[i][sl] + stack[j][sl] for i, j in pairs])[:, ok]  # (P, n, C)
    if sums.shape[1] < 64:
        return None
    sbar = sums.mean(axis=0)
    d2 = [(sums[a] - sums[b]) ** 2 for a in range(len(pairs)) for b in range(a + 1, len(pairs))]
    var = np.concatenate([x.ravel() for x in d2])
    lev = np.tile(sbar.ravel(), len(d2))
    edges = np.quantile(lev, np.linspace(0, 1, 17))
    idx = np.clip(np.searchsorted(edges, lev, side="right") - 1, 0, 15)
    cnt = np.bincount(idx, minlength=16)
    keep = cnt > 8
    xs = np.bincount(idx, lev, minlength=16)[keep] / cnt[keep]
    ys = np.bincount(idx, var, minlength=16)[keep] / cnt[keep]
    if xs.size < 2:
        return None
    from scipy.optimize import nnls

    coef, _ = nnls(np.column_stack([np.full(xs.size, 4.0), 2.0 * xs]), ys)
    return float(coef[0]), float(coef[1])


def estimate_noise_model(stack: np.ndarray, lit: np.ndarray, direct: np.ndarray, global_: np.ndarray,
                         b: np.ndarray | float, sat: np.ndarray | None = None,
                         solvable: np.ndarray | None = None) -> tuple[float, float] | None:
    """Camera noise ``var(I) = var0 + gain * I`` from the residuals of a least-squares separation.

    The squared residuals of all samples, binned by the fitted level and corrected for the 2 fitted
    parameters (K / (K - 2)), are fitted by a non-negative line. None when there are too few samples.
    """
    k = stack.shape[0]
    if k < 4:
        return None
    step = _subsample(stack.shape, target=1 << 13)
    sl = (slice(None, None, step), slice(None, None, step))
    bb = np.asarray(b, np.float32)
    cm = _design(lit[:, sl[0], sl[1]], bb[sl] if bb.ndim == 3 else bb)
    fit = cm[0] * direct[sl][None] + cm[1] * global_[sl][None]
    r2 = (stack[:, sl[0], sl[1]] - fit) ** 2
    ok = np.isfinite(r2) & (fit > 0)
    if sat is not None:
        ok &= ~sat[:, sl[0], sl[1]]
    if solvable is not None:
        ok &= solvable[sl][None]
    lev, var = np.broadcast_to(fit, r2.shape)[ok], r2[ok] * (k / (k - 2.0))
    if lev.size < 256:
        return None
    edges = np.quantile(lev, np.linspace(0, 1, 17))
    idx = np.clip(np.searchsorted(edges, lev, side="right") - 1, 0, 15)
    cnt = np.bincount(idx, minlength=16)
    xs = np.bincount(idx, lev, minlength=16)[cnt > 8] / cnt[cnt > 8]
    ys = np.bincount(idx, var, minlength=16)[cnt > 8] / cnt[cnt > 8]
    if xs.size < 2:
        return None
    from scipy.optimize import nnls

    coef, _ = nnls(np.column_stack([np.ones(xs.size), xs]), ys)
    return float(coef[0]), float(coef[1])


# ---- black level ---------------------------------------------------------------------------------------------
def _black_level(black_level: Any, white: np.ndarray | None, black: np.ndarray | None, sat: float,
                 sigma_floor: float, shape: tuple[int, int, int]) -> tuple[np.ndarray | float, str]:
    if black_level is not None:
        b = np.asarray(black_level, np.float32)
        if b.ndim == 0:
            v = float(b)
            if not np.isfinite(v) or not 0.0 <= v < 1.0:
                raise InputError(f"black level {v} must be in [0, 1)")
            return v, "given"
        if b.ndim == 2:
            b = b[..., None]
        if b.shape[:2] != shape[:2] or b.shape[2] not in (1, shape[2]):
            raise InputError(f"black level array has shape {b.shape}, expected (H, W[, C]) = {shape}")
        b = np.clip(np.nan_to_num(b, nan=0.0), 0.0, 0.95)
        return b, "given"
    if white is None or black is None:
        return 0.0, "assumed 0 (no white/black frames)"
    white, black = _sub(white), _sub(black)
    ok = (white > max(20 * sigma_floor, 0.02)) & (white < sat) & np.isfinite(white) & np.isfinite(black)
    if ok.sum() < 16:
        return 0.0, "assumed 0 (white frame too dark or saturated to measure it)"
    ratio = black[ok] / white[ok]
    return float(np.clip(np.median(ratio), 0.0, 0.95)), "measured from white/black"


# ---- estimators -------------------------------------------------------------------------------------------
def _maxmin(lmax: np.ndarray, lmin: np.ndarray, b: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(b, np.float32)
    direct = (lmax - lmin) / (1.0 - b)
    global_ = 2.0 * (lmin - b * lmax) / (1.0 - b * b)
    return direct, global_


def _ksum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_k a_k b_k over the first axis; einsum when the shapes agree, else (broadcasting) multiply-sum,
    which numpy runs faster than einsum's broadcasting path."""
    if a.shape == b.shape:
        return np.einsum("k...,k...->...", a, b)
    return (a * b).sum(axis=0)


def _lstsq(st: np.ndarray, lit: np.ndarray, b: np.ndarray | float, sat: np.ndarray | None,
           noise_model: tuple[Any, float] | None = None,
           prior: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Per-pixel (weighted) least squares of I_k = c_k Ld + m_k Lg over the K frames.

    Saturated samples get weight 0. With ``noise_model = (var0, gain)`` each sample is weighted by
    1 / (var0 + gain * I), I being the level the ``prior`` (direct, global_) fit predicts, else the sample.
    Works on row tiles (batched 2x2 normal equations, threads over tiles) to bound memory; inside a tile the
    channel axis goes first, so numpy's inner loops run along image rows instead of over 3 channels.

    Returns a dict of (H, W, C) arrays: direct, global_, rel_det (conditioning, 0..1), n (usable
    samples), var_direct (variance of direct in the weights' units: sigma^2 = 1 when unweighted), and
    solvable (bool).
    """
    k, h, w, c = st.shape
    bb = np.asarray(b, np.float32)
    bcf = np.moveaxis(bb, -1, 0) if bb.ndim == 3 else bb  # (Cb, H, W) or scalar
    m_pat = np.float32(PATTERN_MEAN)
    out = {name: np.empty((h, w, c), np.float32) for name in ("direct", "global_", "rel_det", "n", "var_direct")}
    out["solvable"] = np.empty((h, w, c), bool)
    rows = max(1, TILE_PIXELS // max(w, 1))

    def cf(a: np.ndarray, r0: int, r1: int) -> np.ndarray:  # (..., H, W, C) rows -> contiguous (..., C, h, W)
        return np.ascontiguousarray(np.moveaxis(a[..., r0:r1, :, :], -1, -3))

    def solve(r0: int) -> None:
        r1 = min(h, r0 + rows)
        it = cf(st, r0, r1)  # (K, C, h, W)
        at = lit[:, None, r0:r1]  # (K, 1, h, W)
        b_t = bcf[:, r0:r1] if bb.ndim == 3 else bcf
        ct = b_t + (1.0 - b_t) * at  # (K, 1|Cb, h, W)
        mt = np.broadcast_to(b_t + (1.0 - b_t) * m_pat, ct.shape[1:])[None]  # (1, 1|Cb, h, W), same for all k
        sat_t = cf(sat, r0, r1) if sat is not None else None
        if sat_t is not None:  # the usable (unsaturated) samples must include a lit and a dark one
            spread = np.where(sat_t, -1.0, at).max(0) - np.where(sat_t, 2.0, at).min(0)
        else:
            spread = at.max(0) - at.min(0)
        if noise_model is None and sat_t is None:
            wt: np.ndarray | None = None
            n: Any = np.float32(k)
        else:
            if noise_model is not None:
                var0, gain = noise_model
                v0 = np.asarray(var0, np.float32)
                v0 = cf(v0, r0, r1) if v0.ndim == 3 else v0
                if prior is None:
                    level = it
                elif sat_t is None and v0.ndim == 0 and ct.shape[1] == 1:
                    # one weight per sample for all channels (from the channel-mean level): the weights set
                    # how lit and dark samples are balanced, which the channels share; 3x less work
                    pd = prior[0][r0:r1].mean(-1)[None, None]
                    pg = prior[1][r0:r1].mean(-1)[None, None]
                    level = ct * pd + mt * pg
                else:
                    level = ct * cf(prior[0], r0, r1)[None] + mt * cf(prior[1], r0, r1)[None]
                wt = 1.0 / np.maximum(v0 + np.float32(gain) * np.maximum(level, 0.0), np.float32(1e-12))
            else:
                wt = np.ones(it.shape, np.float32)
            if sat_t is not None:
                wt = wt * ~sat_t
                n = (~sat_t).sum(0, dtype=np.float32)
            else:
                n = np.float32(k)
        # sums over k; m_k is the same for every k, so its sums factor out of the weights' sums
        if wt is None:
            sw, swc = np.float32(k), ct.sum(0)
            scc, swi, swci = (ct * ct).sum(0), it.sum(0), (ct * it).sum(0)
        else:
            wc = wt * ct
            sw, swc, scc = wt.sum(0), wc.sum(0), (wc * ct).sum(0)
            swi, swci = (wt * it).sum(0), (wc * it).sum(0)
        m0 = mt[0]
        scm, smm = m0 * swc, m0 * m0 * sw
        sci, smi = swci, m0 * swi
        det = scc * smm - scm * scm
        norm = scc * smm
        rel = np.where(norm > 0, det / np.where(norm > 0, norm, 1.0), 0.0)
        good = (rel > MIN_REL_DET) & (spread >= MIN_LIT_SPREAD)
        safe = np.where(good, det, 1.0)
        ld = np.where(good, (smm * sci - scm * smi) / safe, 0.0)
        lg = (scc * smi - scm * sci) / safe
        # Ld >= 0 is physics: where the free fit goes below 0 (or cannot tell), fit the global term alone
        only_g = np.where(smm > 0, smi / np.where(smm > 0, smm, 1.0), 0.0)
        lg = np.where((ld < 0) | ~good, only_g, lg)
        shape = (c, r1 - r0, w)
        for name, val in (("direct", np.maximum(ld, 0.0)), ("global_", lg), ("rel_det", rel), ("solvable", good),
                          ("n", n), ("var_direct", np.where(good, smm / safe, np.inf))):
            out[name][r0:r1] = np.moveaxis(np.broadcast_to(val, shape), 0, -1)

    starts = list(range(0, h, rows))
    if len(starts) > 1 and WORKERS > 1:  # numpy releases the GIL in the tile's array work
        with ThreadPoolExecutor(max_workers=min(WORKERS, len(starts))) as pool:
            list(pool.map(solve, starts))
    else:
        for r0 in starts:
            solve(r0)
    return out


# ---- diagnostics ------------------------------------------------------------------------------------------
def _subsample(shape: tuple[int, ...], target: int = 1 << 17) -> int:
    h, w = shape[1], shape[2]
    return max(1, int(np.ceil(np.sqrt(h * w / target))))


def _level_histogram(st: np.ndarray, lmax: np.ndarray, lmin: np.ndarray, sigma: float
                     ) -> dict[str, float] | None:
    """Fraction of samples of high-contrast pixels that lie between their own dark and lit levels.

    t = (I - Lmin) / (Lmax - Lmin). A sharp pattern puts every sample at t ~ 0 or 1 except in a band along
    each square's edges whose width grows with the blur: ``mid`` = P(0.25 < t < 0.75) ~ 2.7 sigma / s for a
    Gaussian blur sigma and squares of s px (two edge orientations, each 1.35 sigma wide per s). Needs no
    pattern, and holds for rotated and stretched squares (s is then the short side).
    """
    step = _subsample(st.shape, target=1 << 15)
    s = st[:, ::step, ::step].mean(axis=-1)
    hi = lmax[::step, ::step].mean(axis=-1)
    lo = lmin[::step, ::step].mean(axis=-1)
    contrast = hi - lo
    sel = contrast > max(25.0 * sigma, 1e-6)  # noise then moves t by < 0.04 (1 sigma): mid stays honest
    if sel.sum() < 64:
        return None
    t = (s[:, sel] - lo[sel]) / contrast[sel]
    return {"mid": float(((t > 0.25) & (t < 0.75)).mean()), "pixels": int(sel.sum())}


def _lag1_corr(r: np.ndarray) -> float:
    """Lag-1 spatial autocorrelation (rows and columns pooled) of (..., H, W) residual images: ~0 for
    white noise, large when the residual has structure a pixel wide or wider (edges, smooth misfit)."""
    r = r - r.mean(axis=(-2, -1), keepdims=True)
    num = float((r[..., :, 1:] * r[..., :, :-1]).sum() + (r[..., 1:, :] * r[..., :-1, :]).sum())
    den = float(np.sqrt(((r[..., :, 1:] ** 2).sum() + (r[..., 1:, :] ** 2).sum())
                        * ((r[..., :, :-1] ** 2).sum() + (r[..., :-1, :] ** 2).sum())))
    return num / den if den > 0 else 0.0


def _complementary_pairs(st: np.ndarray, lmean: np.ndarray) -> list[tuple[int, int]]:
    """Pairs of frames whose patterns are each other's inverse, found from the frames alone: the mutual
    most anti-correlated frames after removing the mean (the standard shift set, dy and dy + s, has K/2)."""
    k = st.shape[0]
    step = _subsample(st.shape, target=1 << 14)
    d = (st[:, ::step, ::step] - lmean[None, ::step, ::step]).mean(axis=-1).reshape(k, -1).astype(np.float64)
    d -= d.mean(axis=1, keepdims=True)
    nrm = np.linalg.norm(d, axis=1)
    if np.any(nrm <= 0):
        return []
    corr = (d @ d.T) / np.outer(nrm, nrm)
    np.fill_diagonal(corr, np.inf)
    partner = np.argmin(corr, axis=1)
    pairs = []
    for j in range(k):
        p = int(partner[j])
        if j < p and int(partner[p]) == j and corr[j, p] < -0.6:
            pairs.append((j, p))
    return pairs


def _settle_check(st: np.ndarray, pairs: list[tuple[int, int]], white: np.ndarray | None,
                  black: np.ndarray | None, ok_px: np.ndarray, white_ok: np.ndarray | None = None
                  ) -> dict[str, float]:
    """Complementary patterns sum to full white whatever the blur or transport: I_j + I_j' = white + black
    for a static rig and a linear camera. Differences between those sums are pure noise (no spatial
    structure) unless the pattern or the scene moved between frames; a gamma-encoded input shifts
    the sums against white + black by a systematic amount."""
    out: dict[str, float] = {}
    step = _subsample(st.shape, target=1 << 16)
    sl = (slice(None, None, step), slice(None, None, step))
    okm = ok_px[sl]
    sums = [(st[i][sl] + st[j][sl]).mean(axis=-1) for i, j in pairs]
    if len(sums) >= 2:
        ssum = np.asarray(sums)
        mean_sum = ssum.mean(axis=0)
        diff = np.where(okm[None], ssum - mean_sum[None], 0.0)
        out["pair_sum_corr"] = _lag1_corr(diff)
    if white is not None and black is not None:
        ref = (white[sl] + black[sl]).mean(axis=-1)
        pred = np.asarray(sums).mean(axis=0) if sums else 2.0 * st[(slice(None), *sl)].mean(axis=(0, -1))
        good = okm & (ref > 0.02)
        if white_ok is not None:
            good &= white_ok[sl]
        if good.sum() >= 64:
            out["white_relative_bias"] = float(np.median(pred[good] / ref[good]) - 1.0)
            out["white_sum_corr"] = _lag1_corr(np.where(good, pred - ref, 0.0)[None])
    return out


def _model_residual_corr(st: np.ndarray, lit: np.ndarray, b: np.ndarray | float, direct: np.ndarray,
                         global_: np.ndarray, ok_px: np.ndarray) -> tuple[float, float]:
    """Spatial structure of the least-squares residuals (noise-only residuals are white): the lag-1
    correlation, and the structured part's rms (sqrt of the lag-1 covariance) relative to the mean direct."""
    # keep full resolution (lag 1 must mean 1 px) but use a band of rows when the image is large
    if min(st.shape[1:3]) < 4:
        return 0.0, 0.0
    rows = slice(0, min(st.shape[1], max(16, (1 << 15) // max(st.shape[2], 1))))
    bb = np.asarray(b, np.float32)
    ct, mt = _design(lit[:, rows], bb[rows] if bb.ndim == 3 else bb)
    res = (st[:, rows] - ct * direct[None, rows] - mt * global_[None, rows]).mean(axis=-1)
    ok = ok_px[None, rows]
    res = np.where(ok, res - res[np.broadcast_to(ok, res.shape)].mean() if ok.any() else res, 0.0)
    rho = _lag1_corr(res)
    cov1 = float((res[..., :, 1:] * res[..., :, :-1]).mean() + (res[..., 1:, :] * res[..., :-1, :]).mean()) / 2
    level = float(np.mean(direct[rows].mean(axis=-1)[ok[0]])) if ok.any() else 0.0
    return rho, (float(np.sqrt(max(cov1, 0.0))) / level if level > 0 else 0.0)


def _looks_8bit(st: np.ndarray) -> bool:
    step = _subsample(st.shape, target=4096)
    v = st[:, ::step, ::step].ravel()
    v = v[(v > 0) & (v < 1)]
    if v.size < 64:
        return False
    q = v * 255.0
    return bool(np.all(np.abs(q - np.round(q)) < 1e-3))


# ---- the steps of separate (arrays in, arrays out) -----------------------------------------------------
@dataclass(frozen=True)
class ScreenedFrames:
    """The frames of one light position as :func:`separate` reads them: non-finite samples zeroed (their
    pixels flagged in ``reasons``), the ambient frame subtracted from the frames, their max/min/mean and the
    white and black frames; the saturation level and where it is reached."""

    stack: np.ndarray  # (K, H, W, C)
    lmax: np.ndarray  # (H, W, C)
    lmin: np.ndarray
    lmean: np.ndarray
    white: np.ndarray | None
    black: np.ndarray | None
    ambient: np.ndarray | None
    reasons: np.ndarray  # (H, W) uint8: REASON_NONFINITE so far
    sat_level: float  # inf: none
    sat: np.ndarray | None  # (K, H, W, C) bool saturated samples, None when none can be
    sat_px: np.ndarray  # (H, W) bool
    white_sat: bool  # the white frame clips
    white_ok: np.ndarray | None  # (H, W) bool: the white frame is below saturation
    eight_bit: bool


def screen_frames(st: np.ndarray, frames: dict[str, np.ndarray | None], saturation: float | None) -> ScreenedFrames:
    """Non-finite samples, saturation and ambient light of the frames ``st`` (K, H, W, C) and the ``white``,
    ``black`` and ``ambient`` frames (:class:`ScreenedFrames`); ``saturation`` as in :func:`separate`."""
    k, h, w, c = st.shape
    reasons = np.zeros((h, w), np.uint8)
    # one pass each for max, min and mean; NaN/inf/absurd samples show in max/min, so clean input (the
    # usual case) costs no extra pass, and ambient is subtracted from the per-pixel results, not re-reduced
    lmax, lmin = st.max(axis=0), st.min(axis=0)
    with np.errstate(invalid="ignore"):
        clean = bool((np.abs(lmax) <= MAX_ABS).all() and (np.abs(lmin) <= MAX_ABS).all())
    if not clean:
        st, bad = _finite(st)
        if bad is not None:
            reasons[bad] |= REASON_NONFINITE
        lmax, lmin = st.max(axis=0), st.min(axis=0)
    frames = dict(frames)
    for name, fr in frames.items():
        if fr is not None:
            frames[name], badf = _finite(fr)
            if badf is not None:
                reasons[badf] |= REASON_NONFINITE
    wf, bf, af = frames["white"], frames["black"], frames["ambient"]

    vmax = float(lmax.max())
    if saturation is None:
        sat_level = DEFAULT_SATURATION if vmax <= 1.0 + 1e-6 else np.inf
    else:
        sat_level = float(saturation)
    sat = st >= sat_level if np.isfinite(sat_level) and vmax >= sat_level else None
    sat_px = sat.any(axis=(0, 3)) if sat is not None else np.zeros((h, w), bool)
    white_sat = wf is not None and np.isfinite(sat_level) and bool((wf >= sat_level).any())
    white_ok = np.asarray((wf < sat_level).all(axis=-1)) if wf is not None and np.isfinite(sat_level) else None
    eight_bit = _looks_8bit(st)

    lmean = st.mean(axis=0)
    if af is not None:
        st = st - af[None]
        lmax, lmin, lmean = lmax - af, lmin - af, lmean - af
        wf = wf - af if wf is not None else None
        bf = bf - af if bf is not None else None
    return ScreenedFrames(st, lmax, lmin, lmean, wf, bf, af, reasons, sat_level, sat, np.asarray(sat_px), white_sat,
                          white_ok, eight_bit)


@dataclass(frozen=True)
class SettleCheck:
    """Whether the frames add up as a linear, settled capture does (:func:`_settle_check`'s numbers in
    ``numbers``): ``pairs`` the complementary frame pairs, ``nonlinear``, ``moved`` (the structure of the
    pair-sum differences) and ``unsettled``."""

    pairs: list[tuple[int, int]]
    numbers: dict[str, float]
    nonlinear: bool
    moved: float
    unsettled: bool


def settle_check(fr: ScreenedFrames) -> SettleCheck:
    """The settle/linearity check: needs no estimate, and decides whether known lit fractions can be trusted."""
    usable = ~fr.sat_px & ((fr.reasons & REASON_NONFINITE) == 0)
    pairs = _complementary_pairs(fr.stack, fr.lmean) if fr.stack.shape[0] >= 4 else []
    sc: dict[str, float] = {"complementary_pairs": float(len(pairs))}
    sc.update(_settle_check(fr.stack, pairs, fr.white, fr.black, usable, fr.white_ok))
    nonlinear = abs(sc.get("white_relative_bias", 0.0)) > NONLINEAR_LIMIT
    moved = max(sc.get("pair_sum_corr", 0.0), sc.get("white_sum_corr", 0.0))
    return SettleCheck(pairs, sc, nonlinear, moved, moved > SETTLE_CORR_LIMIT and not nonlinear)


def given_noise(noise_sigma: Any, hw: tuple[int, int], quant_var: float) -> np.ndarray | None:
    """The per-sample noise variance from a given ``noise_sigma`` (float or (H, W[, C])) plus the
    quantization's, or None when none is given."""
    if noise_sigma is None:
        return None
    sig_arr = np.asarray(noise_sigma, np.float32)
    if sig_arr.ndim == 2:
        sig_arr = sig_arr[..., None]
    if sig_arr.ndim not in (0, 3) or (sig_arr.ndim == 3 and sig_arr.shape[:2] != hw):
        raise InputError(f"noise_sigma must be a float or (H, W[, C]) array, got shape {sig_arr.shape}")
    return np.square(np.nan_to_num(np.abs(sig_arr), nan=0.0, posinf=0.0)) + quant_var


def solve_components(fr: ScreenedFrames, lit: np.ndarray | None, b: np.ndarray | float, settle: SettleCheck,
                     given_var: np.ndarray | None, quant_var: float, prior: tuple[np.ndarray, np.ndarray],
                     sigma_src: str) -> tuple[tuple[Any, float] | None, dict[str, np.ndarray] | None, str]:
    """The noise model ``(var0, gain)`` (given, from complementary pair sums, or from the residuals of an
    unweighted subsample fit) and, with known lit fractions, the weighted least squares over the whole
    image, the max/min estimate ``prior`` giving the levels behind the weights. Returns the noise model
    (None: none found), the least-squares arrays (None without lit fractions) and where the noise came from."""
    st, sat = fr.stack, fr.sat
    noise_model: tuple[Any, float] | None = None
    if given_var is not None:
        noise_model = (given_var, 0.0)
    elif len(settle.pairs) >= 2 and not settle.unsettled:
        usable = ~fr.sat_px & ((fr.reasons & REASON_NONFINITE) == 0)
        nm = estimate_noise_from_pairs(st, settle.pairs, usable)
        if nm is not None:
            noise_model = (nm[0] + quant_var, nm[1])
            sigma_src = "estimated (complementary pair sums)"
    if lit is None:
        return noise_model, None, sigma_src
    if noise_model is None:
        step = _subsample(st.shape, target=1 << 13)
        sub = (slice(None), slice(None, None, step), slice(None, None, step))
        b_sub = np.asarray(b)[sub[1:]] if np.ndim(b) == 3 else b
        sat_sub = sat[sub] if sat is not None else None
        ols = _lstsq(st[sub], lit[sub], b_sub, sat_sub)
        nm = estimate_noise_model(st[sub], lit[sub], ols["direct"], ols["global_"], b_sub, sat_sub,
                                  ols["solvable"])
        if nm is not None:
            noise_model = (nm[0] + quant_var, nm[1])
            sigma_src = "estimated (least-squares residuals)"
    if noise_model is not None:
        return noise_model, _lstsq(st, lit, b, sat, noise_model, prior=prior), sigma_src
    return noise_model, _lstsq(st, lit, b, sat), sigma_src


def pixel_components(fr: ScreenedFrames, use: str, ls: dict[str, np.ndarray] | None, lit: np.ndarray | None,
                     mm: tuple[np.ndarray, np.ndarray], noise_model: tuple[Any, float] | None,
                     given_var: np.ndarray | None, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direct, global (finite, direct >= 0) and the reason bits (H, W) of every pixel, from the least
    squares (``use`` "lstsq"; unsolvable samples keep the max/min value ``mm``: flagged, best effort) or from
    max/min."""
    reasons = fr.reasons.copy()
    if use == "lstsq":
        assert ls is not None and lit is not None
        solv = ls["solvable"]
        direct = np.where(solv, ls["direct"], mm[0])
        global_ = np.where(solv, ls["global_"], mm[1])
        finite_v = np.isfinite(ls["var_direct"])
        var_d = np.where(finite_v, ls["var_direct"], 0.0)
        if noise_model is None:  # unweighted: var_direct is in units of the sample variance
            var_d = var_d * sigma**2
        se = np.sqrt(var_d)
        ill = (~solv).any(axis=-1) | (ls["n"] < 3).any(axis=-1)
        low = ((direct <= 2.33 * se) | ~finite_v).all(axis=-1)
        reasons[ill] |= REASON_ILL_CONDITIONED
        reasons[low & ~ill] |= REASON_LOW_CONTRAST
        reasons[fr.sat_px & ill] |= REASON_SATURATED  # saturated samples were dropped; fatal only here
    else:
        direct, global_ = mm
        if given_var is not None:
            var_hi = given_var
        elif noise_model is not None:
            var_hi = noise_model[0] + noise_model[1] * np.maximum(fr.lmax, 0.0)
        else:
            var_hi = np.asarray(sigma**2, np.float32)
        rng_q99, _ = _noise_order_stats(fr.stack.shape[0])
        low = ((fr.lmax - fr.lmin) <= rng_q99 * np.sqrt(var_hi)).all(axis=-1)
        reasons[low] |= REASON_LOW_CONTRAST
        reasons[fr.sat_px] |= REASON_SATURATED
    if lit is not None:
        lim = MIN_ALPHA_LIT[use]
        reasons[lit.max(axis=0) < lim] |= REASON_NEVER_LIT
        reasons[lit.min(axis=0) > 1.0 - lim] |= REASON_NEVER_DARK
    direct = np.nan_to_num(np.maximum(direct, 0.0), nan=0.0, posinf=0.0).astype(np.float32)
    global_ = np.nan_to_num(global_, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    return direct, global_, reasons


def capture_warnings(fr: ScreenedFrames, settle: SettleCheck, use: str, fallback: str | None,
                     ls: dict[str, np.ndarray] | None, lit: np.ndarray | None, b: np.ndarray | float,
                     b_scalar: float, sigma: float,
                     reasons: np.ndarray) -> tuple[list[str], list[str], dict[str, Any]]:
    """The whole capture's failure conditions: (warning codes, sentences, the numbers behind them)."""
    warnings: list[str] = []
    codes: list[str] = []

    def warn(code: str, text: str) -> None:
        codes.append(code)
        warnings.append(text)

    diag: dict[str, Any] = {}
    sc = settle.numbers
    sat_frac = float(fr.sat_px.mean())
    if sat_frac > 0 or fr.white_sat:
        warn(WARN_SATURATION, f"saturation: {sat_frac:.2%} of pixels reach {fr.sat_level:.3g} of full scale in "
             f"some frame{' (and the white frame clips)' if fr.white_sat else ''}; shorten the exposure"
             + ("" if use == "lstsq" else "; those pixels are masked"))
    if fr.eight_bit:
        warn(WARN_NONLINEAR, "non-linear input: the frames are 8-bit (on a 1/255 grid); if they are sRGB "
             "(JPEG, 8-bit PNG) linearize them first (cbm.io.images.srgb_to_linear), and prefer 16-bit raw")
    diag.update(sc)
    if settle.nonlinear and not fr.eight_bit:
        warn(WARN_NONLINEAR, f"non-linear input: complementary checker frames sum to "
             f"{sc['white_relative_bias']:+.1%} off white + black (0 for a linear camera): gamma-encoded "
             "frames, or the exposure / projector brightness changed between frames")
    if settle.unsettled:
        which = ("the checker frames disagree with each other" if sc.get("pair_sum_corr", 0.0) > SETTLE_CORR_LIMIT
                 else "the checker frames disagree with the white/black frames")
        warn(WARN_UNSETTLED, f"arm not settled: {which} (complementary patterns do not add up to the same "
             f"image; structure {settle.moved:.2f}, noise alone gives ~0); let the arm settle longer before "
             "imaging" + ("; used max/min instead of the lit fractions" if fallback else ""))
    hist = _level_histogram(fr.stack, fr.lmax, fr.lmin, sigma)
    if hist is not None:
        ratio = hist["mid"] / 2.7
        diag.update({"level_mid": hist["mid"], "blur_ratio": ratio})
        if ratio > BLUR_RATIO_LIMIT:
            warn(WARN_BLUR, f"blur too large for the checker: edges take {hist['mid']:.0%} of the samples, "
                 f"about sigma = {ratio:.2f} x the square (limit {BLUR_RATIO_LIMIT:.3f}); refocus the "
                 "projector or use larger squares" + ("" if use == "lstsq" else "; max/min loses direct light"))
    if ls is not None and lit is not None:
        usable = ~fr.sat_px & ((fr.reasons & REASON_NONFINITE) == 0)
        rho, amp = _model_residual_corr(fr.stack, lit, b, ls["direct"], ls["global_"], usable)
        diag["residual_corr"], diag["residual_structure"] = rho, amp
        if rho > COARSE_CORR_LIMIT and amp > COARSE_AMP_LIMIT and WARN_UNSETTLED not in codes:
            warn(WARN_COARSE_CHECKER, f"checker too coarse for the global transport: the frames deviate from "
                 f"the two-component model in a pattern-shaped way (structure {rho:.2f}); light scattered at "
                 "the scale of a square is counted as direct -- use smaller squares")
    low_frac = float(((reasons & REASON_LOW_CONTRAST) > 0).mean())
    if low_frac > 0.5:
        warn(WARN_LOW_CONTRAST, f"low contrast: {low_frac:.0%} of pixels show no pattern above the noise "
             "(projector off, out of view, or exposure far too short?)")
    if b_scalar > 0.1 and not settle.nonlinear:
        warn(WARN_BLACK_LEVEL, f"projector black level {b_scalar:.3f} is high (> 0.1): separation noise is "
             "amplified by 1 / (1 - b)")
    return codes, warnings, diag


# ---- main entry ------------------------------------------------------------------------------------------

def separate(stack: Any, *, white: Any = None, black: Any = None, ambient: Any = None,
             black_level: Any = None, lit_fraction: Any = None, method: str = "auto",
             saturation: float | None = None, noise_sigma: Any = None) -> Separation:
    """Separate the frames of one light position into direct and global components.

    Parameters
    ----------
    stack : (K, H, W, C) float, full scale 1.0
        The K >= 2 shifted-checkerboard frames of ONE light position, any order.
    white, black, ambient : (H, W, C) float, optional
        Full-white, full-black (projector on, showing black) and projector-off frames. Ambient is subtracted
        from everything; white/black give the black level and a consistency check.
    black_level : float or (H, W[, C]) array, optional
        Projector black level b; overrides the one measured from white/black (0 when neither is given).
    lit_fraction : (K, H, W) float, optional
        Known lit fraction of each pattern at each camera pixel; enables ``lstsq`` and the model checks.
    method : "auto" | "maxmin" | "lstsq"
        "auto" is lstsq when lit_fraction is given, else maxmin.
    saturation : float, optional
        Sample level counted as saturated; default 0.998 for inputs that stay <= 1, none for HDR input.
    noise_sigma : float or (H, W[, C]) array, optional
        Per-sample noise sigma; estimated from the data (a Poisson-Gaussian model) when not given.

    Returns
    -------
    Separation

    Raises
    ------
    InputError
        on shapes that do not fit, a single-frame stack, an unknown method, lstsq without lit_fraction.
    """
    st = _as_stack(stack)
    k, h, w, c = st.shape
    if method not in METHODS:
        raise InputError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    lit = _as_lit(lit_fraction, (k, h, w))
    if method == "lstsq" and lit is None:
        raise InputError("method 'lstsq' needs lit_fraction, the (K, H, W) lit fraction of each pattern")
    use = "lstsq" if (method == "lstsq" or (method == "auto" and lit is not None)) else "maxmin"
    shape3 = (h, w, c)
    fr = screen_frames(st, {n: _as_frame(x, n, shape3) for n, x in (("white", white), ("black", black),
                                                                      ("ambient", ambient))}, saturation)
    quant_var = (1.0 / 255.0) ** 2 / 12.0 if fr.eight_bit else 0.0
    settle = settle_check(fr)
    fallback = None
    if use == "lstsq" and method == "auto" and settle.unsettled:
        # lstsq trusts the lit fractions; frames that moved against them are better served by max/min
        use, fallback = "maxmin", "lstsq -> maxmin: the frames moved against the given lit fractions"

    given_var = given_noise(noise_sigma, (h, w), quant_var)
    if given_var is not None:
        sigma = float(np.sqrt(np.median(given_var)))
        sigma_src = "given"
    else:
        # the min image is the smoothest one; its noise is that of a min of K/2 samples
        sd_min = _noise_order_stats(k)[1]
        sigma = float(np.sqrt((estimate_noise_sigma(_band(fr.lmin)) / max(sd_min, 1e-3)) ** 2 + quant_var))
        sigma_src = "estimated (min image)"

    b, b_src = _black_level(black_level, fr.white, fr.black, fr.sat_level, sigma, shape3)
    b_scalar = float(np.median(b)) if np.ndim(b) else float(b)
    info: dict[str, Any] = {"method": use, "method_fallback": fallback, "K": k, "black_level": b_scalar,
                            "black_level_source": b_src,
                            "saturation": float(fr.sat_level) if np.isfinite(fr.sat_level) else None,
                            "ambient_subtracted": fr.ambient is not None}
    mm = _maxmin(fr.lmax, fr.lmin, b)
    noise_model, ls, sigma_src = solve_components(fr, lit, b, settle, given_var, quant_var, mm, sigma_src)
    if noise_model is not None and given_var is None:
        sigma = float(np.sqrt(noise_model[0] + noise_model[1] * float(np.median(_sub(fr.lmean)))))
    info["noise_model"] = None if noise_model is None else {
        "var0": float(np.median(noise_model[0])), "gain": float(noise_model[1])}
    direct, global_, reasons = pixel_components(fr, use, ls, lit, mm, noise_model, given_var, sigma)
    valid = reasons == 0
    codes, warnings, diag = capture_warnings(fr, settle, use, fallback, ls, lit, b, b_scalar, sigma, reasons)
    info.update({"noise_sigma": float(sigma), "noise_sigma_source": sigma_src,
                 "mask_fraction": float(1.0 - valid.mean()), "saturated_fraction": float(fr.sat_px.mean()),
                 "reason_counts": {name: int(((reasons & bit) > 0).sum()) for bit, name in REASONS.items()},
                 "diagnostics": diag, "warning_codes": tuple(codes)})
    return Separation(direct=direct, global_=global_, valid=valid, reasons=reasons,
                      warnings=tuple(warnings), info=info)


def separate_many(stacks: Any, **kwargs: Any) -> list[Separation]:
    """`separate` for each stack of an iterable (per-position keyword arrays may be given as sequences via
    the same names with a trailing ``s``: ``whites``, ``blacks``, ``ambients``, ``lit_fractions``)."""
    per = {name: kwargs.pop(name + "s", None) for name in ("white", "black", "ambient", "lit_fraction")}
    out = []
    for i, st in enumerate(stacks):
        extra = {n: v[i] for n, v in per.items() if v is not None}
        out.append(separate(st, **kwargs, **extra))
    return out
