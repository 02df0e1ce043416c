"""The steps of cbm.separation.separate, each alone: screening the frames, the settle check, a given noise
level, the per-pixel components and reasons, and the whole capture's warnings."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import separation as sep
from cbm.errors import InputError


def checker(h: int = 16, w: int = 16, square: int = 4) -> np.ndarray:
    """Lit fractions (K, H, W) of 4 shifts of a checkerboard and their inverses (complementary pairs)."""
    y, x = np.mgrid[:h, :w]
    base = [((x + s) // square + y // square) % 2 for s in (0, 1, 2, 3)]
    pats = [b.astype(np.float32) for b in base] + [1.0 - b.astype(np.float32) for b in base]
    return np.stack(pats)


def frames(d: float = 0.4, g: float = 0.1, b: float = 0.0, h: int = 16, w: int = 16) -> tuple[np.ndarray, ...]:
    lit = checker(h, w)
    st = ((b + (1 - b) * lit) * d + (b + (1 - b) * 0.5) * g)[..., None] * np.ones(3, np.float32)
    white = np.full((h, w, 3), d + g, np.float32)
    black = np.full((h, w, 3), b * (d + g), np.float32)
    return st.astype(np.float32), lit, white, black


def test_screen_flags_nonfinite_subtracts_ambient_and_finds_saturation() -> None:
    st, _, white, black = frames()
    st = st + 0.05
    st[2, 3, 4, 1] = np.nan
    st[0, 5, 5] = 1.0  # saturated
    amb = np.full(white.shape, 0.05, np.float32)
    fr = sep.screen_frames(st, {"white": white + 0.05, "black": black + 0.05, "ambient": amb}, None)
    assert fr.reasons[3, 4] == sep.REASON_NONFINITE and fr.reasons.sum() == sep.REASON_NONFINITE
    assert np.isfinite(fr.stack).all()
    np.testing.assert_allclose(fr.white, white, atol=1e-6)
    np.testing.assert_allclose(fr.lmin[0, 0], 0.05, atol=1e-6)  # dark: half the global, ambient gone
    assert fr.sat_level == sep.DEFAULT_SATURATION and fr.sat_px[5, 5] and fr.sat_px.sum() == 1
    hdr = sep.screen_frames(st * 4, {"white": None, "black": None, "ambient": None}, None)
    assert hdr.sat is None and not np.isfinite(hdr.sat_level)


def test_settle_check_pairs_complementary_frames() -> None:
    st, _, white, black = frames()
    fr = sep.screen_frames(st, {"white": white, "black": black, "ambient": None}, None)
    sc = sep.settle_check(fr)
    assert sorted(tuple(sorted(p)) for p in sc.pairs) == [(0, 4), (1, 5), (2, 6), (3, 7)]
    assert not sc.nonlinear and not sc.unsettled
    # gamma-encoded frames do not add up to white + black
    enc = sep.screen_frames(st ** (1 / 2.2), {"white": white ** (1 / 2.2), "black": black, "ambient": None}, None)
    assert sep.settle_check(enc).nonlinear


def test_given_noise_shapes() -> None:
    np.testing.assert_allclose(sep.given_noise(0.01, (4, 5), 0.0), 1e-4)
    assert sep.given_noise(np.full((4, 5), 0.02), (4, 5), 1e-6).shape == (4, 5, 1)
    assert sep.given_noise(None, (4, 5), 0.0) is None
    with pytest.raises(InputError, match="noise_sigma"):
        sep.given_noise(np.zeros((3, 5)), (4, 5), 0.0)


def test_pixel_components_maxmin_flags_low_contrast_and_never_lit() -> None:
    st, lit, white, black = frames()
    st[:, :2] = 0.05  # no pattern in the first two rows (a cast shadow)
    fr = sep.screen_frames(st, {"white": white, "black": black, "ambient": None}, None)
    mm = sep._maxmin(fr.lmax, fr.lmin, 0.0)
    lit2 = lit.copy()
    lit2[:, -1, -1] = 0.3  # never fully lit
    d, g, reasons = sep.pixel_components(fr, "maxmin", None, lit2, mm, None, None, 0.002)
    np.testing.assert_allclose(d[4:, :-1], 0.4, atol=1e-6)
    np.testing.assert_allclose(g[4:, :-1], 0.1, atol=1e-6)
    assert (reasons[:2] & sep.REASON_LOW_CONTRAST).all() and not (reasons[4:8] & sep.REASON_LOW_CONTRAST).any()
    assert reasons[-1, -1] & sep.REASON_NEVER_LIT
    assert d.dtype == np.float32 and (d >= 0).all()


def test_capture_warnings_name_the_conditions() -> None:
    st, _, white, black = frames(b=0.2)
    q = np.round(st * 255) / 255
    fr = sep.screen_frames(q.astype(np.float32), {"white": white, "black": black, "ambient": None}, None)
    settle = sep.settle_check(fr)
    reasons = np.zeros(fr.reasons.shape, np.uint8)
    codes, texts, diag = sep.capture_warnings(fr, settle, "maxmin", None, None, None, 0.2, 0.2, 0.002, reasons)
    assert sep.WARN_NONLINEAR in codes and sep.WARN_BLACK_LEVEL in codes and len(texts) == len(codes)
    assert diag["complementary_pairs"] == 4.0
    reasons[:] = sep.REASON_LOW_CONTRAST
    codes, _, _ = sep.capture_warnings(fr, settle, "maxmin", None, None, None, 0.0, 0.0, 0.002, reasons)
    assert sep.WARN_LOW_CONTRAST in codes and sep.WARN_BLACK_LEVEL not in codes
