"""Stability at the breakdown points the sweeps of `cbm bench` found: fallbacks recorded, masks used, never NaN,
never an exception (cbm.benchmark records a model's exception instead of raising it: these tests fail on it)."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import benchmark as bm
from cbm.commands.bench import SimSource
from cbm.data import make_fit_input

SRC = SimSource()
SIZE = 24


def _run(ds: bm.Dataset, kinds: list[str]) -> dict[str, dict]:
    rows = {k: bm.run_method(k, ds, repeats=1) for k in kinds}
    for k, r in rows.items():
        assert "error" not in r, f"{k}: {r.get('error')}"
        assert r["nonfinite"] is False, k
        assert r["rmse"] is not None and np.isfinite(r["rmse"]), k
    return rows


def test_single_ring_makes_ptm_and_hsh_fall_back_on_every_pixel_and_cbm_still_extrapolates():
    ds = bm.SWEEPS["elevation"].build(SRC, (45.0, 45.0), SIZE, 0)
    assert np.allclose(ds.fit.light_dirs[:, 2], np.sin(np.radians(45.0)))
    rows = _run(ds, ["ptm", "ptm-lrgb", "hsh3", "rbf", "cbm", "auto"])
    for k in ("ptm", "ptm-lrgb", "hsh3"):
        assert f"fallback_pixels.azimuthal={SIZE * SIZE}" in rows[k]["fallbacks"], rows[k]["fallbacks"]
    # the components' physics (cosine-law base) extrapolates off the ring; the polynomial fallbacks cannot
    assert rows["cbm"]["rmse"] < 0.2 * rows["ptm"]["rmse"]
    assert rows["auto"]["rmse"] < 0.2 * rows["ptm"]["rmse"]


def test_single_ring_is_recorded_in_the_cbm_diagnostics():
    from cbm.fit import fit

    ds = bm.SWEEPS["elevation"].build(SRC, (45.0, 45.0), 16, 0)
    m = fit(ds.fit, "cbm")
    assert m.meta()["diagnostics"]["physical"].get("global_rank_deficient") is True  # its physical part's


def test_six_lights_breakdown_of_hsh3_is_its_order2_fallback_on_every_pixel():
    ds = bm.SWEEPS["lights"].build(SRC, 6, SIZE, 0)
    rows = _run(ds, ["ptm", "hsh3", "auto"])
    assert f"fallback_pixels.order2={SIZE * SIZE}" in rows["hsh3"]["fallbacks"]
    assert "fallback" not in rows["ptm"]["fallbacks"]  # exactly determined: PTM keeps its 6 terms


def test_fewer_lights_than_coefficients_fall_back_and_stay_finite():
    ds = bm.SWEEPS["lights"].build(SRC, 4, SIZE, 0)
    assert ds.fit.n_lights == 4  # fewer than PTM's 6 and HSH3's 9 terms per channel
    rows = _run(ds, ["ptm", "hsh3", "rbf", "cbm", "auto"])
    assert f"fallback_pixels.linear={SIZE * SIZE}" in rows["ptm"]["fallbacks"]
    assert f"fallback_pixels.order2={SIZE * SIZE}" in rows["hsh3"]["fallbacks"]
    assert "global_rank_deficient=1" in rows["cbm"]["fallbacks"]


def test_saturated_samples_are_masked_and_the_mask_is_what_keeps_ptm_sane():
    ds = bm.SWEEPS["saturation"].build(SRC, 4.0, SIZE, 0)
    frac = ds.info["saturated_fraction"]
    assert 0.02 < frac < 0.9
    assert ds.fit.valid is not None and abs((~ds.fit.valid).mean() - frac) < 1e-9
    assert ds.fit.total().max() <= 1.0 + 1e-6  # clipped like a camera
    rows = _run(ds, ["ptm", "hsh3", "rbf", "cbm", "auto"])
    # the same clipped data taken at face value (no mask): the fit bends to the clipped plateau
    unmasked = bm.Dataset(ds.name, make_fit_input(ds.fit.light_dirs, ds.fit.direct, ds.fit.global_), ds.held_dirs,
                          ds.truth, ds.shadow, scale=ds.scale)
    naive = bm.run_method("hsh3", unmasked, repeats=1)
    assert rows["hsh3"]["rmse"] < naive["rmse"]


def test_saturate_clips_and_marks_exactly_the_clipped_samples():
    l = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    d = np.full((2, 2, 2, 3), 0.3, np.float32)
    d[0, 0, 0] = 0.45
    g = np.full_like(d, 0.05)
    out, frac = bm.saturate(make_fit_input(l, d, g), 2.0)
    assert out.valid is not None and (~out.valid).sum() == 1 and not out.valid[0, 0, 0]
    assert frac == pytest.approx(1 / 8)
    np.testing.assert_allclose(out.total()[0, 0, 0], 1.0, rtol=1e-6)
    np.testing.assert_allclose(out.total()[1], 0.7, rtol=1e-6)


@pytest.mark.parametrize("name", list(bm.SWEEPS))
def test_every_sweep_condition_runs_without_exception_or_nan(name):
    rows = bm.run_sweep(bm.SWEEPS[name], SRC, ["ptm", "hsh3", "cbm", "auto"], 16, quick=True)
    assert len(rows) == 2 * 4
    for r in rows:
        assert "error" not in r, f"{r['kind']} at {r['condition']}: {r.get('error')}"
        assert r["nonfinite"] is False and np.isfinite(r["rmse"])


def test_breakdown_is_the_first_condition_past_twice_the_benign_error():
    rows = [{"kind": "m", "condition": str(c), "rmse": e} for c, e in
            [(0, 0.01), (1, 0.015), (2, 0.025), (3, 0.5)]]
    b = bm.breakdown(rows, "m")
    assert b is not None and b["condition"] == "2"
    tiny = [{"kind": "m", "condition": str(c), "rmse": e} for c, e in [(0, 1e-5), (1, 1e-3), (2, 0.01)]]
    assert bm.breakdown(tiny, "m")["condition"] == "2"  # below 1/255 is no breakdown
    failing = [{"kind": "m", "condition": "0", "rmse": 0.01}, {"kind": "m", "condition": "1", "rmse": None}]
    assert bm.breakdown(failing, "m")["condition"] == "1"
    assert bm.breakdown(rows[:2], "m") is None


def test_strong_saturation_breakdown_records_fallbacks_where_the_mask_leaves_too_few_samples():
    ds = bm.SWEEPS["saturation"].build(SRC, 6.0, SIZE, 0)
    rows = _run(ds, ["ptm", "hsh3", "cbm", "auto"])
    for k in ("ptm", "hsh3"):
        assert "fallback_pixels.azimuthal=" in rows[k]["fallbacks"], rows[k]["fallbacks"]
    assert rows["cbm"]["rmse"] < rows["ptm"]["rmse"] and rows["auto"]["rmse"] < rows["ptm"]["rmse"]


def test_projector_blur_breakdown_is_flagged_by_the_separation():
    sharp = bm.SWEEPS["blur"].build(SRC, 0.6, SIZE, 0)
    blurred = bm.SWEEPS["blur"].build(SRC, 2.0, SIZE, 0)  # where cbm and auto break down
    assert "blur" not in sharp.info["separation_warnings"]
    assert "blur" in blurred.info["separation_warnings"].split(",")
    _run(blurred, ["cbm", "auto"])
