"""Tiled fits: bounded memory, results that do not depend on the tile size, and agreement with the
whole-image fit. The height-field CBM variants integrate one height field before tiling (``prepare_cbm``),
so a tile sees shadows cast from beyond its rows."""

from __future__ import annotations

import dataclasses
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from cbm import models
from cbm.data import make_fit_input
from cbm.direct_base import parallel_map
from cbm.fit import fit, tile_rows
from cbm.heldout import light_split
from cbm.shadows import tan_horizon


def light(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


FIT = light_split("rings").fit
HELD = np.array([light(a, e) for a, e in ((11, 22), (101, 22), (191, 22), (34, 40), (154, 40), (67, 60))])


def scene_input(name: str, size: int, seed: int = 0, separated: bool = True):
    from cbm.synth.scene import make_scene

    s = make_scene(name, size=(size, size), seed=seed)
    d = np.stack([s.direct(x) for x in FIT])
    g = np.stack([s.global_(x) for x in FIT])
    inp = make_fit_input(FIT, d, g) if separated else make_fit_input(FIT, d + g)
    return inp, np.stack([s.full(x) for x in HELD])


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def test_tan_horizon_rows_are_those_of_the_whole_field():
    rng = np.random.default_rng(3)
    h = rng.normal(size=(41, 37)).cumsum(0).cumsum(1).astype(np.float32) * 0.05
    for az in (0.2, 1.9, 3.5, 5.0):
        full = tan_horizon(h, az)
        assert np.array_equal(tan_horizon(h, az, rows=slice(9, 30)), full[9:30])
        rows = np.array([0, 4, 5, 22, 40])
        assert np.array_equal(tan_horizon(h, az, rows=rows), full[rows])
    assert tan_horizon(h, 1.0, rows=slice(5, 5)).shape == (0, 37)


def test_nested_parallel_map_runs_serially_and_reports_progress_in_order():
    seen: list[tuple[int, int]] = []
    inner_threads: list[set[int]] = []

    def outer(i: int) -> int:
        ids: set[int] = set()

        def inner(j: int) -> int:
            ids.add(threading.get_ident())
            return i * 10 + j

        out = parallel_map(inner, list(range(4)))
        inner_threads.append(ids)
        return sum(out)

    res = parallel_map(outer, list(range(5)), progress=lambda d, t: seen.append((d, t)))
    assert res == [sum(i * 10 + j for j in range(4)) for i in range(5)]
    assert seen == [(k, 5) for k in range(1, 6)]
    assert all(len(ids) == 1 for ids in inner_threads)  # each item's inner map ran on its own thread only


def test_tile_rows_balance_the_cpus_within_the_budget(monkeypatch):
    import cbm.fit as fit_mod

    monkeypatch.setattr(fit_mod, "available_cpus", lambda: 2)
    assert tile_rows(1 << 20, 100, 50) >= 50  # one tile
    r = tile_rows(170 * 384, 384, 384)  # 3 bands of 170 rows would leave a CPU idle: 4 of 96
    assert r == 96 and r * 384 <= 170 * 384
    assert tile_rows(1, 100, 7) == 1
    # a wide image: bands high enough that context rows are a small part of the work would be 54 x 6000 px;
    # the window (rows + 2 x 3 context rows) stays within 2 tiles' pixels instead, whatever the width
    for w, h in ((6000, 4000), (5657, 4243), (10000, 7500)):
        r = tile_rows(1 << 16, w, h, halo=3)
        assert r >= (1 << 16) // w and (r + 6) * w <= 2 * (1 << 16), (w, r)
    assert tile_rows(1 << 16, 6000, 4000, halo=3) == 15
    assert tile_rows(1 << 16, 2400, 1800, halo=3) == 48  # up to ~2400 px wide the 48-row floor holds
    assert tile_rows(1 << 16, 60000, 100, halo=3) == 1  # wider than the budget: one row and its context
    assert tile_rows(1 << 16, 1000, 120, halo=3) == 60  # 2 equal bands (the 48-row floor holds)
    assert tile_rows(48 * 100, 100, 144, halo=3) == 48  # balancing to 4 bands of 36 would break the floor


@pytest.fixture
def thin_bands(monkeypatch):
    """Let small test images be cut into bands only a few rows high (the product keeps bands >= 16 x their
    context rows)."""
    import cbm.fit as fit_mod

    monkeypatch.setattr(fit_mod, "MIN_ROWS_PER_HALO", 1)


@pytest.mark.parametrize("kind,separated", [("cbm-height", True), ("cbm-rti", False), ("cbm-logistic", True)])
def test_tiled_fit_does_not_depend_on_the_tile_and_matches_the_whole_image_fit(kind, separated, thin_bands):
    inp, truth = scene_input("stone", 48, seed=1, separated=separated)
    whole = fit(inp, kind, tile_pixels=1 << 30)
    totals: list[int] = []
    a = fit(inp, kind, tile_pixels=48 * 9, progress=lambda d, t: totals.append(t))
    assert totals[-1] >= 4  # it was tiled (bands of 9 rows + prepare's)
    b = fit(inp, kind, tile_pixels=48 * 14)
    ra, rb, rw = a.render(HELD), b.render(HELD), whole.render(HELD)
    assert np.isfinite(ra).all()
    # the same image-wide state, tiles of other sizes: the same model (up to float summation order)
    assert np.max(np.abs(ra - rb)) < 1e-4
    # image-wide scalars from a sparse sample instead of every pixel: nearly the whole-image fit
    assert abs(rmse(ra, truth) - rmse(rw, truth)) < 0.03 * rmse(rw, truth)
    assert rmse(ra, rw) < 0.25 * rmse(rw, truth)
    if kind != "cbm-logistic":  # one height field, stitched from the tiles, as large as the image
        assert a.arrays()["shadow.height"].shape == (48, 48)
        assert np.allclose(a.arrays()["shadow.height"], b.arrays()["shadow.height"], atol=1e-5)


def test_tiled_height_field_sees_shadows_cast_across_tile_borders(thin_bands):
    from cbm.synth.scene import make_scene

    s = make_scene("cloth", size=(48, 48), seed=2)
    d = np.stack([s.direct(x) for x in FIT])
    inp = make_fit_input(FIT, d, np.stack([s.global_(x) for x in FIT]))
    # low lights from up and down the image: long shadows cast across the row bands
    low = np.array([light(a, e) for a, e in ((90, 12), (270, 12), (80, 18), (260, 18), (100, 25), (280, 25))])
    vis = np.stack([s.visibility(x) for x in low])
    whole = fit(inp, "cbm-phys", tile_pixels=1 << 30).shadow_mask(low)
    tiled = fit(inp, "cbm-phys", tile_pixels=48 * 6).shadow_mask(low)  # 8 bands of 6 rows
    # each band fitted alone, with no context beyond its rows: shadows cast across the borders are lost
    alone = np.concatenate([fit(inp.rows(r, r + 6), "cbm-phys", tile_pixels=1 << 30).shadow_mask(low)
                            for r in range(0, 48, 6)], axis=1)
    err_whole, err_tiled, err_alone = (float(np.abs(m - vis).mean()) for m in (whole, tiled, alone))
    assert err_tiled < 1.1 * err_whole + 0.005, (err_tiled, err_whole)
    assert err_alone > 2.0 * err_tiled, (err_alone, err_tiled)


def test_tiled_cbm_memory_is_bounded_by_the_tile_not_the_image(monkeypatch):
    import cbm.direct_base
    from cbm.synth.scene import make_scene

    # one tile at a time: with two in flight the traced peak depended on how the threads interleaved (a
    # full-suite run once saw 12.4 MB of growth where the bound is 6.6; alone it passed), and the claim is
    # about what one tile holds
    monkeypatch.setattr(cbm.direct_base, "available_cpus", lambda: 1)

    peaks, inputs = [], []
    for rows in (96, 288):  # the same width, 3x the rows: the same tiles, three times as many
        s = make_scene("cloth", size=(rows, 96), seed=0)  # (H, W)
        d = np.stack([s.direct(x) for x in FIT])
        assert d.shape[1:3] == (rows, 96)
        inp = make_fit_input(FIT, d, np.stack([s.global_(x) for x in FIT]))
        tracemalloc.start()
        fit(inp, "cbm-phys", tile_pixels=96 * 48)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        inputs.append(inp.direct.nbytes + inp.global_.nbytes)
    # the input grows by two inputs; the fit's working memory only by its per-pixel state (the model, 2 x N
    # bits of labels, a height field), a fraction of that: the sample the image-wide scalars are recorded
    # on and the tiles at work do not grow with the image
    assert peaks[1] - peaks[0] < 0.5 * (inputs[1] - inputs[0]), (peaks, inputs)
    assert peaks[1] < 1.5 * inputs[1], (peaks, inputs)


def test_halo_depends_on_the_options():
    spec = models.get("cbm")
    assert spec.halo_for({}) == 3
    assert spec.halo_for({"spec_fill": True}) == 7
    assert models.get("cbm-paper-interp").halo_for({}) == 16


def test_rows_and_strided_views_carry_their_place():
    inp, _ = scene_input("matte", 24)
    band = inp.rows(5, 12).rows(2, 4)
    assert band.row0 == 7 and band.shape[:2] == (2, 24)
    assert np.array_equal(band.direct, inp.direct[:, 7:9])
    assert band.with_components(band.direct, None).row0 == 7 and band.as_image().row0 == 7
    s = inp.strided(5)
    assert s.shape[:2] == (5, 5) and s.row0 == 0 and np.array_equal(s.direct, inp.direct[:, ::5, ::5])


def test_progress_covers_prepare_and_tiles_and_ends_complete():
    inp, _ = scene_input("stone", 100)
    seen: list[tuple[int, int]] = []
    fit(inp, "cbm-phys", tile_pixels=100 * 10, progress=lambda d, t: seen.append((d, t)))  # bands of >= 48 rows
    assert seen[-1][0] == seen[-1][1]  # ends at 100%
    fractions = [d / t for d, t in seen]
    assert fractions == sorted(fractions) and len(seen) >= 4  # never goes back; prepare's tiles count too
    assert any(f <= 0.5 for f in fractions[:-1])
    seen.clear()
    fit(inp, "ptm", tile_pixels=100 * 10, progress=lambda d, t: seen.append((d, t)))
    # no prepare step: one call per tile, all on one scale
    assert [d for d, _ in seen] == list(range(1, len(seen) + 1)) and {t for _, t in seen} == {len(seen)}


def test_tiled_diagnostics_count_each_pixel_once(thin_bands):
    inp, _ = scene_input("glossy", 48, seed=0)
    whole = fit(inp, "cbm-phys", tile_pixels=1 << 30).meta()["diagnostics"]
    tiled = fit(inp, "cbm-phys", tile_pixels=48 * 8).meta()["diagnostics"]  # 6 bands, 3 context rows each side
    assert whole["specular_pixels"] > 500
    # tiles overlap by their context rows; their counts must not (sampled scalars may move a few pixels)
    assert abs(tiled["specular_pixels"] - whole["specular_pixels"]) <= 0.03 * whole["specular_pixels"]


@pytest.mark.parametrize("kind", ["cbm", "cbm-phys", "cbm-rti", "cbm-logistic", "cbm-paper-class"])
@pytest.mark.parametrize("lights", ["ring", "few", "hemisphere"])
def test_degenerate_inputs_tiled_never_nan_and_counted_once(kind, lights, thin_bands):
    from test_cbm_model import _degenerate, fit_set, held_out
    from test_cbm_model import light as light_dir

    l = {"ring": np.array([light_dir(a, 35) for a in range(0, 360, 30)]),
         "few": np.array([light_dir(0, 40), light_dir(120, 60), light_dir(240, 30), light_dir(60, 80)]),
         "hemisphere": fit_set()}[lights]
    inp = _degenerate(l)  # 8 x 8: always dark, saturated, flat and half-masked pixels, zero global
    totals: list[int] = []
    m = fit(inp, kind, tile_pixels=8 * 2, progress=lambda d, t: totals.append(t))
    assert totals[-1] >= 3  # bands of 2-3 rows
    out = m.render(np.vstack([held_out(), light_dir(0, 90), light_dir(45, 5)]))
    assert np.isfinite(out).all()
    diag = m.meta()["diagnostics"]
    diag = diag.get("physical", diag)  # `cbm`: its physical part's
    assert diag["global_zero"] == 64  # every pixel once, whatever the bands' context rows
    np.testing.assert_allclose(out[:, 0, 0], 0.0, atol=1e-6)  # never lit stays dark


def test_stitcher_joins_tiles_in_any_order_as_stitch_does():
    from cbm.fit import Stitcher, TilePlan, stitch

    inp, _ = scene_input("stone", 40, seed=3, separated=False)
    plan = TilePlan.of(models.get("ptm"), {}, (40, 40), 40 * 7)
    assert len(plan.windows) >= 4
    tiles = [models.get("ptm").fit(inp.rows(a0, a1)) for a0, a1, _, _ in plan.windows]
    want = stitch(tiles, plan.crops, (40, 40)).arrays()
    st = Stitcher(plan.crops, (40, 40))
    for i in reversed(range(len(tiles))):  # as a cluster's tasks may complete
        st.add(i, tiles[i])
    got = st.result().arrays()
    assert sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want)
    # PTM is per pixel: the joined rows are the whole image's (up to BLAS blocking)
    assert np.allclose(got["coef"], fit(inp, "ptm", tile_pixels=1 << 30).arrays()["coef"], rtol=1e-5, atol=1e-6)
    part = Stitcher(plan.crops, (40, 40))
    part.add(0, tiles[0])
    with pytest.raises(ValueError, match="not added"):
        part.result()


@pytest.mark.parametrize("kind", ["ptm", "cbm-rti-res"])
def test_a_staged_fit_writes_the_model_into_its_folder_as_the_tiles_complete(tmp_path, kind):
    """``fit(staged=)``: the tiles' rows go straight into the model folder's files (as a Dask fit's workers
    write them), the model equals the one held in memory, and saving it keeps those files in place."""
    import os

    from cbm.fit import fit_model
    from cbm.io.modelfile import load_model, save_model, staging_folder

    size, tile = (48, 600) if kind == "ptm" else (96, 2000)  # cbm tiles carry context rows: larger ones
    inp, _ = scene_input("stone", size, separated=False)
    out = tmp_path / "m.cbm"
    staged = staging_folder(out)
    held = fit_model(inp, kind, tile_pixels=tile)
    model = fit_model(inp, kind, tile_pixels=tile, staged=staged)
    assert "staged" not in model.info["fit_options"]
    maps = {k: a for k, a in model.fitted.arrays().items() if isinstance(a, np.memmap)}
    assert maps, "a tiled fit's per-pixel arrays are files in the staging folder"
    assert all(os.path.dirname(a.filename) == str(staged) for a in maps.values())
    inodes = {os.path.basename(a.filename): os.stat(a.filename).st_ino for a in maps.values()}
    save_model(model, out, staged=staged)
    assert not staged.exists()
    assert {fn: os.stat(out / fn).st_ino for fn in inodes} == inodes  # kept in place, not copied
    a, b = held.fitted.arrays(), load_model(out).fitted.arrays()
    assert sorted(a) == sorted(b) and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)
    assert np.array_equal(load_model(out).render(HELD), held.render(HELD))


def test_an_input_with_every_sample_invalid_is_a_one_line_error_not_a_black_model():
    """At a projector black level near 1 the separation marks every sample invalid: `cbm` on the split says
    so (naming the reason) instead of fitting a model that renders black; a model of the sum still fits
    where the sum is usable (low contrast concerns the split alone)."""
    from cbm.errors import InputError
    from cbm.separation import REASON_LOW_CONTRAST

    inp, _ = scene_input("stone", 24)
    n, h, w, _c = inp.direct.shape
    bad = dataclasses.replace(inp, valid=np.zeros((n, h, w), bool),
                              reasons=np.full((n, h, w), REASON_LOW_CONTRAST, np.uint8))
    with pytest.raises(InputError, match=r"every sample is marked invalid \(low_contrast\): nothing to fit "
                                         r"cbm-phys to; .*black level") as e:
        fit(bad, "cbm-phys")
    assert "\n" not in str(e.value)
    m = fit(bad, "ptm")  # the sum is usable: low contrast only spoils the split
    assert np.isfinite(m.render(HELD)).all() and m.render(HELD).max() > 0.05
    plain = dataclasses.replace(inp.as_image(), valid=np.zeros((n, h, w), bool))
    with pytest.raises(InputError, match="nothing to fit ptm to$"):
        fit(plain, "ptm")


def test_the_staging_folder_of_a_killed_fit_is_removed_by_the_next_one(tmp_path):
    """A fit killed by SIGKILL (or the OOM killer) cannot remove its staging folder, which holds the model's
    arrays as the tiles complete (10 GB for `cbm` at 24 MP): the next staging folder for the same model
    removes it. A running writer's folder and another host's are kept."""
    import signal
    import subprocess
    import sys

    from cbm.io.modelfile import remove_stale_staging, staging_folder

    out = tmp_path / "m.cbm"
    code = ("import sys, time; from cbm.io.modelfile import staging_folder; p = staging_folder(sys.argv[1]); "
            "(p / 'coef.npy').write_bytes(bytes(4096)); print(p, flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    killed = Path(proc.stdout.readline().strip())
    assert killed.is_dir() and killed.name.startswith(".m.cbm.") and f"-{proc.pid}." in killed.name
    assert remove_stale_staging(out) == []  # its writer still runs
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    other_host = tmp_path / ".m.cbm.elsewhere-1.abc123"
    other_host.mkdir()
    unrelated = tmp_path / ".m.cbm2.x-1.abc123"
    unrelated.mkdir()
    mine = staging_folder(out)  # this process's: alive
    assert not killed.exists()
    assert mine.is_dir() and other_host.is_dir() and unrelated.is_dir()
    assert remove_stale_staging(out) == []


# --- a large plain .lp of TIFFs: read band by band, never whole -------------------------------------------
def _tiff_lp(folder: Path, suffix: str = ".tif", size: tuple[int, int] = (160, 32), n: int = 12) -> Path:
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp
    from cbm.synth.scene import make_scene

    folder.mkdir(parents=True, exist_ok=True)
    s = make_scene("glossy", size=size, seed=1)
    dirs = FIT[:n]
    names = [f"img{i:02d}{suffix}" for i in range(n)]
    for name, x in zip(names, dirs, strict=True):
        img = np.clip(1.8 * (s.direct(x) + s.global_(x)), 0, 1)  # > 1 saturates: a mask to read per band too
        write_image(folder / name, np.round(img * 65535).astype(np.uint16), fsync=False, verify=False)
    write_lp(folder / "s.lp", names, dirs)
    return folder / "s.lp"


def _same_model(a, b) -> None:
    aa, bb = a.fitted.arrays(), b.fitted.arrays()
    assert sorted(aa) == sorted(bb) and aa
    for k in aa:
        assert np.array_equal(np.asarray(aa[k]), np.asarray(bb[k])), k
    assert np.array_equal(a.render(HELD), b.render(HELD))


@pytest.mark.parametrize("kind", ["ptm", "cbm-rti-res"])
def test_a_large_tiff_lp_is_fitted_band_by_band_as_the_whole_stack(tmp_path: Path, kind: str,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import cbm.io.inputs
    from cbm import distributed
    from cbm.fit import fit_model
    from cbm.io.inputs import read_input

    lp = _tiff_lp(tmp_path / "s")
    whole = fit_model(read_input(lp), kind, tile_pixels=400)
    assert distributed.banded_input(lp, kind) is None  # 0.7 MB: read whole, as before
    monkeypatch.setattr(distributed, "BANDED_MIN_BYTES", 0)
    banded = distributed.banded_input(lp, kind)
    assert banded is not None
    reads: list[tuple[int, int] | None] = []
    read_stack = cbm.io.inputs.read_stack
    monkeypatch.setattr(cbm.io.inputs, "read_stack", lambda paths, workers=None, rows=None: (
        reads.append(rows), read_stack(paths, workers, rows))[1])
    got = fit_model(banded, kind, tile_pixels=400)  # type: ignore[arg-type]
    _same_model(whole, got)
    assert len(reads) >= 3 and all(r is not None and r[1] - r[0] < 160 for r in reads)  # bands, never the stack
    assert got.info["fit_options"] == whole.info["fit_options"] and got.shape == whole.shape


def test_only_large_tiff_or_exr_lps_for_tileable_models_are_read_in_bands(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from cbm import distributed
    from cbm.cli import main
    from cbm.fit import fit_model
    from cbm.io.inputs import read_input
    from cbm.io.modelfile import load_model

    monkeypatch.setattr(distributed, "BANDED_MIN_BYTES", 0)
    tif = _tiff_lp(tmp_path / "t")
    png = _tiff_lp(tmp_path / "p", suffix=".png")
    assert distributed.banded_input(png, "ptm") is None  # a band of a PNG decodes the rows above it
    import OpenImageIO as oiio

    from cbm.io.lp import write_lp

    one = tmp_path / "one"  # TIFFs of 600 rows in one strip each: a band read decodes the whole image
    one.mkdir()
    for i in range(3):
        out = oiio.ImageOutput.create(str(one / f"{i}.tif"))
        spec = oiio.ImageSpec(8, 600, 3, oiio.UINT16)
        spec.attribute("tiff:RowsPerStrip", 600)
        assert out.open(str(one / f"{i}.tif"), spec) and out.write_image(np.full((600, 8, 3), 999, np.uint16))
        out.close()
        assert oiio.ImageInput.open(str(one / f"{i}.tif")).spec().getattribute("tiff:RowsPerStrip") == 600
    write_lp(one / "s.lp", [f"{i}.tif" for i in range(3)], FIT[:3])
    assert distributed.banded_input(one / "s.lp", "ptm") is None
    assert distributed.banded_input(tif, "ptm") is not None
    assert distributed.banded_input(tif, "validated") is None  # fitted whole: it needs the whole stack anyway
    assert distributed.banded_input(tmp_path / "t", "ptm") is None  # a folder, not an .lp
    # `cbm fit` takes the banded input (one band here: the CLI's default tiles hold the image) and never reads
    # the stack whole through read_input; the model is the one fitted from the whole stack
    whole = fit_model(read_input(tif), "ptm")
    import cbm.io.inputs

    def refuse(*a: object, **k: object) -> None:
        raise AssertionError("read_input called: the stack was read whole")

    monkeypatch.setattr(cbm.io.inputs, "read_input", refuse)
    assert main(["fit", str(tif), "--model", "ptm", "--out", str(tmp_path / "m.cbm"), "--no-progress"]) == 0
    _same_model(whole, load_model(tmp_path / "m.cbm"))
    # and `cbm batch` as `cbm fit` (without --heldout, which needs the held-out lights of a whole input)
    assert main(["batch", str(tif), "--out", str(tmp_path / "b"), "--model", "ptm"]) == 0
    _same_model(whole, load_model(tmp_path / "b" / "s.cbm"))
    assert main(["batch", str(tif), "--out", str(tmp_path / "h"), "--model", "ptm", "--heldout", "4"]) == 1
    assert "read_input called" in (tmp_path / "h" / "summary.csv").read_text()  # that one reads it whole


def _metal_top_input(size: int = 64, metal_rows: int = 16):
    """A rough surface whose top rows are a gold metal (no diffuse term, a broad tinted lobe) and the rest a
    glossy dielectric: only the tiles over the top rows find a metal lobe."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / np.float32(size)
    hgt = sum(np.float32(rng.uniform(0.002, 0.01))
              * np.sin(2 * np.pi * (rng.uniform(2, 24) * x + rng.uniform(2, 24) * y) + rng.uniform(0, 2 * np.pi))
              for _ in range(12))
    gy, gx = np.gradient(hgt * size)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = np.stack([0.55 + 0.3 * np.sin(7 * x), 0.45 + 0.3 * np.cos(5 * y), 0.4 + 0.2 * x], -1)
    spec = 0.3 * (np.sin(11 * x + 3 * y) > 0)
    dirs = np.array([light(a, e) for e in (15, 35, 55, 75) for a in np.arange(0, 360, 360 / 8) + e])[:30]
    imgs = []
    for l in dirs:
        ndl = np.maximum(n @ l, 0.0)
        h = (l + [0, 0, 1]) / np.linalg.norm(l + [0, 0, 1])
        lobe = np.maximum(n @ h, 0.0) ** 8 * (ndl > 0)
        im = albedo * ndl[..., None] + (spec * lobe)[..., None]
        im[:metal_rows] = 0.9 * lobe[:metal_rows, :, None] * [1.0, 0.8, 0.4] + 0.005 * ndl[:metal_rows, :, None]
        imgs.append(np.clip(0.8 * im, 0.0, 1.0))
    return make_fit_input(dirs, np.asarray(imgs, np.float32))


def test_tiles_that_differ_in_a_metal_lobe_are_joined_with_it_in_any_order(monkeypatch):
    """A tile stores the metal lobe's arrays (spec.tint, spec.metal) only where it finds a metal. Joined, the
    model has them wherever a tile had them, white and not metal in the other tiles' rows, whatever order the
    tiles complete in: they were dropped when the first tile to complete had none, and the join failed when
    it had them and a later one did not (a fit on one CPU)."""
    from cbm import direct_base
    from cbm.fit import Stitcher

    inp = _metal_top_input()
    whole = fit(inp, "cbm-rti-res", tile_pixels=1 << 30).arrays()
    assert "phys.spec.metal" in whole and 400 < int(whole["phys.spec.metal"].sum()) < 16 * 64  # the top rows
    monkeypatch.setattr(direct_base, "available_cpus", lambda: 1)  # tiles in order: the first has the metal
    tiled = fit(inp, "cbm-rti-res", tile_pixels=64 * 16)
    got = tiled.arrays()
    metal = np.asarray(got["phys.spec.metal"])
    assert metal.dtype == bool and metal[16:].sum() == 0
    assert abs(int(metal.sum()) - int(whole["phys.spec.metal"].sum())) <= 16  # tiles decide on their windows
    tint = np.asarray(got["phys.spec.tint"])
    gold = tint[metal].mean(axis=0)  # the lobe's scale is its eta's: the tint is the gold's chromaticity
    assert np.all(tint[~metal] == 1.0) and np.allclose(gold / gold[0], [1.0, 0.8, 0.4], atol=0.05)
    # any order: the tiles of that fit, joined last to first, give the same arrays
    seen: list[tuple[int, object]] = []

    class Recording(Stitcher):
        def add(self, i, tile):
            seen.append((i, tile))
            super().add(i, tile)

    monkeypatch.setattr("cbm.fit.Stitcher", Recording)
    again = fit(inp, "cbm-rti-res", tile_pixels=64 * 16).arrays()
    assert len(seen) >= 2 and sorted(again) == sorted(got)
    assert sum("phys.spec.metal" in t.arrays() for _, t in seen) < len(seen)  # the tiles do differ
    backwards = Stitcher(_crops(), (64, 64))
    for i, t in reversed(seen):
        backwards.add(i, t)
    back = backwards.result().arrays()
    assert sorted(back) == sorted(got) and all(np.array_equal(back[k], again[k]) for k in got)
    # a tile without an array the others have, that its kind does not name optional, is an error
    plain = Stitcher(_crops(), (64, 64))
    i0, t0 = seen[0]
    plain.add(i0, t0)
    del_meta = dataclasses.replace(t0.physical, specular=None)  # no lobe at all: no optional arrays either
    with pytest.raises(ValueError, match="has no array 'phys.spec.mu'"):
        plain.add(seen[-1][0], dataclasses.replace(t0, physical=del_meta))


def _crops() -> list[tuple[int, int]]:
    """The crops of the recorded tiles' fit (TilePlan's, for 64x64 at 16 rows a tile)."""
    from cbm.fit import TilePlan

    return TilePlan.of(models.get("cbm-rti-res"), {}, (64, 64), 64 * 16).crops
