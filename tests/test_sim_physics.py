"""The simulator obeys the physics every accuracy claim is checked against."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.patterns import BLACK, OFF, WHITE, PatternConfig
from cbm.synth.capture import SimOptics, lit_fraction, radiance, simulate_frame, simulate_stack
from cbm.synth.scene import SCENES, Scene, light_dir, make_scene

NOISELESS = SimOptics(noise=False, bit_depth=16)


def flat_scene(n: int = 32, albedo: float = 0.5) -> Scene:
    z = np.zeros((n, n), np.float32)
    return Scene("flat", z, np.full((n, n, 3), albedo, np.float32), z.copy(), np.full((n, n), 0.3, np.float32))


def ridge_scene(n: int = 48, height: float = 8.0) -> Scene:
    """A wall of `height` px along the column x = n/2 + 4 (running top to bottom)."""
    h = np.zeros((n, n), np.float32)
    h[:, n // 2 + 4: n // 2 + 6] = height
    z = np.zeros((n, n), np.float32)
    return Scene("ridge", h, np.full((n, n, 3), 0.5, np.float32), z, np.full((n, n), 0.3, np.float32),
                 penumbra_deg=0.5)


@pytest.mark.parametrize("el", [10, 25, 45, 70, 90])
def test_flat_lambertian_follows_cosine_law(el: float) -> None:
    s = flat_scene()
    d = s.direct(light_dir(33, el))
    assert np.allclose(d, s.exposure * 0.5 * np.sin(np.radians(el)), rtol=1e-5)


def test_pixel_behind_ridge_is_dark_below_the_ridge_and_lit_above() -> None:
    s = ridge_scene()
    n, dist, hgt = 48, 6, 8.0  # pixel 6 px to the left of the wall (x = 22); light comes from +x (az 0)
    px = (n // 2, n // 2 + 4 - dist)
    crit = np.degrees(np.arctan(hgt / dist))  # 53.1 degrees
    assert s.visibility(light_dir(0, crit - 5))[px] == 0.0
    assert s.visibility(light_dir(0, crit + 5))[px] == 1.0
    # light from the other side: nothing in the way
    assert s.visibility(light_dir(180, crit - 20))[px] == 1.0
    # a soft penumbra around the critical elevation
    v = s.visibility(light_dir(0, crit))[px]
    assert 0.05 < v < 0.95


def test_direct_plus_global_is_the_full_on_image() -> None:
    s = make_scene("sponge", 32, seed=3)
    l = light_dir(120, 35)
    img, lit = radiance(s, l, WHITE, NOISELESS)
    assert np.all(lit == 1)
    assert np.allclose(img, s.direct(l) + s.global_(l), atol=1e-6)


def test_black_pattern_leaks_black_level_and_off_is_dark() -> None:
    s = make_scene("stone", 32, seed=1)
    l = light_dir(10, 50)
    b = 0.05
    opt = SimOptics(noise=False, black_level=b)
    black, _ = radiance(s, l, BLACK, opt)
    assert np.allclose(black, b * s.full(l), atol=1e-6)
    off, _ = radiance(s, l, OFF, opt)
    assert np.all(off == 0)


def test_global_sees_the_mean_of_a_fine_checker_and_direct_sees_the_pattern() -> None:
    s = make_scene("stone", 64, seed=2)
    l = light_dir(200, 60)
    b = 0.0
    opt = SimOptics(noise=False, black_level=b)
    p = PatternConfig(square=4).patterns()[0]
    lit = lit_fraction(s, l, p, opt)
    emitted = b + (1 - b) * lit
    assert abs(lit.mean() - 0.5) < 0.05
    g = s.global_(l, emitted)
    # wide kernels see about half the light: within a few percent of half the full-on global
    inner = (slice(16, -16), slice(16, -16))
    assert np.allclose(g[inner], 0.5 * s.global_(l)[inner], rtol=0.08)


@pytest.mark.parametrize("name", SCENES)
def test_global_is_smooth_in_light_direction_and_direct_is_not(name: str) -> None:
    s = make_scene(name, 48, seed=0)
    l1, l2 = light_dir(40, 30), light_dir(44, 32)
    rel = lambda a, b: float(np.linalg.norm(a - b) / (np.linalg.norm(a) + 1e-12))  # noqa: E731
    dg = rel(s.global_(l1), s.global_(l2))
    assert dg < 0.1
    if name in ("stone", "cloth", "sponge"):  # shadow edges move: direct changes more than global
        assert rel(s.direct(l1), s.direct(l2)) > dg


def test_global_chrominance_changes_with_light_direction() -> None:
    s = make_scene("cloth", 48, seed=0)
    g1, g2 = s.global_(light_dir(0, 20)), s.global_(light_dir(0, 80))
    c1 = g1[..., 0].sum() / g1.sum()
    c2 = g2[..., 0].sum() / g2.sum()
    assert abs(c1 - c2) > 1e-3


def test_frames_are_deterministic_and_order_independent() -> None:
    s = make_scene("glossy", 32, seed=4)
    pats = PatternConfig().patterns()
    l = light_dir(70, 40)
    a = [simulate_frame(s, l, p, SimOptics(), seed=9) for p in pats]
    b = [simulate_frame(make_scene("glossy", 32, seed=4), l, p, SimOptics(), seed=9) for p in reversed(pats)]
    for x, y in zip(a, reversed(b), strict=True):
        assert x.tobytes() == y.tobytes()
    c = simulate_frame(s, l, pats[0], SimOptics(), seed=10)
    assert c.tobytes() != a[0].tobytes()  # the seed matters


def test_camera_noise_saturation_and_bit_depth() -> None:
    s = flat_scene(64, albedo=0.5)
    l = light_dir(0, 90)
    opt = SimOptics(bit_depth=8, gain=1.0)
    f = simulate_frame(s, l, WHITE, opt, seed=0).astype(np.float64)
    levels = np.unique(f)
    assert np.allclose(levels % 257, 0)  # 8 bits stored at 16-bit full scale: multiples of 65535/255
    mean = 0.6 * 0.5 * (1 + 0.02 * 0)  # exposure * albedo
    assert abs(f.mean() / 65535 - mean) < 0.01
    hot = simulate_frame(s, l, WHITE, SimOptics(gain=5.0), seed=0)
    assert hot.max() == 65535 and np.mean(hot == 65535) > 0.99  # clipped at full scale
    st = simulate_stack(s, l, PatternConfig().patterns()[:2], seed=0)
    noise = np.std(st.white - s.full(l))
    expect = np.sqrt(0.3 / 20000 + (4 / 20000) ** 2)
    assert 0.7 * expect < noise < 1.3 * expect


def test_checker_is_stretched_along_azimuth_at_grazing_light() -> None:
    s = flat_scene(64)
    opt = SimOptics(noise=False, defocus_px=0.0)
    p = PatternConfig(square=8).patterns()[0]
    lit = lit_fraction(s, light_dir(0, 30), p, opt)  # light from +x: stretched along x by 1/sin(30) = 2
    row = lit[32] > 0.5
    runs = np.diff(np.flatnonzero(np.diff(row.astype(int)) != 0))
    assert np.median(runs) == pytest.approx(16, abs=1)
    col = lit[:, 32] > 0.5
    runs_y = np.diff(np.flatnonzero(np.diff(col.astype(int)) != 0))
    assert np.median(runs_y) == pytest.approx(8, abs=1)
