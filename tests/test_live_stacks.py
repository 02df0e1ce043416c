"""LiveFitter keeps each separation in its slot of the fit's stacks as it arrives: the FitInput after the last
frame is the stacked separations', without stacking them then."""

from __future__ import annotations

import numpy as np

from cbm.io.session_components import SeparatedSession
from cbm.lights import directions, hemisphere
from cbm.separation import Separation
from rig.fitting import LiveFitter


def _sep(rng: np.random.Generator, shape: tuple[int, int] = (5, 4)) -> Separation:
    return Separation(direct=rng.random((*shape, 3), dtype=np.float32),
                      global_=rng.random((*shape, 3), dtype=np.float32), valid=rng.random(shape) > 0.2,
                      reasons=rng.integers(0, 4, shape).astype(np.uint8), warnings=())


def test_stacks_filled_out_of_order_are_the_stacked_separations() -> None:
    rng = np.random.default_rng(0)
    dirs = {f"p{i}": d for i, d in enumerate(directions(hemisphere(5)))}
    fitter = LiveFitter(dirs, ["c0"])
    seps = {n: _sep(rng) for n in dirs}
    kept = {n: fitter._keep(n, seps[n]) for n in reversed(list(dirs))}  # arrival order is not plan order
    for n in dirs:
        np.testing.assert_array_equal(kept[n].direct, seps[n].direct)
    ss = SeparatedSession(np.asarray(list(dirs.values())), list(dirs), [kept[n] for n in dirs])
    got, want = fitter._fit_input(ss), ss.fit_input()
    assert got.direct is fitter._stacks["direct"]  # no copy after the last frame
    for k in ("direct", "global_", "valid", "reasons"):
        np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
    assert got.names == want.names and got.separated


def test_missing_or_odd_positions_fall_back_to_stacking() -> None:
    rng = np.random.default_rng(1)
    dirs = {f"p{i}": d for i, d in enumerate(directions(hemisphere(4)))}
    fitter = LiveFitter(dirs, ["c0"])
    kept = [fitter._keep(n, _sep(rng)) for n in list(dirs)[:3]]
    odd = fitter._keep("p3", _sep(rng, (6, 4)))  # another shape: kept as it is
    assert odd.direct.shape == (6, 4, 3)
    ss = SeparatedSession(np.asarray(list(dirs.values()))[:3], list(dirs)[:3], kept)
    got = fitter._fit_input(ss)  # not every planned position: stacked now
    np.testing.assert_array_equal(got.direct, ss.fit_input().direct)
    assert got.direct is not fitter._stacks["direct"]


def test_live_ptm_and_hsh_are_the_fit_of_the_stacks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """With ptm/hsh (default options) each separation is also summed into the model as it is kept; after the
    last one finish() writes the model `fit` makes of the stacks: the pixels with an invalid sample solved
    apart (fallback levels included), the others from the sums (to float32 rounding)."""
    from concurrent.futures import Future

    from cbm.fit import fit
    from cbm.io.modelfile import load_model

    dirs = {f"p{i}": d for i, d in enumerate(directions(hemisphere(12)))}
    for kind in ("ptm", "hsh3"):
        rng = np.random.default_rng(2)
        fitter = LiveFitter(dirs, ["c0"], model=kind)
        assert fitter._live is not None
        seps = {n: _sep(rng, (9, 7)) for n in dirs}
        for n in seps:
            seps[n].valid[...] = True
        seps["p0"].valid[:2] = False  # pixels with an invalid sample: weighted solves
        seps["p3"].valid[:2, :3] = False
        for n in reversed(list(dirs)):  # arrival order is not plan order
            f: Future[Separation] = Future()
            f.set_result(fitter._keep(n, seps[n]))
            fitter._futures[n] = f
        ss = SeparatedSession(np.asarray(list(dirs.values())), list(dirs), [seps[n] for n in dirs])
        want = fit(ss.fit_input(), kind)
        summary = fitter.finish(list(dirs), tmp_path / f"{kind}.cbm", 0.0)
        got = load_model(tmp_path / f"{kind}.cbm", mmap=False)
        assert got.info["live_accumulated"] is True and summary["model_kind"] == kind
        g = got.fitted
        assert np.abs(g.coef - want.coef).max() <= 2e-6 * np.abs(want.coef).max()
        np.testing.assert_array_equal(g.level, want.level)
        assert (g.level[2:] == 0).all() and g.params == want.params and g.diagnostics == want.diagnostics
        np.testing.assert_array_equal(got.light_dirs, ss.light_dirs)
