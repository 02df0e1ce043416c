"""Rendering a per-pixel linear basis model (PTM, HSH) as one matrix product.

A render of M lights is ``out[m, p, c] = sum_k b[m, k] coef[p, k, c]``. With the coefficients laid out as
(K, P*C) that is a single BLAS product ``b @ coef_t`` whose result is already the (M, H, W, C) image stack:
the coefficients are read once per call, the output written once. ``einsum`` on the stored (H, W, K, C)
layout transposed the coefficients again for every call, and ``Model.render`` calls once per chunk of lights.
"""

from __future__ import annotations

import numpy as np


def coef_t(coef: np.ndarray) -> np.ndarray:
    """(H, W, K, C) coefficients -> (K, H*W*C) float32, C-contiguous (the layout :func:`render_basis` uses)."""
    h, w, k, c = coef.shape
    return np.ascontiguousarray(np.asarray(coef, np.float32).transpose(2, 0, 1, 3).reshape(k, h * w * c))


def render_basis(b: np.ndarray, ct: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(M, K) basis values at M lights and :func:`coef_t` coefficients -> (M, H, W, C) float32.

    Parameters
    ----------
    b : (M, K) array
    ct : (K, H*W*C) float32 array
    shape : (H, W, K, C)
        The coefficients' stored shape.
    """
    h, w, _, c = shape
    return (np.asarray(b, np.float32) @ ct).reshape(len(b), h, w, c)
