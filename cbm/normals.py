"""Photometric stereo: per-pixel surface normals from images under known distant lights.

Lambertian model per pixel: ``I_k = rho * max(n . l_k, 0)``, solved for ``b = rho n`` by least squares over
the samples that obey it. Two kinds of samples do not, and bias classic photometric stereo (Woodham 1980):

- shadowed samples (attached: ``n . l <= 0``; cast: the light is blocked, the pixel is much darker than
  predicted) -- and, in full images, the global component (interreflection, subsurface) that lifts them;
- highlights (specular lobes: much brighter than predicted).

``robust=True`` (default) fits by iteratively reweighted least squares: start without the darkest and the
brightest samples of each pixel, then repeatedly refit, dropping samples predicted to be in attached shadow,
samples darker than ``shadow_ratio`` x the prediction (cast shadow) and samples brighter than the prediction by
more than ``highlight_k`` robust standard deviations (highlights), with Tukey biweights on the rest. Feed it the
*direct* component when there is one: the global component is not Lambertian in the light direction.

Axis convention (the RTI / .lp one, `docs/CONVENTIONS.md`): ``n = (x, y, z)`` with x to the image's right,
**y up in the image** (rows grow downward) and z toward the camera; unit length, ``z > 0`` for valid pixels.

Per-pixel failures are a mask plus a reason code (`REASONS`), never NaN: invalid normals are (0, 0, 0).
numpy only; all pixels of a tile are solved at once with batched 3x3 normal equations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REASONS = {
    0: "ok",
    1: "too_few_samples",  # fewer than min_samples usable lights
    2: "degenerate_lights",  # the usable lights are (nearly) coplanar
    3: "dark",  # no signal: albedo ~ 0
    4: "faces_away",  # solution points away from the camera
}


@dataclass(frozen=True)
class NormalMap:
    """Result of `photometric_stereo`.

    normals : (H, W, 3) float32 unit normals (x right, y up, z to camera); (0, 0, 0) where invalid.
    albedo : (H, W, C) float32 Lambertian albedo times light intensity per channel; 0 where invalid.
    valid : (H, W) bool.
    reason : (H, W) uint8 code of `REASONS`.
    n_used : (H, W) int16 number of samples the final fit used.
    """

    normals: np.ndarray
    albedo: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    n_used: np.ndarray


def angular_error_deg(normals: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees between two normal maps (H, W, 3) (not necessarily unit)."""
    a = np.asarray(normals, np.float64)
    b = np.asarray(truth, np.float64)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    cos = np.sum(a * b, axis=-1) / np.maximum(na * nb, 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _solve(w: np.ndarray, lum: np.ndarray, l: np.ndarray, ridge: float) -> np.ndarray:
    """Weighted LS for b per pixel: w, lum (N, P), l (N, 3) -> b (P, 3)."""
    ll = (l[:, :, None] * l[:, None, :]).reshape(len(l), 9)
    a = (w.T @ ll).reshape(-1, 3, 3)
    rhs = (w * lum).T @ l
    sw = np.maximum(w.sum(axis=0), 1e-12)
    a = a + ridge * np.eye(3)[None] * sw[:, None, None]
    return np.linalg.solve(a, rhs[..., None])[..., 0]


def _min_eig(w: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of the mean ``l l^T`` over the samples with w > 0: (P,)."""
    used = (w > 0).astype(np.float64)
    ll = (l[:, :, None] * l[:, None, :]).reshape(len(l), 9)
    a = (used.T @ ll).reshape(-1, 3, 3) / np.maximum(used.sum(axis=0), 1.0)[:, None, None]
    return np.linalg.eigvalsh(a)[:, 0]


def _masked_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over axis 0 of x where mask, (N, P) -> (P,); 0 where nothing is masked in."""
    cnt = mask.sum(axis=0)
    srt = np.sort(np.where(mask, x, np.inf), axis=0)
    lo = np.clip((cnt - 1) // 2, 0, len(x) - 1)
    hi = np.clip(cnt // 2, 0, len(x) - 1)
    m = 0.5 * (np.take_along_axis(srt, lo[None], 0)[0] + np.take_along_axis(srt, hi[None], 0)[0])
    return np.where(cnt > 0, m, 0.0)


def photometric_stereo(images: np.ndarray, light_dirs: np.ndarray, valid: np.ndarray | None = None, *,
                       robust: bool = True, iterations: int = 8, shadow_ratio: float = 0.5,
                       attached_cos: float = 0.05, highlight_k: float = 3.0, min_samples: int = 4,
                       min_eig: float = 1e-3, tile_pixels: int = 1 << 15) -> NormalMap:
    """Normals and albedo from a stack.

    Parameters
    ----------
    images : (N, H, W, C) float, linear radiometric values (the direct component when separated).
    light_dirs : (N, 3) unit vectors from the surface to the light.
    valid : (N, H, W) bool, False = sample unusable (saturated, masked); None = all usable.
    robust : False = classic least squares over every valid, non-black sample.
    iterations, shadow_ratio, attached_cos, highlight_k : see the module docstring.
    min_samples : fewest samples a pixel's fit may use (>= 3).
    min_eig : smallest eigenvalue of the mean ``l l^T`` of the used lights below which they are coplanar.
    tile_pixels : pixels solved at once (bounds memory to a few N x tile arrays).
    """
    img = np.asarray(images, np.float32)
    if img.ndim != 4:
        raise ValueError(f"images: expected (N, H, W, C), got {img.shape}")
    n, h, w_, c = img.shape
    l = np.asarray(light_dirs, np.float64)
    if l.shape != (n, 3):
        raise ValueError(f"light_dirs {l.shape} must be ({n}, 3) for {n} images")
    l = l / np.maximum(np.linalg.norm(l, axis=1, keepdims=True), 1e-300)
    if valid is not None and np.asarray(valid).shape != (n, h, w_):
        raise ValueError(f"valid {np.asarray(valid).shape} must be {(n, h, w_)}")
    min_samples = max(3, int(min_samples))
    p_all = h * w_
    flat = np.nan_to_num(img.reshape(n, p_all, c), nan=0.0, posinf=0.0, neginf=0.0)
    vflat = None if valid is None else np.asarray(valid, bool).reshape(n, p_all)
    normals = np.zeros((p_all, 3), np.float32)
    albedo = np.zeros((p_all, c), np.float32)
    reason = np.zeros(p_all, np.uint8)
    used = np.zeros(p_all, np.int16)
    for s in range(0, p_all, tile_pixels):
        e = min(p_all, s + tile_pixels)
        obs = flat[:, s:e].astype(np.float64)  # (N, P, C)
        ok = np.asarray(np.isfinite(obs).all(axis=2))
        if vflat is not None:
            ok = ok & vflat[:, s:e]
        res = _fit_tile(obs, l, ok, robust, iterations, shadow_ratio, attached_cos, highlight_k,
                        min_samples, min_eig)
        normals[s:e], albedo[s:e], reason[s:e], used[s:e] = res
    return NormalMap(normals.reshape(h, w_, 3), albedo.reshape(h, w_, c), (reason == 0).reshape(h, w_),
                     reason.reshape(h, w_), used.reshape(h, w_))


def _fit_tile(obs: np.ndarray, l: np.ndarray, ok: np.ndarray, robust: bool, iterations: int,
              shadow_ratio: float, attached_cos: float, highlight_k: float, min_samples: int,
              min_eig: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n, p, c = obs.shape
    lum = obs.mean(axis=2)  # (N, P)
    peak = np.max(np.where(ok, lum, 0.0), axis=0)  # (P,)
    floor = 1e-6 + 1e-3 * peak  # "black": no information about the normal in either fit
    w = (ok & (lum > floor[None])).astype(np.float64)
    if robust:
        # start: drop each pixel's brightest 10 % (highlights) and anything under a fifth of its median
        big = np.where(w > 0, lum, -np.inf)
        k_hi = np.maximum(1, np.ceil(0.1 * w.sum(axis=0))).astype(int)
        order = np.sort(big, axis=0)[::-1]  # descending
        thr_hi = np.take_along_axis(order, np.minimum(k_hi, n - 1)[None], axis=0)[0]
        med = _masked_median(lum, w > 0)
        w0 = w * (lum <= thr_hi[None]) * (lum >= 0.2 * med[None])
        w = np.where((w0.sum(axis=0) >= min_samples)[None], w0, w)
    b = _solve(w, lum, l, 1e-9)
    if robust:
        for _ in range(max(0, iterations)):
            rho = np.linalg.norm(b, axis=1)
            pred = l @ b.T  # (N, P)
            r = lum - pred
            cur = w > 0
            sigma = 1.4826 * _masked_median(np.abs(r), cur) + 1e-3 * np.maximum(peak, 1e-12)
            keep = (ok & (lum > floor[None])
                    & (pred > attached_cos * rho[None])  # attached shadow / grazing
                    & (lum > shadow_ratio * pred)  # cast shadow: much darker than predicted
                    & (r < highlight_k * sigma[None]))  # highlight: much brighter than predicted
            u = r / (4.685 * sigma[None])
            tukey = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
            w_new = keep * np.maximum(tukey, 1e-3)
            enough = w_new.astype(bool).sum(axis=0) >= min_samples
            w_next = np.where(enough[None], w_new, w)
            if np.array_equal(w_next > 0, w > 0) and np.allclose(w_next, w, atol=1e-3):
                w = w_next
                break
            w = w_next
            b = _solve(w, lum, l, 1e-9)
    ev = _min_eig(w, l)
    rho = np.linalg.norm(b, axis=1)
    nrm = b / np.maximum(rho, 1e-300)[:, None]
    count = (w > 0).sum(axis=0)
    reason = np.zeros(p, np.uint8)
    reason[nrm[:, 2] <= 0] = 4
    reason[rho <= 1e-6 + 1e-4 * np.maximum(peak, 0)] = 3
    reason[ev < min_eig] = 2
    reason[count < min_samples] = 1
    bad = reason != 0
    nrm[bad] = 0.0
    shade = np.clip(l @ nrm.T, 0.0, None)  # (N, P)
    ws = w * shade
    den = np.maximum((ws * shade).sum(axis=0), 1e-12)
    alb = np.einsum("np,npc->pc", ws, obs) / den[:, None]
    alb[bad] = 0.0
    return (nrm.astype(np.float32), alb.astype(np.float32), reason,
            np.minimum(count, np.iinfo(np.int16).max).astype(np.int16))


def encode_normal_png(nm: NormalMap) -> np.ndarray:
    """(H, W, 4) uint16 normal map image: RGB = (n + 1) / 2 (x right, y up, z to camera), A = valid."""
    rgb = np.where(nm.valid[..., None], (nm.normals.astype(np.float64) + 1.0) * 0.5, 0.0)
    out = np.empty(nm.normals.shape[:2] + (4,), np.uint16)
    out[..., :3] = np.clip(np.rint(rgb * 65535.0), 0, 65535).astype(np.uint16)
    out[..., 3] = np.where(nm.valid, 65535, 0).astype(np.uint16)
    return out


def encode_normal_exr(nm: NormalMap) -> np.ndarray:
    """(H, W, 4) float32: RGB = n components as they are, A = 1 valid / 0 invalid."""
    out = np.zeros(nm.normals.shape[:2] + (4,), np.float32)
    out[..., :3] = nm.normals
    out[..., 3] = nm.valid.astype(np.float32)
    return out
