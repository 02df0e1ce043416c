"""Fit space of the baselines (cbm.fitspace): sRGB inputs fitted in their stored encoded values by default,
linear on request; the space survives the model file; an encoded-space PTM/HSH is written to .ptm/.rti
unchanged, so the file renders what the model rendered."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.errors import InputError
from cbm.fit import fit, fit_model
from cbm.fitspace import decode, encode, resolve_space
from cbm.io.images import linear_to_srgb, srgb_to_linear
from cbm.models.hsh import hsh_basis
from cbm.models.ptm import ptm_basis

H, W = 5, 7


def _lights(n: int = 30, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(0.3, 1.4, n)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _encoded_poly(basis: np.ndarray, k: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients (H, W, K, 3) whose polynomial stays inside (0.05, 0.95) at the lights, and its values."""
    rng = np.random.default_rng(seed)
    coef = rng.normal(scale=0.04, size=(H, W, k, 3))
    coef[:, :, -1 if k == 6 else 0] += 0.5 * (1.0 if k == 6 else np.sqrt(2 * np.pi))  # the constant term
    vals = np.einsum("nk,hwkc->nhwc", basis, coef)
    assert 0.05 < vals.min() and vals.max() < 0.95
    return coef.astype(np.float32), vals.astype(np.float32)


def test_default_space_follows_the_input_encoding() -> None:
    assert resolve_space(None, "srgb") == "encoded"
    assert resolve_space(None, "linear") == "linear"
    assert resolve_space("encoded", "linear") == "linear"  # stored values are linear: the same thing
    assert resolve_space("linear", "srgb") == "linear"
    with pytest.raises(InputError, match="space"):
        resolve_space("gamma", "srgb")


def test_encode_decode_match_the_standard_curve_and_invert() -> None:
    x = np.linspace(0.0, 1.0, 101, dtype=np.float32)
    np.testing.assert_allclose(encode(x), linear_to_srgb(x), atol=1e-6)
    np.testing.assert_allclose(decode(x), srgb_to_linear(x), atol=1e-6)
    y = np.array([0.0, 1e-3, 0.2, 1.0, 1.7], np.float32)  # above full scale too (intensity-divided inputs)
    np.testing.assert_allclose(decode(encode(y)), y, rtol=1e-5, atol=1e-7)
    assert decode(np.array([-0.3, np.nan], np.float32)).tolist() == [0.0, 0.0]  # clamped like a viewer


@pytest.mark.parametrize("kind", ["ptm", "hsh3"])
def test_srgb_input_fits_the_stored_values_exactly(kind: str) -> None:
    l = _lights()
    b = ptm_basis(l) if kind == "ptm" else hsh_basis(l, 3)
    coef, enc = _encoded_poly(b, b.shape[1])
    inp = make_fit_input(l, srgb_to_linear(enc), encoding="srgb")  # what a JPEG reader hands the models
    m = fit_model(inp, kind)
    assert m.meta["params"]["space"] == "encoded"
    np.testing.assert_allclose(m.fitted.arrays()["coef"], coef, atol=2e-4)
    lt = _lights(6, seed=5)
    bt = ptm_basis(lt) if kind == "ptm" else hsh_basis(lt, 3)
    truth = np.clip(np.einsum("nk,hwkc->nhwc", bt, coef), 0, 1)
    np.testing.assert_allclose(m.render(lt), truth, atol=2e-4)  # Model.render: encoded, as a viewer shows
    np.testing.assert_allclose(m.render(lt, encoded=False), srgb_to_linear(truth), atol=2e-4)
    # the old behaviour, on request: a fit of linear values, which cannot reproduce the encoded polynomial
    old = fit_model(inp, kind, space="linear")
    assert old.meta["params"]["space"] == "linear"
    assert np.abs(old.render(lt) - truth).max() > 10 * np.abs(m.render(lt) - truth).max()


def test_linear_input_is_unchanged_by_the_option() -> None:
    l = _lights()
    imgs = np.random.default_rng(3).random((30, H, W, 3)).astype(np.float32)
    inp = make_fit_input(l, imgs)
    a, b = fit(inp, "ptm"), fit(inp, "ptm", space="encoded")
    assert a.meta()["params"]["space"] == b.meta()["params"]["space"] == "linear"
    np.testing.assert_array_equal(a.arrays()["coef"], b.arrays()["coef"])


def test_rbf_encoded_space_interpolates_the_stored_values() -> None:
    l = _lights(25, seed=2)
    enc = np.random.default_rng(4).uniform(0.1, 0.9, (25, H, W, 3)).astype(np.float32)
    inp = make_fit_input(l, srgb_to_linear(enc), encoding="srgb")
    m = fit_model(inp, "rbf", eps=0.5, lam=1e-6)
    assert m.meta["params"]["space"] == "encoded"
    np.testing.assert_allclose(m.render(l), enc, atol=5e-3)  # an interpolant: back at the fit lights
    lin = fit_model(inp, "rbf", eps=0.5, lam=1e-6, space="linear")
    np.testing.assert_allclose(lin.render(l, encoded=False), srgb_to_linear(enc), atol=5e-3)
    assert np.abs(m.render(l) - lin.render(l)).max() < 0.01  # both interpolate the same samples
    mid = _lights(4, seed=8)  # between the samples the two interpolants differ
    assert np.abs(m.render(mid) - lin.render(mid)).max() > 0.1


@pytest.mark.parametrize("kind", ["ptm", "ptm-lrgb", "hsh3", "rbf"])
def test_space_survives_the_model_file(tmp_path: Path, kind: str) -> None:
    from cbm.io.modelfile import load_model, save_model

    l = _lights()
    enc = np.random.default_rng(6).uniform(0.1, 0.9, (30, H, W, 3)).astype(np.float32)
    m = fit_model(make_fit_input(l, srgb_to_linear(enc), encoding="srgb"), kind)
    back = load_model(save_model(m, tmp_path / "m"))
    assert back.meta["params"]["space"] == "encoded"
    lt = _lights(4, seed=7)
    np.testing.assert_allclose(back.render(lt), m.render(lt), atol=1e-6)


def test_model_files_without_a_space_load_as_linear(tmp_path: Path) -> None:
    import json

    from cbm.io.modelfile import load_model, save_model

    l = _lights()
    m = fit_model(make_fit_input(l, np.random.default_rng(1).random((30, H, W, 3)), encoding="srgb"), "hsh3",
                  space="linear")
    path = save_model(m, tmp_path / "old")
    head = json.loads((path / "model.json").read_text())
    del head["meta"]["params"]["space"]  # as written before the option existed
    (path / "model.json").write_text(json.dumps(head))
    back = load_model(path)
    assert back.meta["params"]["space"] == "linear"
    np.testing.assert_allclose(back.render(l[:3]), m.render(l[:3]), atol=1e-6)


@pytest.mark.parametrize(("kind", "fmt"), [("ptm", "ptm"), ("ptm-lrgb", "ptm"), ("hsh3", "rti")])
def test_encoded_space_export_stores_the_coefficients_and_renders_the_same(tmp_path: Path, kind: str,
                                                                            fmt: str) -> None:
    from cbm.cli import main
    from cbm.io.loaders import load_any
    from cbm.io.modelfile import save_model

    l = _lights()
    b = ptm_basis(l) if fmt == "ptm" else hsh_basis(l, 3)
    _, enc = _encoded_poly(b, b.shape[1], seed=9)
    m = fit_model(make_fit_input(l, srgb_to_linear(enc), encoding="srgb"), kind)
    folder = save_model(m, tmp_path / "m")
    out = tmp_path / f"x.{fmt}"
    assert main(["export", str(folder), "--format", fmt, "--out", str(out)]) == 0
    lt = _lights(8, seed=11)
    if fmt == "ptm":
        from cbm.io.ptm import read_ptm

        shown = np.clip(read_ptm(out).render(lt), 0, 1)  # what RTIViewer computes from the file
    else:
        shown = np.clip(load_any(out, encoding="linear").render(lt), 0, 1)
    # only the file's 8-bit coefficient quantization between them (a projection would be off by far more)
    assert np.abs(shown - m.render(lt)).max() < 2.5 / 255


def test_cli_space_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.cli import main
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp
    from cbm.io.modelfile import load_model

    l = _lights(12)
    enc = np.random.default_rng(2).uniform(0.1, 0.9, (12, H, W, 3))
    names = [f"im{i:02d}.png" for i in range(12)]
    for n, img in zip(names, enc, strict=True):
        write_image(tmp_path / n, np.round(img * 255).astype(np.uint8))
    write_lp(tmp_path / "a.lp", names, l)
    for flag, want in ((None, "encoded"), ("linear", "linear")):
        out = tmp_path / f"m-{want}"
        argv = ["fit", str(tmp_path / "a.lp"), "--model", "hsh3", "--out", str(out), "--no-progress"]
        assert main(argv + ([] if flag is None else ["--space", flag])) == 0
        assert load_model(out).meta["params"]["space"] == want
    assert main(["fit", str(tmp_path / "a.lp"), "--model", "cbm", "--out", str(tmp_path / "c"),
                 "--space", "linear"]) == 2
    assert "--space" in capsys.readouterr().err


def test_saturated_samples_are_fitted_in_the_encoded_space_and_masked_in_linear() -> None:
    from cbm.fitspace import fit_input

    l = _lights()
    b = ptm_basis(l)
    coef, enc = _encoded_poly(b, 6, seed=3)
    enc[:4, 2, 3, :] = 1.0  # four lights clip one pixel at full scale (a highlight)
    lin = srgb_to_linear(enc)
    valid = ~(enc >= 0.998).any(axis=-1)  # as cbm.io.inputs marks them
    valid[5, 0, 0] = False  # and one sample missing for another reason (stays missing)
    inp = make_fit_input(l, lin, valid=valid, encoding="srgb")
    used = fit_input(inp, "encoded", "fit").valid
    assert used is not None and used[:4, 2, 3].all() and not used[5, 0, 0]
    m = fit(inp, "ptm")
    assert m.meta()["params"]["saturated"] == "fit"
    # the clipped samples are data: the least-squares fit of all 30 stored values at that pixel
    want = np.linalg.lstsq(b, enc[:, 2, 3, :], rcond=None)[0]
    np.testing.assert_allclose(m.arrays()["coef"][2, 3], want, atol=2e-4)
    masked = fit(inp, "ptm", saturated="mask")
    keep = valid[:, 2, 3]
    want_m = np.linalg.lstsq(b[keep], enc[keep, 2, 3, :], rcond=None)[0]
    np.testing.assert_allclose(masked.arrays()["coef"][2, 3], want_m, atol=2e-4)
    assert fit(inp, "hsh3", space="linear").meta()["params"]["saturated"] == "mask"
    with pytest.raises(InputError, match="saturated"):
        fit(inp, "ptm", saturated="keep")


@pytest.mark.parametrize("kind", ["ptm", "hsh3"])
def test_viewer_decodes_an_encoded_space_model(tmp_path: Path, kind: str) -> None:
    from cbm.io.viewer import browser_render, find_browser, pack_model, write_viewer

    l = _lights()
    b = ptm_basis(l) if kind == "ptm" else hsh_basis(l, 3)
    _, enc = _encoded_poly(b, b.shape[1], seed=4)
    m = fit(make_fit_input(l, srgb_to_linear(enc), encoding="srgb"), kind)
    assert pack_model(m)["uniforms"]["encoded"] == 1
    lin = fit(make_fit_input(l, srgb_to_linear(enc), encoding="srgb"), kind, space="linear")
    assert pack_model(lin)["uniforms"]["encoded"] == 0
    if find_browser() is None:
        pytest.skip("no Chromium-family browser on PATH (the packing was checked)")
    lt = _lights(3, seed=12)
    got = browser_render(write_viewer(tmp_path / "v", [(kind, m)]), lt)  # linear, before display encoding
    assert np.abs(got - m.render(lt)).max() < 1e-2  # 8-bit planes: quantization only
