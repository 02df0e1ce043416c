"""Colour kernels shared by cbm, calib and rig: the one home of "luminance" in its three meanings.

- `luminance`: Rec. 709 luminance of linear RGB, or the one channel of a grey image; any other channel
  count is an error. What the fitters model (the CBM base, shadows, the global part).
- `luminance_or_mean`: the same for RGB and grey, and the channel mean for any other channel count (a
  model or metric that accepts any number of channels: the LRGB PTM, the gradient-energy metric).
- `grey`: the plain channel mean of an (H, W) or (H, W, C) image with non-finite values set to 0: an
  intensity for geometry (finding a calibration sphere's outline and highlight), not a photometric
  quantity.
"""

from __future__ import annotations

import numpy as np

__all__ = ["REC709", "grey", "luminance", "luminance_or_mean"]

# Rec. 709 (sRGB primaries, D65) luma weights: the luminance Y of linear RGB
REC709 = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
REC709.setflags(write=False)


def luminance(x: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of linear values.

    Parameters
    ----------
    x : ndarray, shape (..., C)
        Linear values, C = 3 (RGB) or C = 1 (grey: returned as is).

    Returns
    -------
    ndarray, shape (...), float32

    Raises
    ------
    ValueError
        When C is neither 1 nor 3.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.shape[-1] == 1:
        return x[..., 0]
    if x.shape[-1] != 3:
        raise ValueError(f"expected C = 1 or 3 channels, got shape {x.shape}")
    return np.einsum("...c,c->...", x, REC709).astype(np.float32)


def luminance_or_mean(x: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of linear RGB (C = 3), the channel mean for any other C (C = 1: the channel).

    Parameters
    ----------
    x : ndarray, shape (..., C)

    Returns
    -------
    ndarray, shape (...), float32
    """
    a = np.asarray(x, np.float32)
    if a.shape[-1] == 3:
        return a @ REC709
    return a.mean(axis=-1)


def grey(img: np.ndarray) -> np.ndarray:
    """The channel mean of an image, non-finite values set to 0.

    Parameters
    ----------
    img : ndarray, shape (H, W) or (H, W, C)

    Returns
    -------
    ndarray, shape (H, W), float32
    """
    a = np.asarray(img, np.float32)
    g = a if a.ndim == 2 else a.mean(axis=2)
    return np.where(np.isfinite(g), g, 0.0).astype(np.float32)
