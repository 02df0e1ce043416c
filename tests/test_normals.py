"""Photometric stereo: exact on Lambertian data, robust to shadows and highlights, per-pixel failures as
reasons, one pixel == whole image, direct component beats full images on the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.normals import REASONS, angular_error_deg, encode_normal_exr, encode_normal_png, photometric_stereo


def _lights(n: int = 24, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    el = np.deg2rad(rng.uniform(20, 80, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _normals(h: int = 8, w: int = 10, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(h, w, 3)) * 0.35 + [0, 0, 1]
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def _lambert(n: np.ndarray, l: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    return (np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)[..., None] * albedo[None]).astype(np.float32)


def test_exact_on_lambertian_data_both_fits() -> None:
    l, n = _lights(), _normals()
    alb = np.random.default_rng(2).uniform(0.2, 0.9, n.shape)
    img = _lambert(n, l, alb)
    for robust in (False, True):
        nm = photometric_stereo(img, l, robust=robust)
        assert nm.valid.all()
        assert angular_error_deg(nm.normals, n).max() < 0.01
        np.testing.assert_allclose(nm.albedo, alb, rtol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(nm.normals, axis=2), 1.0, atol=1e-6)


def test_axis_convention_y_up() -> None:
    """A surface tilted toward the image's top is brightest under a light from +y (y up)."""
    l = _lights()
    n = np.zeros((1, 1, 3))
    n[0, 0] = [0.0, np.sin(0.4), np.cos(0.4)]
    nm = photometric_stereo(_lambert(n, l, np.ones((1, 1, 1))), l)
    assert nm.normals[0, 0, 1] == pytest.approx(np.sin(0.4), abs=1e-5)
    assert nm.normals[0, 0, 0] == pytest.approx(0.0, abs=1e-5)


def test_robust_fit_ignores_cast_shadows_and_highlights() -> None:
    l, n = _lights(30, 3), _normals(12, 12, 4)
    alb = np.full(n.shape, 0.5)
    img = _lambert(n, l, alb)
    rng = np.random.default_rng(5)
    shadow = rng.random(img.shape[:3]) < 0.2  # 20 % of samples in cast shadow
    img[shadow] *= 0.05
    h = l + np.array([0, 0, 1.0])
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    nh = np.clip(np.einsum("mk,hwk->mhw", h, n), 0, 1)
    img += (3.0 * nh ** 200)[..., None].astype(np.float32)  # sharp highlights
    classic = photometric_stereo(img, l, robust=False)
    robust = photometric_stereo(img, l, robust=True)
    e_classic = angular_error_deg(classic.normals, n)[classic.valid].mean()
    e_robust = angular_error_deg(robust.normals, n)[robust.valid].mean()
    assert robust.valid.mean() > 0.95
    assert e_robust < 1.0 < e_classic
    assert e_robust < e_classic / 4


def test_one_pixel_equals_whole_image_and_tiles_do_not_matter() -> None:
    l, n = _lights(), _normals()
    img = _lambert(n, l, np.full(n.shape, 0.7))
    img[3] *= 0.1  # a shadowed sample somewhere, so the robust path does something
    whole = photometric_stereo(img, l)
    tiny = photometric_stereo(img, l, tile_pixels=7)
    np.testing.assert_allclose(tiny.normals, whole.normals, atol=1e-6)
    px = photometric_stereo(img[:, 2:3, 5:6], l)
    np.testing.assert_allclose(px.normals[0, 0], whole.normals[2, 5], atol=1e-6)


def test_failures_are_reasons_not_nan() -> None:
    l = _lights(12)
    n = _normals(2, 3)
    img = _lambert(n, l, np.full(n.shape, 0.5))
    valid = np.ones(img.shape[:3], bool)
    valid[2:, 0, 0] = False  # pixel (0, 0): only 2 samples
    img[:, 0, 1] = 0.0  # pixel (0, 1): black
    img[0, 1, 0] = np.nan  # a NaN sample
    img[1, 1, 1] = np.inf  # an inf sample
    nm = photometric_stereo(img, l, valid)
    assert nm.reason[0, 0] == 1 and REASONS[1] == "too_few_samples"
    assert nm.reason[0, 1] in (1, 3)
    assert nm.valid[1, 0] and nm.valid[1, 1]
    assert np.all(np.isfinite(nm.normals)) and np.all(np.isfinite(nm.albedo))
    assert np.all(nm.normals[~nm.valid] == 0)
    # coplanar lights (all in the x-z plane): y is unobservable
    flat = _lights(12)
    flat[:, 1] = 0
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    n2 = np.zeros((1, 1, 3))
    n2[0, 0, 2] = 1
    nm2 = photometric_stereo(_lambert(n2, flat, np.ones((1, 1, 1))), flat)
    assert nm2.reason[0, 0] == 2 and not nm2.valid[0, 0]


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match=r"\(N, H, W, C\)"):
        photometric_stereo(np.zeros((3, 4, 4)), _lights(3))
    with pytest.raises(ValueError, match="light_dirs"):
        photometric_stereo(np.zeros((3, 4, 4, 1)), _lights(4))


def test_encodings() -> None:
    l, n = _lights(), _normals(2, 2)
    nm = photometric_stereo(_lambert(n, l, np.ones((2, 2, 1))), l)
    png = encode_normal_png(nm)
    assert png.dtype == np.uint16 and png.shape == (2, 2, 4)
    np.testing.assert_allclose(png[..., :3] / 65535.0 * 2 - 1, n, atol=2e-5)
    assert np.all(png[..., 3] == 65535)
    exr = encode_normal_exr(nm)
    np.testing.assert_allclose(exr[..., :3], n, atol=1e-5)


def test_simulator_direct_component_beats_full_images() -> None:
    from cbm.lights import hemisphere
    from cbm.synth.scene import light_dir, make_scene

    l = np.array([light_dir(a, e) for a, e in hemisphere(30, 15, 80)])
    sc = make_scene("cloth", (48, 48), seed=0)
    d = np.stack([sc.direct(x) for x in l])
    full = d + np.stack([sc.global_(x) for x in l])
    e = {}
    for name, img, robust in (("direct", d, True), ("full", full, False)):
        nm = photometric_stereo(img, l, robust=robust)
        e[name] = angular_error_deg(nm.normals, sc.normals)[nm.valid].mean()
        assert nm.valid.mean() > 0.95
    assert e["direct"] < 2.5 and e["direct"] < e["full"] / 2, e


def test_cli_on_an_lp_input_writes_a_16bit_png_and_exr(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from cbm.cli import main
    from cbm.io.images import read_image, write_image
    from cbm.io.lp import write_lp

    l, n = _lights(16), _normals(10, 14)
    img = _lambert(n, l, np.full(n.shape, 0.8))
    names = []
    for i in range(len(l)):
        names.append(f"img_{i:02d}.png")
        write_image(tmp_path / names[-1], np.clip(img[i] * 65535 + 0.5, 0, 65535).astype(np.uint16))
    write_lp(tmp_path / "set.lp", names, l)
    out = tmp_path / "normals.png"
    assert main(["normals", str(tmp_path / "set.lp"), "--out", str(out), "--albedo", str(tmp_path / "a.exr")]) == 0
    assert "140/140 valid" in capsys.readouterr().out
    png = read_image(out)
    assert png.dtype == np.uint16 and png.shape == (10, 14, 4)
    got = png[..., :3].astype(np.float64) / 65535 * 2 - 1
    assert angular_error_deg(got, n).max() < 0.1  # 16-bit input quantization
    exr_path = tmp_path / "normals.exr"
    assert main(["normals", str(tmp_path / "set.lp"), "--out", str(exr_path), "--classic"]) == 0
    exr = read_image(exr_path)
    assert exr.dtype == np.float32 and angular_error_deg(exr[..., :3], n).max() < 0.1
    np.testing.assert_allclose(read_image(tmp_path / "a.exr"), 0.8, atol=1e-3)
    assert main(["normals", str(tmp_path / "set.lp"), "--out", str(tmp_path / "n.jpg")]) == 2


def test_cli_on_a_model_uses_its_direct_component(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from cbm.cli import main
    from cbm.data import FitInput
    from cbm.fit import fit_model
    from cbm.io.images import read_image
    from cbm.io.modelfile import save_model

    l, n = _lights(30, 7), _normals(8, 8, 8)
    img = _lambert(n, l, np.full(n.shape, 0.6))
    save_model(fit_model(FitInput(light_dirs=l, direct=img), "ptm"), tmp_path / "m")
    assert main(["normals", str(tmp_path / "m"), "--out", str(tmp_path / "n.exr")]) == 0
    exr = read_image(tmp_path / "n.exr")
    # a PTM only approximates the cosine lobe: a few degrees
    assert np.mean(angular_error_deg(exr[..., :3], n)) < 8.0
