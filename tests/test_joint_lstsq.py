"""cbm.direct_base.joint_lstsq: per-pixel weighted least squares with a per-pixel design, against each pixel
solved on its own (the batched normal equations, blocks, non-finite inputs and negative weights)."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import direct_base
from cbm.direct_base import joint_lstsq


def _one_pixel(x: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: np.ndarray) -> np.ndarray:
    x, y = np.nan_to_num(x.astype(np.float64)), np.nan_to_num(y.astype(np.float64))
    w = np.clip(np.nan_to_num(w.astype(np.float64)), 0.0, None)
    a = (x * w[:, None]).T @ x
    f = x.shape[1]
    a += (np.trace(a) / f + 1e-12) * np.diag(ridge) + 1e-12 * np.eye(f)
    return np.linalg.solve(a, (x * w[:, None]).T @ y)


@pytest.mark.parametrize("block", [7, 8192])
def test_each_pixel_is_its_own_weighted_ridge_solve(block: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(direct_base, "JOINT_BLOCK", block)
    rng = np.random.default_rng(2)
    n, p, f = 24, 40, 4
    x = rng.normal(size=(n, p, f)).astype(np.float32)
    y = (np.einsum("npf,pf->np", x, rng.normal(size=(p, f))) + 0.05 * rng.normal(size=(n, p))).astype(np.float32)
    w = rng.uniform(-0.2, 1.0, (n, p)).astype(np.float32)  # negative weights count as 0
    x[3, 5, 1], y[4, 6], w[5, 7] = np.nan, np.nan, np.nan  # 0, as np.nan_to_num replaces them
    ridge = np.array([1e-6, 0.1, 0.1, 0.1])
    got = joint_lstsq(x, y, w, ridge)
    assert got.shape == (p, f) and got.dtype == np.float32
    want = np.stack([_one_pixel(x[:, i], y[:, i], w[:, i], ridge) for i in range(p)])
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)
