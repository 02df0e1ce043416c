"""Compiled kernels (numba), each beside the pure-numpy code it replaces, which stays as the fallback.

Only where a profile showed numpy cannot get there (docs/decisions/speed.md, fifth round). The horizon march
of :func:`cbm.shadows.tan_horizon` is ~400 whole-image numpy passes per azimuth; at 1024^2 the arrays leave
the L2 cache, and a render of new lights from a model file spent 63% of its time there. Compiled, each row of
the result stays in L1 while every step is applied to it: 3.9x faster at 1024^2.

The residual's render layout (``gather_rows_t``) is a copy: bitwise the fallback's. The march's kernel does the
fallback's float32 operations in its order, without fast-math (so no fused multiply-adds),
and take the running maximum with ``np.maximum`` as the fallback does (a ``a if a > b else b`` select is a
branch that LLVM does not vectorize: 3x slower). The results are bitwise the same but for the sign of a zero
where a +0 and a -0 sample tie (numpy's own SIMD and scalar loops differ there), and the tests compare them.

numba is the optional extra ``fast`` (``pip install .[fast]``; the ``dev`` extra includes it). Without it,
or with ``CBM_NUMBA=0`` in the environment, the numpy code runs. numba is imported on first use, not with
``cbm``, and only for work that repays it: a command that marches no horizon, or only small ones (under
:data:`cbm.shadows.KERNEL_MIN_PIXELS`), does not pay for the import (0.5 s, 2 s the first time, when numba
compiles the kernel into its cache beside the source).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

_KERNELS: dict[str, Callable[..., Any]] | None = None


def kernels(load: bool = True) -> dict[str, Callable[..., Any]] | None:
    """The compiled kernels by name; None where numba is not installed or ``CBM_NUMBA=0``, and, with ``load``
    False, where they are not loaded yet (small work that would not repay numba's import, 0.5 s with the
    compiled code's cache)."""
    global _KERNELS
    if os.environ.get("CBM_NUMBA", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if _KERNELS is None and load:
        try:
            import numba
        except ImportError:
            _KERNELS = {}
        else:
            _KERNELS = _compile(numba)
    return _KERNELS or None


def _compile(numba: Any) -> dict[str, Callable[..., Any]]:
    njit = numba.njit(nogil=True, cache=True, fastmath=False, boundscheck=False)

    @njit  # type: ignore[untyped-decorator]
    def march(hp, h, row_idx, pad, near, ixs, iys, w0x, w1x, w0y, w1y, inv, best):  # type: ignore[no-untyped-def]
        # cbm.shadows._march_numpy one output row at a time: per step, the bilinear (near) or nearest (far)
        # sample of the padded field at the step's offset, minus the pixel's height, over the distance; the
        # row's running maximum stays in L1 across the steps. Column slices: indices from 0, no wraparound
        H, W = h.shape
        for i in range(H):
            base = pad + row_idx[i]
            b = best[i]
            hi = h[i]
            for k in range(near.shape[0]):
                c0 = pad + ixs[k]
                t_inv = inv[k]
                if near[k]:
                    a0 = hp[base + iys[k], c0:c0 + W]
                    a1 = hp[base + iys[k], c0 + 1:c0 + 1 + W]
                    b0 = hp[base + iys[k] + 1, c0:c0 + W]
                    b1 = hp[base + iys[k] + 1, c0 + 1:c0 + 1 + W]
                    ax, bx, ay, by = w0x[k], w1x[k], w0y[k], w1y[k]
                    for j in range(W):
                        s = ((a0[j] * ax + a1[j] * bx) * ay + (b0[j] * ax + b1[j] * bx) * by - hi[j]) * t_inv
                        b[j] = np.maximum(b[j], s)
                else:
                    r = hp[base + iys[k], c0:c0 + W]
                    for j in range(W):
                        s = (r[j] - hi[j]) * t_inv
                        b[j] = np.maximum(b[j], s)

    @njit  # type: ignore[untyped-decorator]
    def gather_rows_t(a, p0, idx, out):  # type: ignore[no-untyped-def]
        # cbm.models.cbm_residual._BandResidual's block: out[j, q * C + ch] = a[p0 + idx[q], j, ch], the rows
        # idx of a (P, N, C) gathered and transposed in one pass (numpy: a gather, then a transposing copy of
        # 12-byte pieces, 4-8x slower). Each source row is read once; the N output rows are written in step
        n, c = a.shape[1], a.shape[2]
        for q in range(idx.shape[0]):
            src = a[p0 + idx[q]]
            for j in range(n):
                for ch in range(c):
                    out[j, q * c + ch] = src[j, ch]

    @njit  # type: ignore[untyped-decorator]
    def light_pairs(rc, out):  # type: ignore[no-untyped-def]
        # cbm.models.cbm_residual.loo_kernel_ridge's light pairs: out[t, b] = sum_ch rc[ch, k, b] rc[ch, l, b]
        # for the pairs k <= l in order, the channels summed first to last (the numpy passes' order: bitwise
        # the same), each pair written once instead of once per channel and read back
        n_ch, n, nb = rc.shape
        t = 0
        for k in range(n):
            for l in range(k, n):
                o = out[t]
                a0, b0 = rc[0, k], rc[0, l]
                for q in range(nb):
                    o[q] = b0[q] * a0[q]
                for ch in range(1, n_ch):
                    a, b = rc[ch, k], rc[ch, l]
                    for q in range(nb):
                        o[q] += b[q] * a[q]
                t += 1

    return {"march": march, "gather_rows_t": gather_rows_t, "light_pairs": light_pairs}
