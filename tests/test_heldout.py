"""The evaluation core (cbm.heldout): named light protocols and the fit -> render -> compare loop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.errors import InputError
from cbm.heldout import PROTOCOLS, Case, LightSplit, holdout_indices, light_split, protocol, run, scene_case, score
from cbm.lights import MIN_SEPARATION_DEG, random_dome

# name -> (fit lights, held-out lights, fit elevation band, held-out elevation band), as documented
DOCUMENTED = {
    "dome30+8random": (30, 8, (15.0, 85.0), (20.0, 75.0)),
    "rings": (30, 10, (15.0, 90.0), (22.0, 60.0)),
    "random-dome": (30, 10, (12.0, 88.0), (18.0, 80.0)),
    "dome12+4random": (12, 4, (15.0, 85.0), (20.0, 75.0)),
    "dome30+8random@45-45": (30, 8, (45.0, 45.0), (20.0, 75.0)),
}


def _elevations(l: np.ndarray) -> np.ndarray:
    return np.degrees(np.arcsin(np.clip(l[:, 2], -1.0, 1.0)))


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_each_protocol_gives_its_documented_lights(name):
    n_fit, n_held, (f0, f1), (h0, h1) = DOCUMENTED[name]
    s = light_split(name, seed=3)
    assert s.fit.shape == (n_fit, 3) and s.held.shape == (n_held, 3)
    assert (protocol(name).n_fit, protocol(name).n_held) == (n_fit, n_held)
    np.testing.assert_allclose(np.linalg.norm(s.fit, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(s.held, axis=1), 1.0, atol=1e-12)
    ef, eh = _elevations(s.fit), _elevations(s.held)
    assert f0 - 1e-6 <= ef.min() and ef.max() <= f1 + 1e-6, ef
    assert h0 - 1e-6 <= eh.min() and eh.max() <= h1 + 1e-6, eh


def test_the_named_protocols_are_the_three_documented_ones():
    assert list(PROTOCOLS) == ["dome30+8random", "rings", "random-dome"]


def test_rings_are_on_their_rings_and_the_zenith():
    s = light_split("rings")
    el = np.round(_elevations(s.fit), 6)
    assert sorted(set(el)) == [15.0, 30.0, 50.0, 70.0, 90.0]
    assert [int((el == e).sum()) for e in (15.0, 30.0, 50.0, 70.0, 90.0)] == [8, 8, 8, 5, 1]
    az = np.degrees(np.arctan2(s.held[:, 1], s.held[:, 0])) % 360
    np.testing.assert_allclose(sorted(az), sorted([11, 101, 191, 281, 34, 154, 274, 67.5, 187.5, 307.5]), atol=1e-9)


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_protocols_are_deterministic_for_a_seed_and_fit_and_held_out_are_disjoint(name):
    for seed in range(12):
        a, b = light_split(name, seed), light_split(name, seed)
        np.testing.assert_array_equal(a.fit, b.fit)
        np.testing.assert_array_equal(a.held, b.held)
        closest = np.degrees(np.arccos(np.clip((a.fit @ a.held.T).max(), -1, 1)))
        assert closest >= MIN_SEPARATION_DEG, (seed, closest)


def test_the_seed_moves_the_random_lights_only():
    d0, d1 = light_split("dome30+8random", 0), light_split("dome30+8random", 1)
    np.testing.assert_array_equal(d0.fit, d1.fit)  # the dome is the capture's, fixed
    assert not np.allclose(d0.held, d1.held)
    r0, r1 = light_split("random-dome", 0), light_split("random-dome", 1)
    assert not np.allclose(r0.fit, r1.fit) and not np.allclose(r0.held, r1.held)
    np.testing.assert_array_equal(light_split("rings", 0).held, light_split("rings", 5).held)


def test_a_held_out_draw_too_close_to_a_fit_light_is_redrawn_and_the_others_stay():
    free = random_dome(6, seed=9)
    fit = np.vstack([free[2], [0.0, 0.0, 1.0]])  # the third draw is a fit light
    held = random_dome(6, seed=9, avoid=fit)
    keep = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(held[keep], free[keep])
    assert np.degrees(np.arccos(np.clip(held[2] @ free[2], -1, 1))) >= MIN_SEPARATION_DEG


@pytest.mark.parametrize("bad", ["dome", "rings2", "dome0+8random", "dome30+8random@50-40", "Rings"])
def test_an_unknown_protocol_is_an_input_error_naming_the_known_ones(bad):
    with pytest.raises(InputError, match="dome30\\+8random, rings, random-dome"):
        light_split(bad)


def test_holdout_indices_of_a_captured_light_set():
    keep, held = holdout_indices(20, 5)
    assert list(held) == [2, 7, 12, 17] and len(keep) == 16 and not set(keep) & set(held)
    keep, held = holdout_indices(6, 5)
    assert list(held) == [3] and list(keep) == [0, 1, 2, 4, 5]


def test_score_is_the_rmse_over_pixels_channels_and_lights_computed_by_hand():
    lights = np.array([[0.0, 0.0, 1.0]])
    truth = np.zeros((1, 2, 2, 1), np.float32)
    fit = make_fit_input(lights, truth)
    case = Case("tiny", fit, lights, truth)
    pred = np.array([0.1, 0.2, 0.0, 0.0], np.float32).reshape(1, 2, 2, 1)
    assert score(pred, case)["rmse"] == pytest.approx(np.sqrt((0.01 + 0.04) / 4), rel=1e-6)
    # renders are divided by the case's scale before comparing (exposure gain)
    assert score(pred, replace(case, scale=2.0))["rmse"] == pytest.approx(np.sqrt((0.0025 + 0.01) / 4), rel=1e-6)


class _PlaneScene:
    """A 3 x 4 scene whose direct is linear in the light's (lu, lv) and whose global is constant: PTM's
    biquadratic holds it exactly. The left column is always in shadow."""

    def __init__(self) -> None:
        yy, xx = np.mgrid[:3, :4].astype(np.float32)
        self.a = (0.2 + 0.05 * xx)[..., None] * np.array([1.0, 0.8, 0.6], np.float32)
        self.b = (0.1 + 0.02 * yy)[..., None] * np.ones(3, np.float32)

    def direct(self, l: np.ndarray) -> np.ndarray:
        return (self.a * (1.0 + 0.5 * l[0]) + self.b * l[1]).astype(np.float32)

    def global_(self, l: np.ndarray) -> np.ndarray:
        return np.full((3, 4, 3), 0.05, np.float32)

    def visibility(self, l: np.ndarray) -> np.ndarray:
        v = np.ones((3, 4), np.float32)
        v[:, 0] = 0.0
        return v


def test_scene_case_holds_the_truth_at_the_held_out_lights():
    sc = _PlaneScene()
    s = light_split("dome30+8random", 0)
    case = scene_case(sc, s, name="plane")
    assert case.fit.n_lights == 30 and case.truth.shape == (8, 3, 4, 3) and case.info["protocol"] == "dome30+8random"
    l = s.held[5]
    np.testing.assert_allclose(case.truth[5, 2, 3], sc.a[2, 3] * (1 + 0.5 * l[0]) + sc.b[2, 3] * l[1] + 0.05,
                               rtol=1e-6)
    assert case.shadow is not None and case.shadow[:, :, 0].all() and not case.shadow[:, :, 1:].any()


def test_run_fits_renders_the_held_out_lights_and_compares():
    case = scene_case(_PlaneScene(), light_split("rings"), name="plane")
    done = run(case, "ptm")
    assert done.pred.shape == case.truth.shape and done.fit_s > 0 and len(done.fit_times) == 1
    assert done.metrics["rmse"] < 1e-5  # PTM holds this scene exactly: the held-out truth is met
    assert done.metrics["shadow_rmse"] < 1e-5
    # at twice the exposure the error is half the truth, computed by hand
    half = run(replace(case, scale=2.0), "ptm").metrics["rmse"]
    assert half == pytest.approx(0.5 * float(np.sqrt(np.mean(case.truth.astype(np.float64) ** 2))), rel=1e-4)


def test_run_renders_at_the_held_out_lights_not_the_fit_ones():
    s = light_split("rings")
    case = scene_case(_PlaneScene(), s, name="plane")
    swapped = replace(case, held_dirs=LightSplit("x", 0, s.fit, s.fit[:10]).held)
    assert run(swapped, "ptm").metrics["rmse"] > 1e-3  # the truth was taken at other lights


def test_cbm_bench_unknown_protocol_is_a_one_line_error(tmp_path, capsys):
    from cbm.cli import main

    assert main(["bench", "--quick", "--no-stability", "--models", "ptm", "--protocol", "domes",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown light protocol 'domes'" in err[0]
