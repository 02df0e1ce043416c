"""`validated`, the default fit: held-out error per region picks the model; the choice map is stored, rendered,
shown."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbm.data import FitInput, make_fit_input
from cbm.errors import InputError
from cbm.fit import fit, fit_model
from cbm.io.modelfile import load_model, save_model
from cbm.models.validated import (
    ValidatedModel,
    blend_weight,
    default_candidates,
    distance_factor,
    dome_folds,
    part_box,
    query_directions,
    region_errors,
    summary_line,
)

CLASSIC = {"ptm", "hsh3", "rbf"}


def dome(n: int) -> np.ndarray:
    """The benches' fit set (cbm.heldout's ``domeN+8random`` protocol): a hemisphere, 15-85 degrees elevation."""
    from cbm.heldout import light_split

    return np.asarray(light_split(f"dome{n}+8random").fit)


def held_lights(n: int = 8, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(np.sin(np.deg2rad(20)), np.sin(np.deg2rad(75)), n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def odd_shadows(l: np.ndarray, size: int = 32, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A flat plane whose shadowing is random per pixel but smooth in l (a logistic of lx, ly): no height
    field casts it (on a plane the horizon is the same at every azimuth). Direct, global (N, H, W, 3)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(0.0, 3.0, (3, size, size))
    albedo = 0.3 + 0.5 * rng.uniform(size=(size, size, 3))
    vis = 1.0 / (1.0 + np.exp(-(a[0][None] + a[1][None] * l[:, 0, None, None] + a[2][None] * l[:, 1, None, None])))
    d = (albedo[None] * (l[:, 2, None, None] * vis)[..., None]).astype(np.float32)
    g = np.broadcast_to(0.03 * albedo[None] * (0.5 + 0.5 * l[:, 2, None, None, None]), d.shape).astype(np.float32)
    return d, g


def stone(l: np.ndarray, size: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    from cbm.synth.scene import make_scene

    s = make_scene("stone", size=(size, size), seed=seed)
    return (np.stack([s.direct(x) for x in l]).astype(np.float32),
            np.stack([s.global_(x) for x in l]).astype(np.float32))


def half_and_half(l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """64 x 64: the stone's left half beside a plane with shadows no height field casts on the right."""
    d, g = stone(l)
    od, og = odd_shadows(l, size=64, seed=5)
    d[:, :, 32:], g[:, :, 32:] = od[:, :, 32:], og[:, :, 32:]
    return d, g


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def split(make, n: int = 30, **kw) -> tuple[FitInput, np.ndarray, np.ndarray]:
    lf, lh = dome(n), held_lights()
    d, g = make(np.concatenate([lf, lh]), **kw)
    return make_fit_input(lf, d[:n], g[:n]), lh, d[n:] + g[n:]


@pytest.fixture(scope="module")
def odd():
    inp, lh, truth = split(odd_shadows)
    return inp, lh, truth, fit(inp, "validated")


@pytest.fixture(scope="module")
def mixed():
    inp, lh, truth = split(half_and_half)
    # every tile scored, at one held-out distance (at a new light's, rbf wins both halves: see the test)
    return inp, lh, truth, fit_model(inp, "validated", sample_fraction=1.0, target="captured")


@pytest.fixture(scope="module")
def on_stone():
    inp, lh, truth = split(stone)
    return inp, lh, truth, fit(inp, "validated")


# ---- folds ------------------------------------------------------------------------------------------------
def _spread(l: np.ndarray, fold: np.ndarray, k: int) -> tuple[float, float]:
    """Worst fold: (its elevation span / the set's, |mean of its (lx, ly)| / mean |(lx, ly)|)."""
    span = np.ptp(l[:, 2])
    r = np.linalg.norm(l[:, :2], axis=1).mean()
    worst_span = min(np.ptp(l[fold == f, 2]) / span for f in range(k))
    worst_side = max(np.linalg.norm(l[fold == f, :2].mean(axis=0)) / r for f in range(k))
    return float(worst_span), float(worst_side)


def test_folds_are_spread_over_the_dome():
    l = dome(30)
    fold = dome_folds(l, 4)
    assert sorted(np.bincount(fold, minlength=4)) == [7, 7, 8, 8]
    span, side = _spread(l, fold, 4)
    assert span > 0.75  # every fold reaches from near the top to near the lowest lights: none all grazing
    assert side < 0.35  # and none from one side of the dome
    # the same measures fail for folds that are one-sided (by azimuth quadrant) or all grazing (by elevation)
    quad = (np.floor((np.arctan2(l[:, 1], l[:, 0]) + np.pi) / (np.pi / 2)).astype(int)) % 4
    assert _spread(l, quad, 4)[1] > 0.6
    by_el = np.argsort(np.argsort(-l[:, 2])) * 4 // 30
    assert _spread(l, by_el, 4)[0] < 0.5


def test_folds_of_a_ring_alternate_around_it():
    az = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    l = np.stack([0.7 * np.cos(az), 0.7 * np.sin(az), np.full(12, np.sqrt(1 - 0.49))], axis=1)
    fold = dome_folds(l, 4)
    assert sorted(np.bincount(fold)) == [3, 3, 3, 3]
    for f in range(4):  # each fold: three lights 120 degrees apart, none two neighbours
        assert np.linalg.norm(l[fold == f, :2].mean(axis=0)) < 1e-6


# ---- blending ---------------------------------------------------------------------------------------------
def test_blend_is_a_partition_of_unity_exact_inside_tiles_and_leaves_no_seam():
    choice = np.array([[0, 1, 1], [2, 0, 1]], np.uint8)
    hw, tile, b = (32, 44), 16, 9
    w = np.stack([blend_weight(choice, tile, hw, j, b) for j in range(3)])
    np.testing.assert_allclose(w.sum(axis=0), 1.0, atol=1e-6)
    assert w[0, 4:12, 4:12].min() == 1.0 and w[0, 4:12, 20:28].max() == 0.0  # tile interiors: one model
    assert w[1, 4:12, 36:].min() == 1.0  # the partial last column of tiles too
    # two models whose renders differ by 1: the blend ramps across the border, one step of 1/b per pixel
    # (a hard switch would jump by 1)
    render = w[1] * 1.0 + w[0] * 0.0 + w[2] * 0.0
    assert np.abs(np.diff(render[:16], axis=1)).max() <= 1.0 / b + 1e-6
    box = part_box(choice, tile, hw, 2, b)
    assert box == (12, 32, 0, 20)
    assert w[2][: box[0]].max() == 0.0 and w[2][:, box[3]:].max() == 0.0


# ---- the choice -------------------------------------------------------------------------------------------
def test_picks_a_classic_model_where_shadows_are_not_a_height_fields(odd):
    inp, lh, truth, m = odd
    assert isinstance(m, ValidatedModel)
    won = m.won()
    assert sum(v for k, v in won.items() if k in CLASSIC) >= 0.9, won
    single = {c: rmse(fit(inp, c).render(lh), truth) for c in default_candidates(inp)}
    assert single["cbm"] > 1.3 * min(single[c] for c in CLASSIC)  # the surface is one CBM gets wrong
    assert rmse(m.render(lh), truth) <= 1.03 * min(single.values()), single


def test_picks_cbm_on_the_simulator_stone(on_stone):
    inp, lh, truth, m = on_stone
    won = m.won()
    assert won.get("cbm", 0.0) >= 0.6, won
    single = {c: rmse(fit(inp, c).render(lh), truth) for c in default_candidates(inp)}
    assert min(single, key=lambda c: single[c]) == "cbm"
    assert rmse(m.render(lh), truth) <= 1.05 * min(single.values()), single


def test_per_region_cbm_on_the_stone_half_classic_on_the_other(mixed):
    inp, lh, truth, model = mixed
    m = model.fitted
    assert {"cbm"} < set(m.parts) and set(m.parts) - {"cbm"} <= CLASSIC
    idx = m.pixel_choice()
    left, right = idx[:, :32], idx[:, 32:]
    assert (left == 0).mean() >= 0.75  # candidate 0 is cbm
    assert (right != 0).mean() >= 0.75
    renders = {c: fit(inp, c).render(lh) for c in default_candidates(inp)}
    single = {c: rmse(r, truth) for c, r in renders.items()}
    v = rmse(m.render(lh), truth)
    # `cbm` now completes its physics by a LOO residual (it is 1.3x the selection here); the physical terms
    # alone (`cbm-phys`, the `cbm` this test was written for) are still twice the selection's error
    assert v < 0.5 * rmse(fit(inp, "cbm-phys").render(lh), truth)
    assert v < single["cbm"] and v < single["hsh3"] and v < single["ptm"], single
    # a held-out light is one light spacing from the fitted ones, which costs an interpolating model (rbf) more
    # than the others (docs/decisions/validated-fit.md): scored there, the selection may trail the best single
    # model; at a new light's distance on the dome (the default target) each half takes the model that is best
    # there at the held-out lights, and the whole is at least as good as any single model
    assert v <= 1.25 * min(single.values()), single
    on_dome = fit(inp, "validated", sample_fraction=1.0)
    choice = on_dome.pixel_choice()
    for cols in (slice(0, 32), slice(32, 64)):
        best = min(renders, key=lambda c: rmse(renders[c][:, :, cols], truth[:, :, cols]))
        assert (choice[:, cols] == on_dome.candidates.index(best)).mean() >= 0.75, (best, on_dome.won())
    assert rmse(on_dome.render(lh), truth) <= 1.02 * min(single.values()), single


def glossy_and_odd(l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """64 x 64: the simulator's glossy scene on the left, the plane with shadows no height field casts on the
    right."""
    from cbm.synth.scene import make_scene

    s = make_scene("glossy", size=(64, 64), seed=0)
    d = np.stack([s.direct(x) for x in l]).astype(np.float32)
    g = np.stack([s.global_(x) for x in l]).astype(np.float32)
    od, og = odd_shadows(l, size=64, seed=5)
    d[:, :, 32:], g[:, :, 32:] = od[:, :, 32:], og[:, :, 32:]
    return d, g


def test_per_region_at_the_default_target_cbm_on_the_glossy_half_rbf_on_the_other():
    # the CBM candidate is the physical model (`cbm-phys`): `cbm`'s residual component learns the odd half's
    # non-physical shading too (it then wins a third of that half), so it no longer poses the question
    inp, lh, truth = split(glossy_and_odd)
    m = fit(inp, "validated", sample_fraction=1.0, candidates=["cbm-phys", "ptm", "hsh3", "rbf"])
    assert m.params["target"] == "dome"
    idx = m.pixel_choice()
    assert (idx[:, :32] == 0).mean() >= 0.75 and (idx[:, 32:] == 3).mean() >= 0.75  # cbm left, rbf right
    single = {c: rmse(fit(inp, c).render(lh), truth) for c in ("cbm-phys", "rbf")}
    assert rmse(m.render(lh), truth) < 0.6 * min(single.values()), single


def test_cross_validated_error_never_above_any_single_candidate(odd, on_stone):
    # scored at one held-out distance (target "captured"), the choice minimizes the K-fold error itself
    for inp, _, _, _ in (odd, on_stone):
        m = fit(inp, "validated", target="captured")
        assert m.params["distance_factor"] == 1.0
        np.testing.assert_allclose(m.score_rmse(), m.cv_rmse, rtol=1e-6)
        cv = m.diagnostics["cv_rmse"]
        assert cv["validated"] <= min(v for k, v in cv.items() if k != "validated") + 1e-12
        # per tile: the chosen candidate's error is the least
        chosen = np.take_along_axis(m.cv_rmse, m.choice[..., None].astype(int), axis=2)[..., 0]
        assert np.all(chosen <= m.cv_rmse.min(axis=2) + 1e-7)
    # the default scores at a new light's distance on the dome: the same holds of that score
    for _, _, _, m in (odd, on_stone):
        assert m.params["target"] == "dome" and 0.0 < m.params["distance_factor"] < 1.0
        sc = m.diagnostics["score_rmse"]
        assert sc["validated"] <= min(v for k, v in sc.items() if k != "validated") + 1e-12
        score = m.score_rmse()
        chosen = np.take_along_axis(score, m.choice[..., None].astype(int), axis=2)[..., 0]
        assert np.all(chosen <= score.min(axis=2) + 1e-6)
        # between the fold fits' error at their own lights and their held-out error
        assert np.all(score >= np.minimum(m.fit_rmse, m.cv_rmse) - 1e-6)
        assert np.all(score <= np.maximum(m.fit_rmse, m.cv_rmse) + 1e-6)


def test_scored_in_the_encoding_the_error_is_seen_in():
    """sRGB input: each candidate's CV error is the RMSE of sRGB-encoded values, recomputed here for ptm."""
    from cbm.model import linear_to_srgb

    lf = dome(24)
    d, g = odd_shadows(lf, size=16, seed=4)
    inp = make_fit_input(lf, d + g, None, encoding="srgb")
    m = fit(inp, "validated", candidates=["ptm", "hsh3"])
    assert m.params["score_encoding"] == "srgb" and m.params["sample_fraction"] == 1.0  # a 16 px image: all of it
    fold = np.asarray(m.params["fold_of_light"])
    sq, sq_lin, count = 0.0, 0.0, 0
    for f in range(m.params["folds"]):
        p = fit(inp.lights(np.flatnonzero(fold != f)), "ptm").render(lf[fold == f])
        e = linear_to_srgb(p) - linear_to_srgb(inp.direct[fold == f])
        sq, count = sq + float((e.astype(np.float64) ** 2).sum()), count + e.size
        sq_lin += float(((p - inp.direct[fold == f]).astype(np.float64) ** 2).sum())
    assert m.diagnostics["cv_rmse"]["ptm"] == pytest.approx(np.sqrt(sq / count), rel=1e-5)
    # the same renders scored in linear values read differently (smaller: the sRGB curve lifts the darks).
    # Since ptm fits the stored encoded values of sRGB inputs (cbm/fitspace.py), a linear input's ptm is a
    # different fit (main's earlier comparison with one no longer held), so this compares the same renders
    assert np.sqrt(sq_lin / count) < 0.95 * m.diagnostics["cv_rmse"]["ptm"]
    # the same images as linear input: scored on linear values (and ptm fits them linearly), recomputed too
    lin_inp = make_fit_input(lf, d + g, None)
    lin = fit(lin_inp, "validated", candidates=["ptm", "hsh3"])
    assert lin.params["score_encoding"] == "linear"
    assert np.array_equal(np.asarray(lin.params["fold_of_light"]), fold)
    sq, count = 0.0, 0
    for f in range(lin.params["folds"]):
        p = fit(lin_inp.lights(np.flatnonzero(fold != f)), "ptm").render(lf[fold == f])
        e = p - lin_inp.direct[fold == f]
        sq, count = sq + float((e.astype(np.float64) ** 2).sum()), count + e.size
    assert lin.diagnostics["cv_rmse"]["ptm"] == pytest.approx(np.sqrt(sq / count), rel=1e-5)


def test_too_few_lights_to_hold_out_fits_the_cbm_variant_alone():
    lf = dome(5)
    d, g = odd_shadows(lf, size=12)
    m = fit(make_fit_input(lf, d, g), "validated")
    assert list(m.parts) == ["cbm"] and not m.params["cv"]
    assert summary_line(m) == "validated: cbm 100% of pixels (too few lights to hold any out: 5 lights)"


# ---- the distance a new light has ------------------------------------------------------------------------
def _nearest_deg(q: np.ndarray, l: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((q @ l.T).max(axis=1), -1.0, 1.0)))


def test_distance_factor_is_the_mean_squared_distance_of_new_lights_over_the_held_out_ones():
    """Against a Monte-Carlo of its definition: random directions, uniform in solid angle over the band of
    elevations of the lights, to the nearest light; each light to the nearest light of the other folds."""
    lf = dome(30)
    fold = dome_folds(lf, 4)
    z = lf[:, 2]
    rng = np.random.default_rng(0)
    qz = rng.uniform(z.min(), z.max(), 40000)
    az = rng.uniform(0, 2 * np.pi, 40000)
    q = np.stack([np.sqrt(1 - qz ** 2) * np.cos(az), np.sqrt(1 - qz ** 2) * np.sin(az), qz], axis=1)
    held = np.array([_nearest_deg(lf[i:i + 1], lf[fold != fold[i]])[0] for i in range(30)])
    want = float(np.mean(_nearest_deg(q, lf) ** 2) / np.mean(held ** 2))
    assert 18 < held.mean() < 24  # a held-out light is one light spacing from the fitted ones ...
    assert 7 < _nearest_deg(q, lf).mean() < 11  # ... a new one on the dome less than half of that
    assert distance_factor(lf, fold) == pytest.approx(want, rel=0.03)
    assert distance_factor(lf, fold, "captured") == 1.0
    qd = query_directions(lf)
    assert np.allclose(np.linalg.norm(qd, axis=1), 1) and qd[:, 2].min() >= z.min() and qd[:, 2].max() <= z.max()
    # a light set with a hole: new lights there lie farther than a held-out one; not extrapolated past it
    gap = lf[lf[:, 0] < 0.2]
    assert distance_factor(gap, dome_folds(gap, 4)) == 1.0
    with pytest.raises(InputError, match="target must be one of dome, captured"):
        distance_factor(lf, fold, "near")


def test_a_cbm_variant_that_wins_a_sliver_gives_it_to_the_next_best():
    """Its refit on the whole image would cost a whole CBM fit for under 5% of it; per-pixel models keep any
    share, and a CBM already fitted (the early refit of a one-tile image) keeps its sliver."""
    from cbm.models.validated import MIN_WHOLE_SHARE, _choose

    cands = ["cbm", "ptm", "hsh3", "rbf"]
    rng = np.random.default_rng(0)
    score = rng.uniform(1.0, 2.0, (4, 8, 8))
    score[0] += 5.0
    score[0, 0, 0] = score[1, 0, 0] = 0.1  # cbm wins one tile of 64 (tie with ptm: the earlier wins)
    score[2, 0, 0] = 0.2  # hsh3 next
    score[3, 7, 7] = 0.0  # rbf wins one tile too
    off = np.zeros(4, bool)
    choice, dropped = _choose(score, off, cands, set())
    assert 1 / 64 < MIN_WHOLE_SHARE and dropped == {"cbm": pytest.approx(1 / 64)}
    masked = score.copy()
    masked[0] = np.inf
    np.testing.assert_array_equal(choice, np.argmin(masked, axis=0))  # ptm (tie) takes cbm's tile
    assert choice[0, 0] == 1 and choice[7, 7] == 3 and not off.any()
    choice, dropped = _choose(score, off, cands, {"cbm"})
    assert dropped == {} and choice[0, 0] == 0
    score[0, 0, :3] = 0.0  # 3 tiles of 64 (4.7%): still a sliver; 8 (12.5%) are not
    assert _choose(score, off, cands, set())[1] == {"cbm": pytest.approx(3 / 64)}
    score[0, :2, :4] = 0.0
    choice, dropped = _choose(score, off, cands, set())
    assert dropped == {} and (choice == 0).sum() == 8
    only = _choose(score[:1], np.zeros(1, bool), ["cbm"], set())[0]
    assert (only == 0).all()


def stone_tilted(l: np.ndarray, size: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """The stone, plus a per-pixel term linear in (lx, ly) that no shading of a height field makes: the
    classic models fit it exactly, CBM not; what is left of CBM's error is flat in the light's distance."""
    d, g = stone(l, size=size)
    u = np.random.default_rng(1).normal(size=(2, size, size, 1))
    tilt = 0.3 * d.mean(axis=0, keepdims=True) * (u[0][None] * l[:, 0, None, None, None]
                                                  + u[1][None] * l[:, 1, None, None, None])
    return np.maximum(d + tilt, 0.0).astype(np.float32), g


def test_the_score_picks_by_the_distance_of_the_new_lights():
    """An interpolator (rbf) that wins near the fitted lights and a physical model (cbm) that wins one light
    spacing away: scored at a new light on the dome (the default) the selector takes rbf and is the best at
    random dome lights; scored at one spacing (target "captured") it takes cbm and is the best at held-out
    captured lights. Each target's choice loses at the other's lights. The physical model is `cbm-height`:
    `cbm`'s shadow residual is itself carried between the captured lights, so it no longer loses near them."""
    all_ = dome(36)
    held = np.arange(36) % 6 == 3  # captured lights held out (RealRTI's protocol)
    lf, far = all_[~held], all_[held]
    near = held_lights(16, seed=5)
    assert _nearest_deg(near, lf).mean() < 12 and _nearest_deg(far, lf).mean() > 17
    d, g = stone_tilted(np.concatenate([lf, near, far]))
    n = len(lf)
    inp = make_fit_input(lf, d[:n], g[:n])
    truth = d + g
    t_near, t_far = truth[n:n + len(near)], truth[n + len(near):]
    cands = ["cbm-height", "rbf"]
    single = {c: fit(inp, c) for c in cands}
    err = {c: (rmse(m.render(near), t_near), rmse(m.render(far), t_far)) for c, m in single.items()}
    # the scene: rbf wins near the fitted lights, the physical model one spacing away
    assert err["rbf"][0] < 0.9 * err["cbm-height"][0] and err["cbm-height"][1] < 0.85 * err["rbf"][1], err
    on_dome = fit(inp, "validated", candidates=cands)
    captured = fit(inp, "validated", candidates=cands, target="captured")
    assert on_dome.won().get("rbf", 0) >= 0.75 and captured.won().get("cbm-height", 0) >= 0.75
    v_near = (rmse(on_dome.render(near), t_near), rmse(captured.render(near), t_near))
    v_far = (rmse(on_dome.render(far), t_far), rmse(captured.render(far), t_far))
    assert v_near[0] <= 1.02 * min(e[0] for e in err.values()) and v_near[0] < 0.85 * v_near[1], (v_near, err)
    assert v_far[1] <= 1.02 * min(e[1] for e in err.values()) and v_far[1] < 0.85 * v_far[0], (v_far, err)


# ---- the model file, render, viewer, CLI -----------------------------------------------------------------
def test_choice_map_survives_the_model_file_and_render_is_the_parts_blend(mixed, tmp_path):
    _, lh, _, model = mixed
    path = save_model(model, tmp_path / "v.cbm")
    header = json.loads((path / "model.json").read_text())
    assert header["kind"] == "validated" and header["meta"]["params"]["candidates"][0] == "cbm"
    assert header["arrays"]["choice"]["shape"] == [4, 4] and header["arrays"]["cv_rmse"]["shape"] == [4, 4, 4]
    back = load_model(path)
    assert isinstance(back.fitted, ValidatedModel)
    np.testing.assert_array_equal(np.asarray(back.fitted.choice), model.fitted.choice)
    np.testing.assert_array_equal(np.asarray(back.fitted.cv_rmse), model.fitted.cv_rmse)
    np.testing.assert_array_equal(np.asarray(back.fitted.fit_rmse), model.fitted.fit_rmse)
    np.testing.assert_array_equal(back.fitted.score_rmse(), model.fitted.score_rmse())
    assert back.fitted.params["target"] == "captured"
    assert back.fitted.params["distance_factor"] == model.fitted.params["distance_factor"]
    assert back.fitted.won() == model.fitted.won()
    a, b = model.render(lh), back.render(lh)
    np.testing.assert_allclose(a, b, atol=1e-6)
    # where a part has all the weight the render is that part's render; elsewhere the weighted sum
    v = back.fitted
    total = np.zeros_like(a)
    for name, part in v.parts.items():
        r0, r1, c0, c1 = v.box(name)
        full = np.zeros_like(a)
        full[:, r0:r1, c0:c1] = back.__class__(part, back.light_dirs, (r1 - r0, c1 - c0, 3), back.encoding).render(lh)
        wt = v.weight(name)
        total += full * wt[None, :, :, None]
        inside = wt == 1.0
        assert inside.any()
        np.testing.assert_allclose(b[:, inside], full[:, inside], atol=1e-6)
    np.testing.assert_allclose(b, total, atol=1e-5)


def test_viewer_export_carries_the_choice_map(mixed, tmp_path):
    import base64

    from cbm.io.viewer import pack_model, write_viewer

    m = mixed[3].fitted
    d = pack_model(m, "v")
    c = d["choice"]
    assert c["names"] == m.candidates and c["tile"] == m.tile and c["shown"] == next(iter(m.won()))
    got = np.frombuffer(base64.b64decode(c["map_b64"]), np.uint8).reshape(c["tiles"])
    np.testing.assert_array_equal(got, m.choice)
    page = write_viewer(tmp_path / "view", [("v", m)]).read_text()
    assert 'id="c_choice"' in page and c["map_b64"] in page


def test_cbm_fit_defaults_to_validated_and_the_other_commands_take_it(tmp_path, capsys):
    from cbm.cli import main
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp

    lf, lh = dome(24), held_lights(4)
    d, g = odd_shadows(np.concatenate([lf, lh]), size=16, seed=2)
    names = [f"i{i:02d}.png" for i in range(28)]
    for i, nm in enumerate(names):
        write_image(tmp_path / nm, np.round(np.clip(d[i] + g[i], 0, 1) * 65535).astype(np.uint16))
    write_lp(tmp_path / "fit.lp", names[:24], lf)
    write_lp(tmp_path / "held.lp", names[24:], lh)
    assert main(["fit", str(tmp_path / "fit.lp"), "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if x.startswith("validated: "))
    assert line.endswith("of pixels (4-fold CV over 24 lights)")
    assert load_model(tmp_path / "m").kind == "validated"
    assert main(["eval", str(tmp_path / "m"), "--lp", str(tmp_path / "held.lp"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["kind"] == "validated" and res["rmse"] < 0.05
    assert main(["render", str(tmp_path / "m"), "--light", "0.2", "0.1", "0.97", "--out",
                 str(tmp_path / "one.png")]) == 0
    assert main(["export", str(tmp_path / "m"), "--format", "ptm", "--out", str(tmp_path / "m.ptm")]) == 0
    assert (tmp_path / "m.ptm").stat().st_size > 0
    assert main(["fit", str(tmp_path / "fit.lp"), "--model", "ptm", "--out", str(tmp_path / "p")]) == 0
    assert load_model(tmp_path / "p").kind == "ptm"  # an explicit --model fits that model alone
    # --target: the distance the candidates are scored at, recorded in the model; the line says which
    dome_model = load_model(tmp_path / "m").fitted
    assert dome_model.params["target"] == "dome" and "at a new light on the dome" in line
    assert main(["fit", str(tmp_path / "fit.lp"), "--target", "captured", "--out", str(tmp_path / "c"),
                 "--no-progress"]) == 0
    line = next(x for x in capsys.readouterr().err.splitlines() if x.startswith("validated: "))
    got = load_model(tmp_path / "c").fitted
    assert got.params["target"] == "captured" and got.params["distance_factor"] == 1.0
    assert "at a held-out captured light" in line and ", K-fold " not in line
    np.testing.assert_allclose(got.score_rmse(), got.cv_rmse, rtol=1e-6)


@pytest.mark.parametrize("argv, says", [
    (["--target", "near"], "argument --target: invalid choice: 'near'"),
    (["--target", "captured", "--model", "ptm"], "--target applies to the validated fit"),
])
def test_cbm_fit_target_bad_values_are_one_line_errors(tmp_path, argv, says):
    from tests.conftest import run_cli

    (tmp_path / "fit.lp").write_text("1\nmissing.png 0 0 1\n")
    r = run_cli("cbm", "fit", str(tmp_path / "fit.lp"), "--out", str(tmp_path / "m"), *argv)
    assert r.returncode == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "m").exists()


def test_rig_capture_fit_defaults_to_validated(tmp_path: Path):
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml
    from tests.conftest import run_cli

    pos = tmp_path / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(12), settle_s=0.0))
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(tmp_path / "S"), "--size", "24",
                "--scene", "stone", "--no-progress", "--fit", "--no-report")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "S" / "fit-summary.json").read_text())["model_kind"] == "validated"
    assert load_model(tmp_path / "S" / "model.cbm").kind == "validated"
    won = [line for line in r.stdout.splitlines() if line.startswith("rig: validated: ")]
    assert len(won) == 1 and "of pixels (" in won[0]  # the fit says how much of the image each model won


def test_rig_capture_and_replay_fit_take_the_target(tmp_path: Path):
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml
    from tests.conftest import run_cli

    pos = tmp_path / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(12), settle_s=0.0))
    base = ("capture", "--positions", str(pos), "--size", "24", "--scene", "stone", "--no-progress")
    for argv, says in ((("--target", "captured"), "--target applies to the fit: give --fit too"),
                       (("--fit", "--model", "ptm", "--target", "dome"), "--target applies to the validated fit"),
                       (("--fit", "--target", "far"), "argument --target: invalid choice: 'far'")):
        r = run_cli("rig", *base, "--out", str(tmp_path / "bad"), *argv)
        assert r.returncode == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "bad").exists()  # checked before the rig connects
    r = run_cli("rig", *base, "--out", str(tmp_path / "S"), "--fit", "--no-report", "--target", "captured")
    assert r.returncode == 0, r.stderr
    assert load_model(tmp_path / "S" / "model.cbm").fitted.params["target"] == "captured"
    assert any("at a held-out captured light" in x for x in r.stdout.splitlines() if x.startswith("rig: validated"))
    r = run_cli("rig", "replay", str(tmp_path / "S"), "--out", str(tmp_path / "R"), "--fit", "--model", "ptm",
                "--target", "captured", "--no-progress")
    assert r.returncode == 2 and "--target applies to the validated fit" in r.stderr, r.stderr
    assert not (tmp_path / "R").exists()
    r = run_cli("rig", "replay", str(tmp_path / "S"), "--out", str(tmp_path / "R"), "--fit", "--target", "dome",
                "--no-progress")
    assert r.returncode == 0, r.stderr
    assert load_model(tmp_path / "R" / "model.cbm").fitted.params["target"] == "dome"


def test_report_shows_the_choice_map(mixed, tmp_path):
    import base64
    import io
    import re

    from cbm.cli import main
    from cbm.io.viewer import CHOICE_COLORS

    model = mixed[3]
    save_model(model, tmp_path / "v.cbm")
    assert main(["report", str(tmp_path / "v.cbm"), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    assert ">Validated fit: which model each region chose</h2>" in page
    assert summary_line(model) in page
    for name, share in model.fitted.won().items():
        assert f"{name}</td><td>{100 * share:.1f} %</td>" in page
    # the score the choice minimized beside the K-fold error, over the sample and over each model's regions
    v = model.fitted
    errs = region_errors(v)
    for name in v.won():
        e = errs[name]
        assert (f"<td>{255 * v.diagnostics['score_rmse'][name]:.2f}</td><td>{255 * v.diagnostics['cv_rmse'][name]:.2f}"
                f"</td><td>{255 * e[1]:.2f}</td><td>{255 * e[2]:.2f}</td>") in page
    assert 'alt="score of the chosen model per region (RMSE at a held-out captured light)' in page
    assert 'alt="K-fold held-out RMSE of the chosen model per region' in page
    # the map image: each pixel in its region's model colour
    import matplotlib.pyplot as plt

    uri = re.search(r'<img src="data:image/png;base64,([^"]+)" alt="choice map', page)
    assert uri is not None
    img = plt.imread(io.BytesIO(base64.b64decode(uri.group(1))))[..., :3]
    pal = np.array(CHOICE_COLORS[:len(model.fitted.candidates)])
    got = np.argmin(((img[:, :, None, :] - pal[None, None]) ** 2).sum(-1), axis=-1)
    np.testing.assert_array_equal(got, model.fitted.pixel_choice())


def test_fold_fits_see_spread_full_resolution_blocks_and_unsampled_tiles_are_estimated(tmp_path):
    from cbm.models.validated import sample_blocks

    corners = sample_blocks(384, 384, 32, 1 / 16)
    assert len(corners) == 9 and len(set(corners)) == 9
    pts = np.array(corners) / 32
    gaps = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1)) + 1e9 * np.eye(9)
    assert gaps.min(axis=1).min() >= 3.0  # spread: no two sampled blocks within 3 blocks of each other
    assert sample_blocks(20, 40, 32, 0.5) == [(0, 0)]  # smaller than a block: the whole image
    # on an image of 4 blocks, 2 are seen; every other tile's errors are estimated from those around it, and
    # it takes the least of them; the estimate between two samples lies between their errors
    inp, lh, _ = split(half_and_half)
    m = fit(inp, "validated", sample_fraction=0.5, target="captured")
    assert m.sampled.mean() == 0.5 and m.params["sample_fraction"] == 0.5
    un = ~m.sampled
    np.testing.assert_array_equal(m.choice[un], np.argmin(m.cv_rmse[un], axis=-1))
    lo = m.cv_rmse[m.sampled].min(axis=0)
    hi = m.cv_rmse[m.sampled].max(axis=0)
    assert np.all(m.cv_rmse[un] >= lo - 1e-6) and np.all(m.cv_rmse[un] <= hi + 1e-6)
    # at the default target, the estimated errors at the fitted lights too, and the choice is the least score
    m = fit(inp, "validated", sample_fraction=0.5)
    un = ~m.sampled
    np.testing.assert_array_equal(m.choice[un], np.argmin(m.score_rmse()[un], axis=-1))
    for a in (m.cv_rmse, m.fit_rmse):
        assert np.all(a[un] >= a[m.sampled].min(axis=0) - 1e-6) and np.all(a[un] <= a[m.sampled].max(axis=0) + 1e-6)
    back = load_model(save_model(fit_model(inp, "validated", sample_fraction=0.5), tmp_path / "s.cbm"))
    np.testing.assert_array_equal(back.fitted.sampled, m.sampled)


# ---- the input's response: sRGB-tagged files that hold linear values -------------------------------------
def _tagged_srgb(stored: np.ndarray, lf: np.ndarray) -> FitInput:
    """What a reader makes of 8-bit files tagged sRGB that store ``stored`` (0..1): decoded, encoding srgb."""
    from cbm.io.images import srgb_to_linear

    q = np.round(np.clip(stored, 0.0, 1.0) * 255) / 255
    return make_fit_input(lf, srgb_to_linear(q).astype(np.float32), None, encoding="srgb")


@pytest.mark.parametrize("files_hold", ["linear", "srgb"])
def test_response_is_chosen_by_held_out_error_on_srgb_tagged_files(files_hold, tmp_path):
    """The simulator's stone as plain 8-bit images tagged sRGB: written without the sRGB curve (the stored
    values are linear, as in RealRTI), the selector fits the CBM variant to the stored values taken as linear
    and predicts held-out lights far better than on decoded values; written with the curve, it keeps decoding."""
    from cbm.model import linear_to_srgb
    from cbm.models.validated import StoredAsLinear

    lf, lh = dome(30), held_lights()
    d, g = stone(np.concatenate([lf, lh]), size=48)
    radiance = d + g
    stored = radiance if files_hold == "linear" else linear_to_srgb(radiance)
    inp = _tagged_srgb(stored[:30], lf)
    truth = np.round(np.clip(stored[30:], 0, 1) * 255) / 255  # the held-out files' stored values
    # a CBM variant that does not choose its response itself (the physics alone) is offered on both
    physics = ["cbm-rti", "cbm-rti@linear", "ptm", "hsh3", "rbf"]
    default = fit_model(inp, "validated", candidates=physics)
    # this smooth stone is one where, at a new light's distance on the dome, rbf and hsh3 win every region
    # (at 0.47 against 0.60 x255 for the choice at one held-out distance): the response's part is checked on
    # the choice at one held-out distance, where CBM wins some
    m = fit_model(inp, "validated", target="captured", candidates=physics) if files_hold == "linear" else default
    v = m.fitted
    cv = v.diagnostics["cv_rmse"]
    decoded = fit_model(inp, "cbm-rti")
    err = rmse(m.render(lh, encoded=True), truth)
    err_decoded = rmse(decoded.render(lh, encoded=True), truth)
    if files_hold == "linear":
        assert v.params["response"] == "stored-as-linear" and "cbm-rti" not in v.parts
        assert isinstance(v.parts["cbm-rti@linear"], StoredAsLinear)
        assert summary_line(m).endswith("; CBM on the stored values taken as linear)")
        assert cv["cbm-rti@linear"] < 0.5 * cv["cbm-rti"]
        assert err < 0.5 * err_decoded
        # the model file records the response; a loaded model renders the same
        back = load_model(save_model(m, tmp_path / "v.cbm"))
        assert isinstance(back.fitted.parts["cbm-rti@linear"], StoredAsLinear)
        np.testing.assert_allclose(back.render(lh, encoded=True), m.render(lh, encoded=True), atol=1e-6)
        assert default.fitted.params["response"] == "stored-as-linear"
        assert rmse(default.render(lh, encoded=True), truth) <= err
    else:
        assert v.params["response"] == "srgb-decoded" and "cbm-rti@linear" not in v.parts
        assert cv["cbm-rti"] < 0.5 * cv["cbm-rti@linear"]
        assert err <= 1.01 * err_decoded


@pytest.mark.parametrize("files_hold", ["linear", "srgb"])
def test_default_plain_cbm_is_the_residual_cbm_with_its_response_chosen_once(files_hold, tmp_path):
    """On plain sRGB-tagged images the default's CBM candidate is cbm-rti-res, offered once: its response is
    chosen for the whole image before the folds, as the kind chooses it fitted alone, so the default's part
    is that fit (bitwise) and predicts the held-out files as well."""
    from cbm.model import linear_to_srgb
    from cbm.models.cbm_residual import ResidualModel

    lf, lh = dome(30), held_lights()
    d, g = stone(np.concatenate([lf, lh]), size=32)
    stored = (d + g) if files_hold == "linear" else linear_to_srgb(d + g)
    inp = _tagged_srgb(stored[:30], lf)
    truth = np.round(np.clip(stored[30:], 0, 1) * 255) / 255
    assert default_candidates(inp) == ["cbm-rti-res", "ptm", "hsh3", "rbf"]
    m = fit_model(inp, "validated", target="captured")
    v = m.fitted
    alone = fit_model(inp, "cbm-rti-res")
    want = "stored" if files_hold == "linear" else "decoded"
    assert alone.fitted.response == want
    assert v.params["response"] == {"stored": "stored-as-linear", "decoded": "srgb-decoded"}[want]
    assert set(v.params["response_loo_rmse"]) == {"stored", "decoded"}
    part = v.parts["cbm-rti-res"]
    assert isinstance(part, ResidualModel) and part.response == want
    for k, a in alone.fitted.arrays().items():
        assert np.array_equal(np.asarray(a), np.asarray(part.arrays()[k])), k
    assert rmse(m.render(lh, encoded=True), truth) <= 1.05 * rmse(alone.render(lh, encoded=True), truth)
    back = load_model(save_model(m, tmp_path / "v.cbm"))
    assert back.fitted.parts["cbm-rti-res"].response == want


def test_linear_inputs_get_one_response():
    lf = dome(12)
    d, g = odd_shadows(lf, size=8)
    assert not any(c.endswith("@linear") for c in default_candidates(make_fit_input(lf, d + g, None)))
    assert not any(c.endswith("@linear") for c in default_candidates(make_fit_input(lf, d, g, encoding="srgb")))


def test_region_errors_and_summary_line_give_the_score_and_the_k_fold_error(odd, mixed):
    # recomputed from the stored per-region arrays: each model over the regions it won, pixel-weighted
    for v in (odd[3], mixed[3].fitted):
        errs = region_errors(v)
        j = v.pixel_choice()
        tiles = np.arange(v.shape[0]) // v.tile, np.arange(v.shape[1]) // v.tile
        for name, (share, score, kfold) in errs.items():
            on = np.ones(j.shape, bool) if name == "validated" else j == v.candidates.index(name)
            want = [float(np.sqrt(np.mean((np.take_along_axis(a, v.choice[..., None].astype(int), 2)[..., 0]
                                           [tiles[0]][:, tiles[1]] ** 2)[on]))) for a in (v.score_rmse(), v.cv_rmse)]
            assert share == pytest.approx(on.mean()) and score == pytest.approx(want[0], rel=1e-5)
            assert kfold == pytest.approx(want[1], rel=1e-5)
        line = summary_line(v)
        whole = errs["validated"]
        if v.params["target"] == "dome":  # the score is not the K-fold error: both are given
            assert whole[1] < whole[2]
            assert line.startswith(f"validated: RMSE x255 at a new light on the dome {255 * whole[1]:.2f}, "
                                   f"K-fold {255 * whole[2]:.2f} (")
        else:
            assert line.startswith(f"validated: RMSE x255 at a held-out captured light {255 * whole[2]:.2f} (")
        for name in v.won():
            assert f"{name} {255 * errs[name][1 if v.params['target'] == 'dome' else 2]:.2f}" in line
