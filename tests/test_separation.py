"""cbm.separation against ground truth: synthetic two-component stacks (exact model) and the scene simulator
(rig.sim: blur, global transport, Poisson noise, quantization), plus the warnings and degenerate inputs."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import separation as sep
from cbm.errors import InputError
from cbm.io.images import linear_to_srgb
from cbm.patterns import PatternConfig


def rel(est: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(est - true) / np.linalg.norm(true))


def checker_lit(shape: tuple[int, int], square: int = 8, step: int = 4) -> np.ndarray:
    """(K, H, W) sharp lit fractions of the standard shift set on a pixel grid."""
    h, w = shape
    pats = PatternConfig(square=square, step=step).patterns()
    return np.asarray([p.image(w, h) > 127 for p in pats], np.float32)


def synth(shape: tuple[int, int] = (48, 40), b: float = 0.03, noise: float = 0.0, seed: int = 0,
          lit: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Frames of the exact model I_k = (b + (1-b) a_k) Ld + (b + (1-b)/2) Lg + noise."""
    rng = np.random.default_rng(seed)
    h, w = shape
    ld = (0.2 + 0.5 * rng.random((h, w, 3))).astype(np.float32)
    lg = (0.05 + 0.2 * rng.random((1, 1, 3)) * np.linspace(0.5, 1.0, w)[None, :, None]).astype(np.float32)
    lg = np.broadcast_to(lg, (h, w, 3)).copy()
    a = checker_lit(shape) if lit is None else lit
    c = b + (1 - b) * a[..., None]
    m = b + (1 - b) * a.reshape(len(a), -1).mean(1).reshape(-1, 1, 1, 1)
    frames = c * ld + m * lg
    white, black = ld + lg, b * (ld + lg)
    if noise:
        frames = frames + rng.normal(0, noise, frames.shape)
        white = white + rng.normal(0, noise, white.shape)
        black = black + rng.normal(0, noise, black.shape)
    return {"frames": frames.astype(np.float32), "lit": a, "direct": ld, "global_": lg,
            "white": white.astype(np.float32), "black": black.astype(np.float32)}


def sim(name: str = "stone", el: float = 60.0, size: int = 64, **optics: object):
    from cbm.synth.capture import SimOptics, simulate_stack
    from cbm.synth.scene import light_dir, make_scene

    scene = make_scene(name, (size, size), seed=0)
    return simulate_stack(scene, light_dir(30.0, el), PatternConfig(square=8, step=4).patterns(), seed=0,
                          optics=SimOptics(**optics))  # type: ignore[arg-type]


def run(ss, **kw):
    args = {"white": ss.white, "black": ss.black, "ambient": ss.ambient, "lit_fraction": ss.lit_fraction}
    args.update(kw)
    return sep.separate(ss.frames, **args)


# ---- exact recovery -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["maxmin", "lstsq"])
def test_exact_model_is_recovered(method: str) -> None:
    d = synth(b=0.04)
    r = sep.separate(d["frames"], white=d["white"], black=d["black"], lit_fraction=d["lit"], method=method)
    assert r.info["method"] == method
    assert r.info["black_level"] == pytest.approx(0.04, abs=1e-4)
    np.testing.assert_allclose(r.direct, d["direct"], atol=2e-4)
    np.testing.assert_allclose(r.global_, d["global_"], atol=2e-4)
    assert r.valid.all() and r.direct.dtype == np.float32 and r.global_.shape == d["direct"].shape
    assert r.info["warning_codes"] == ()


def test_given_black_level_overrides_and_is_used() -> None:
    d = synth(b=0.08)
    r = sep.separate(d["frames"], black_level=0.08, method="maxmin")
    assert r.info["black_level_source"] == "given"
    np.testing.assert_allclose(r.direct, d["direct"], atol=2e-4)
    wrong = sep.separate(d["frames"], black_level=0.0, method="maxmin")
    assert rel(wrong.global_, d["global_"]) > 0.05  # ignoring the leak is a visible error
    per_pixel = sep.separate(d["frames"], black_level=np.full((48, 40), 0.08, np.float32), method="maxmin")
    np.testing.assert_allclose(per_pixel.direct, r.direct, atol=1e-6)


def test_ambient_is_subtracted() -> None:
    d = synth(b=0.02)
    amb = np.full_like(d["white"], 0.07)
    r = sep.separate(d["frames"] + amb, white=d["white"] + amb, black=d["black"] + amb, ambient=amb)
    assert r.info["black_level"] == pytest.approx(0.02, abs=1e-4)
    np.testing.assert_allclose(r.global_, d["global_"], atol=3e-4)
    doubled = sep.separate(d["frames"] + amb, black_level=0.02)  # no ambient frame: global gains 2x ambient
    assert np.median(doubled.global_ - d["global_"]) == pytest.approx(2 * 0.07 / 1.02, rel=0.02)


def test_one_pixel_equals_whole_image_and_order_does_not_matter() -> None:
    d = synth(noise=0.003, seed=3)
    full = sep.separate(d["frames"], black_level=0.03, method="maxmin", noise_sigma=0.003)
    perm = sep.separate(d["frames"][::-1], black_level=0.03, method="maxmin", noise_sigma=0.003)
    np.testing.assert_array_equal(full.direct, perm.direct)
    for method in ("maxmin", "lstsq"):
        whole = sep.separate(d["frames"], black_level=0.03, lit_fraction=d["lit"], method=method,
                             noise_sigma=0.003)
        one = sep.separate(d["frames"][:, 5:6, 7:8], black_level=0.03, lit_fraction=d["lit"][:, 5:6, 7:8],
                           method=method, noise_sigma=0.003)
        np.testing.assert_allclose(one.direct[0, 0], whole.direct[5, 7], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(one.global_[0, 0], whole.global_[5, 7], rtol=1e-5, atol=1e-7)


def test_tiles_give_the_same_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    d = synth(noise=0.002, seed=4)
    ref = sep.separate(d["frames"], lit_fraction=d["lit"], black_level=0.03)
    monkeypatch.setattr(sep, "TILE_PIXELS", 7 * 40)  # 7-row tiles
    tiled = sep.separate(d["frames"], lit_fraction=d["lit"], black_level=0.03)
    np.testing.assert_allclose(tiled.direct, ref.direct, rtol=1e-5, atol=1e-7)


# ---- accuracy on the simulator ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["stone", "matte", "glossy"])
def test_simulator_accuracy_and_lstsq_beats_maxmin(name: str) -> None:
    ss = sim(name, el=60.0)
    mm = run(ss, method="maxmin")
    ls = run(ss, method="lstsq")
    e = {m: (rel(r.direct, ss.direct), rel(r.global_, ss.global_)) for m, r in (("mm", mm), ("ls", ls))}
    assert e["ls"][0] <= 0.03 and e["ls"][1] <= 0.06, e
    assert e["ls"][0] < e["mm"][0] and e["ls"][1] < e["mm"][1], e
    assert e["mm"][0] <= 0.04, e
    assert ls.info["black_level"] == pytest.approx(ss.black_level, abs=0.003)
    assert ls.info["warning_codes"] == () and mm.info["warning_codes"] == ()
    assert ls.info["mask_fraction"] < 0.02


@pytest.mark.parametrize("with_lit", [True, False])
def test_noise_model_is_estimated(with_lit: bool) -> None:
    ss = sim("stone", full_well=5000.0, read_noise=8.0)  # var = (8/5000)^2 + I/5000
    r = run(ss, lit_fraction=ss.lit_fraction if with_lit else None)
    nm = r.info["noise_model"]
    assert r.info["noise_sigma_source"] == "estimated (complementary pair sums)"
    assert nm["gain"] == pytest.approx(1 / 5000.0, rel=0.1)
    assert nm["var0"] == pytest.approx((8 / 5000.0) ** 2, rel=0.5)


def test_noise_model_from_residuals_when_frames_have_no_complementary_pairs() -> None:
    ss = sim("stone", full_well=5000.0)
    keep = [0, 1, 2, 3, 5]  # one complementary pair left (1, 5): too few for the pair-sum model
    r = sep.separate(ss.frames[keep], white=ss.white, black=ss.black, ambient=ss.ambient,
                     lit_fraction=ss.lit_fraction[keep])
    assert r.info["noise_sigma_source"] == "estimated (least-squares residuals)"
    assert r.info["noise_model"]["gain"] == pytest.approx(1 / 5000.0, rel=0.25)


def test_lstsq_survives_saturated_samples_that_maxmin_must_mask() -> None:
    ss = sim("stone", gain=2.2)  # highlights clip in the lit frames only
    mm = run(ss, method="maxmin")
    ls = run(ss, method="lstsq")
    assert sep.WARN_SATURATION in mm.info["warning_codes"] and sep.WARN_SATURATION in ls.info["warning_codes"]
    satmask = (mm.reasons & sep.REASON_SATURATED) > 0
    assert satmask.mean() > 0.01
    assert ls.valid[satmask].mean() > mm.valid[satmask].mean()
    assert np.isfinite(ls.direct).all()
    kept = satmask & ls.valid  # what lstsq keeps valid there must be right (frames carry the 2.2 gain)
    assert kept.sum() > 20
    assert rel(ls.direct[kept], 2.2 * ss.direct[kept]) < 0.05
    lost = satmask & ~ls.valid  # every lit frame clipped: flagged saturated + ill-conditioned, finite
    assert ((ls.reasons[lost] & sep.REASON_SATURATED) > 0).all()


# ---- validity ----------------------------------------------------------------------------------------------
def test_shadowed_pixels_are_low_contrast_and_never_lit_pixels_are_flagged() -> None:
    d = synth(noise=0.002, seed=5)
    frames = d["frames"].copy()
    frames[:, :10] = frames[:, :10].mean(axis=0, keepdims=True)  # no direct light: a cast shadow
    r = sep.separate(frames, black_level=0.03, method="maxmin")
    assert ((r.reasons[:10] & sep.REASON_LOW_CONTRAST) > 0).mean() > 0.95
    assert r.valid[12:].mean() > 0.98
    lit = d["lit"].copy()
    lit[:, 20:24] = 0.3  # a band the projector never fully lights or darkens
    r2 = sep.separate(d["frames"], lit_fraction=lit, black_level=0.03, method="maxmin")
    assert ((r2.reasons[20:24] & sep.REASON_NEVER_LIT) > 0).all()
    assert ((r2.reasons[20:24] & sep.REASON_NEVER_DARK) > 0).all()
    assert not r2.valid[20:24].any()


@pytest.mark.parametrize("kind", ["zeros", "constant", "ones", "nan", "inf", "huge", "negative"])
@pytest.mark.parametrize("method", ["maxmin", "lstsq"])
def test_no_nan_or_inf_on_degenerate_input(kind: str, method: str) -> None:
    k, h, w = 8, 16, 16
    x = {"zeros": np.zeros((k, h, w, 3)), "constant": np.full((k, h, w, 3), 0.4),
         "ones": np.ones((k, h, w, 3)), "huge": np.full((k, h, w, 3), 1e30),
         "negative": -np.ones((k, h, w, 3))}.get(kind)
    if x is None:
        d = synth((h, w))
        x = d["frames"].astype(np.float64)
        x[:, 3, 4, 1] = np.nan if kind == "nan" else np.inf
        white, black = d["white"], d["black"]
    else:
        white, black = x[0], x[1]  # as degenerate as the frames
    x = x.astype(np.float32)
    r = sep.separate(x, white=white, black=black, lit_fraction=checker_lit((h, w)), method=method)
    for a in (r.direct, r.global_):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert (r.direct >= 0).all()
    if kind in ("zeros", "constant"):
        assert not r.valid.any()
        assert (r.reasons & (sep.REASON_LOW_CONTRAST | sep.REASON_ILL_CONDITIONED)).all()
    if kind == "ones":
        assert ((r.reasons & sep.REASON_SATURATED) > 0).all() and sep.WARN_SATURATION in r.info["warning_codes"]
    if kind in ("nan", "inf"):
        assert r.reasons[3, 4] & sep.REASON_NONFINITE and not r.valid[3, 4]
        assert r.valid.sum() > 200


def test_input_errors_are_clear() -> None:
    one = np.zeros((1, 8, 8, 3), np.float32)
    with pytest.raises(InputError, match="at least 2"):
        sep.separate(one)
    with pytest.raises(InputError, match=r"\(K, H, W, C\)"):
        sep.separate(np.zeros((8, 8), np.float32))
    with pytest.raises(InputError, match="to_float"):
        sep.separate(np.zeros((4, 8, 8, 3), np.uint16))
    with pytest.raises(InputError, match="lit_fraction"):
        sep.separate(np.zeros((4, 8, 8, 3), np.float32), method="lstsq")
    with pytest.raises(InputError, match="method"):
        sep.separate(np.zeros((4, 8, 8, 3), np.float32), method="median")
    with pytest.raises(InputError, match="white"):
        sep.separate(np.zeros((4, 8, 8, 3), np.float32), white=np.zeros((8, 9, 3), np.float32))
    with pytest.raises(InputError, match="lit_fraction"):
        sep.separate(np.zeros((4, 8, 8, 3), np.float32), lit_fraction=np.zeros((3, 8, 8)))
    with pytest.raises(InputError, match="black level"):
        sep.separate(np.zeros((4, 8, 8, 3), np.float32), black_level=1.5)


def test_single_channel_and_separate_many() -> None:
    d = synth()
    gray = d["frames"][..., :1]
    r = sep.separate(gray, black_level=0.03)
    assert r.direct.shape == (48, 40, 1)
    np.testing.assert_allclose(r.direct, d["direct"][..., :1], atol=2e-4)
    many = sep.separate_many([d["frames"], d["frames"]], black_level=0.03, lit_fractions=[d["lit"], d["lit"]])
    assert len(many) == 2 and many[1].info["method"] == "lstsq"
    np.testing.assert_allclose(many[0].direct, d["direct"], atol=2e-4)


# ---- warnings ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,el", [("stone", 70.0), ("stone", 35.0), ("cloth", 50.0), ("matte", 40.0),
                                     ("glossy", 60.0)])
@pytest.mark.parametrize("with_lit", [True, False])
def test_no_warning_on_clean_input(name: str, el: float, with_lit: bool) -> None:
    ss = sim(name, el=el)
    r = run(ss, lit_fraction=ss.lit_fraction if with_lit else None)
    assert r.warnings == () and r.info["warning_codes"] == (), r.warnings


@pytest.mark.parametrize("with_lit", [True, False])
def test_blur_warning(with_lit: bool) -> None:
    ss = sim("stone", defocus_px=2.5)  # sigma = s / 3.2
    r = run(ss, lit_fraction=ss.lit_fraction if with_lit else None)
    assert sep.WARN_BLUR in r.info["warning_codes"]
    assert r.info["diagnostics"]["blur_ratio"] > sep.BLUR_RATIO_LIMIT
    if with_lit:  # lstsq models the blur through the lit fractions; max/min cannot
        assert rel(r.direct, ss.direct) < 0.05
    else:
        assert rel(r.direct, ss.direct) > 0.1


def test_coarse_checker_warning_on_sub_checker_scattering() -> None:
    ss = sim("sponge")
    r = run(ss)
    assert r.info["warning_codes"] == (sep.WARN_COARSE_CHECKER,)
    assert "smaller squares" in r.warnings[0]


def _jittered(jitter_deg: float):
    from cbm.synth.capture import SimOptics, projector_coords, simulate_frame
    from cbm.synth.scene import light_dir, make_scene

    scene = make_scene("stone", (64, 64), seed=0)
    ss = sim("stone")
    opt, rng = SimOptics(), np.random.default_rng(7)
    frames = []
    for p in PatternConfig(square=8, step=4).patterns():
        l = light_dir(30 + jitter_deg * rng.normal(), 60 + jitter_deg * rng.normal())
        frames.append(simulate_frame(scene, l, p, opt, 0, coords=projector_coords(scene, l, opt)))
    return ss, np.asarray(frames, np.float32) / 65535.0


def test_unsettled_arm_is_detected_and_auto_falls_back_to_maxmin() -> None:
    ss, frames = _jittered(0.4)
    auto = sep.separate(frames, white=ss.white, black=ss.black, ambient=ss.ambient, lit_fraction=ss.lit_fraction)
    assert sep.WARN_UNSETTLED in auto.info["warning_codes"]
    assert auto.info["method"] == "maxmin" and auto.info["method_fallback"]
    forced = sep.separate(frames, white=ss.white, black=ss.black, ambient=ss.ambient,
                          lit_fraction=ss.lit_fraction, method="lstsq")
    # the fallback is the right call: the lit fractions no longer describe the frames
    assert rel(auto.global_, ss.global_) < rel(forced.global_, ss.global_)
    blind = sep.separate(frames, white=ss.white, black=ss.black, ambient=ss.ambient)
    assert sep.WARN_UNSETTLED in blind.info["warning_codes"]


def test_nonlinear_input_is_detected() -> None:
    ss = sim("stone")
    enc = [linear_to_srgb(x) for x in (ss.frames, ss.white, ss.black)]
    r = sep.separate(enc[0], white=enc[1], black=enc[2])
    assert sep.WARN_NONLINEAR in r.info["warning_codes"]
    eight = [np.round(x * 255) / 255 for x in enc]
    r8 = sep.separate(eight[0].astype(np.float32))  # no white: the 1/255 grid gives it away
    assert sep.WARN_NONLINEAR in r8.info["warning_codes"]


def test_high_black_level_warning() -> None:
    d = synth(b=0.15)
    r = sep.separate(d["frames"], white=d["white"], black=d["black"])
    assert r.info["warning_codes"] == (sep.WARN_BLACK_LEVEL,)
    np.testing.assert_allclose(r.direct, d["direct"], atol=5e-4)


def test_noise_sigma_estimator() -> None:
    rng = np.random.default_rng(0)
    img = 0.3 + rng.normal(0, 0.01, (64, 64, 3))
    assert sep.estimate_noise_sigma(img) == pytest.approx(0.01, rel=0.1)
