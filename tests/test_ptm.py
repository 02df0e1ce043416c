"""PTM_1.2 files: byte layout, quantization, round trip, an independent reader, malformed input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.errors import InputError
from cbm.io.ptm import (
    PtmData,
    choose_scale_bias,
    encode_lrgb,
    encode_rgb,
    ptm_basis,
    read_ptm,
    rgb_to_lrgb,
    write_ptm,
)

H, W = 5, 7  # not square and odd, so a transposed or unflipped layout cannot pass


def _lights() -> np.ndarray:
    az = np.deg2rad([0, 50, 130, 200, 290, 20])
    el = np.deg2rad([80, 45, 30, 60, 20, 10])
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _coeffs(seed: int = 0) -> np.ndarray:
    """Per-channel coefficients (H, W, 3, 6) in 8-bit units of a plausible, varied surface."""
    rng = np.random.default_rng(seed)
    c = np.empty((H, W, 3, 6))
    c[..., 0:2] = rng.uniform(-60, 10, (H, W, 3, 2))
    c[..., 2] = rng.uniform(-20, 20, (H, W, 3))
    c[..., 3:5] = rng.uniform(-40, 40, (H, W, 3, 2))
    c[..., 5] = rng.uniform(60, 200, (H, W, 3))
    return c


def _poly(c: np.ndarray, l: np.ndarray) -> np.ndarray:
    return np.einsum("mk,...k->m...", ptm_basis(l), c)


# --- an independent reader that follows the spec text, byte by byte, no shared code --------------------
def spec_reader_render(path: Path, light: tuple[float, float, float]) -> np.ndarray:
    """Minimal PTM_1.2 reader written from the HP format description: returns the (H, W, 3) uint8 image a
    viewer shows for one light (clamped to 0..255), in image order (top row first)."""
    blob = path.read_bytes()
    lines = []
    pos = 0
    for _ in range(6):  # version, format, width, height, scales, biases: one per line
        nl = blob.index(b"\n", pos)
        lines.append(blob[pos:nl].decode("ascii").strip())
        pos = nl + 1
    assert lines[0] == "PTM_1.2"
    fmt = lines[1]
    width, height = int(lines[2]), int(lines[3])
    scale = [float(t) for t in lines[4].split()]
    bias = [int(t) for t in lines[5].split()]
    assert len(scale) == 6 and len(bias) == 6
    data = blob[pos:]
    u, v = light[0], light[1]
    terms = [u * u, v * v, u * v, u, v, 1.0]

    def poly(six: bytes) -> float:
        return sum((six[k] - bias[k]) * scale[k] * terms[k] for k in range(6))

    img = np.zeros((height, width, 3), np.uint8)
    n = width * height
    for fy in range(height):  # file row 0 is the bottom row of the image
        row = height - 1 - fy
        for x in range(width):
            i = fy * width + x
            if fmt == "PTM_FORMAT_RGB":
                vals = [poly(data[ch * n * 6 + i * 6: ch * n * 6 + i * 6 + 6]) for ch in range(3)]
            elif fmt == "PTM_FORMAT_LRGB":
                lum = poly(data[i * 6: i * 6 + 6])
                vals = [lum / 255.0 * data[n * 6 + i * 3 + ch] for ch in range(3)]
            else:
                raise AssertionError(fmt)
            img[row, x] = [min(255, max(0, int(round(val)))) for val in vals]
    return img


# --- quantization -------------------------------------------------------------------------------------
def test_scale_bias_cover_every_value_with_half_step_error() -> None:
    c = _coeffs().reshape(-1, 6)
    scale, bias = choose_scale_bias(c)
    assert np.all(bias == np.rint(bias)) and np.all((bias >= 0) & (bias <= 255))
    q = np.rint(c / scale + bias)
    assert q.min() >= 0 and q.max() <= 255
    assert np.all(np.abs((q - bias) * scale - c) <= scale / 2 + 1e-9)


def test_scale_bias_one_signed_ranges_and_constants() -> None:
    c = np.zeros((4, 6))
    c[:, 0] = [0, 1, 2, 3]  # non-negative: bias 0
    c[:, 1] = [-3, -2, -1, 0]  # non-positive: bias 255
    c[:, 2] = 5.0  # constant positive
    scale, bias = choose_scale_bias(c)
    assert (bias[0], bias[1], bias[2]) == (0, 255, 0)
    assert scale[0] == pytest.approx(3 / 255) and scale[1] == pytest.approx(3 / 255)
    assert scale[3] == 1.0  # all-zero coefficient: any positive scale
    with pytest.raises(ValueError, match="finite"):
        choose_scale_bias(np.full((1, 6), np.nan))


# --- layout: bytes at known offsets -------------------------------------------------------------------
def test_rgb_byte_layout_is_channel_planes_bottom_row_first(tmp_path: Path) -> None:
    coeff = np.zeros((2, 3, 3, 6), np.uint8)
    coeff[0, 0, 1, 5] = 77  # top-left pixel, green, constant term
    coeff[1, 2, 2, 0] = 99  # bottom-right pixel, blue, u^2 term
    d = PtmData("PTM_FORMAT_RGB", coeff, np.ones(6), np.zeros(6))
    p = tmp_path / "a.ptm"
    write_ptm(p, d)
    blob = p.read_bytes()
    header = b"PTM_1.2\nPTM_FORMAT_RGB\n3\n2\n1 1 1 1 1 1\n0 0 0 0 0 0\n"
    assert blob.startswith(header)
    data = blob[len(header):]
    assert len(data) == 2 * 3 * 18
    n = 6
    # top-left is file row 1 (rows bottom to top), x 0 -> pixel index 3; green plane is the second
    assert data[1 * n * 6 + 3 * 6 + 5] == 77
    # bottom-right is file row 0, x 2 -> pixel index 2; blue plane
    assert data[2 * n * 6 + 2 * 6 + 0] == 99
    assert sum(data) == 77 + 99


def test_lrgb_byte_layout_is_coefficients_then_rgb(tmp_path: Path) -> None:
    lum = np.zeros((2, 2, 6), np.uint8)
    rgb = np.zeros((2, 2, 3), np.uint8)
    lum[0, 1, 2] = 11  # top-right
    rgb[1, 0] = [1, 2, 3]  # bottom-left
    p = tmp_path / "l.ptm"
    write_ptm(p, PtmData("PTM_FORMAT_LRGB", lum, np.ones(6), np.zeros(6), rgb))
    blob = p.read_bytes()
    data = blob[blob.index(b"0 0 0 0 0 0\n") + 12:]
    assert len(data) == 4 * 9
    assert data[3 * 6 + 2] == 11  # file row 1, x 1
    assert list(data[24 + 0: 24 + 3]) == [1, 2, 3]  # file row 0, x 0, after the 4*6 coefficient bytes
    back = read_ptm(p)
    np.testing.assert_array_equal(back.coeff_bytes, lum)
    np.testing.assert_array_equal(back.rgb_bytes, rgb)


# --- round trips --------------------------------------------------------------------------------------
def test_rgb_write_read_render_matches_in_memory_within_quantization(tmp_path: Path) -> None:
    c = _coeffs()
    d = encode_rgb(c)
    p = tmp_path / "rgb.ptm"
    write_ptm(p, d)
    back = read_ptm(p)
    assert back.format == "PTM_FORMAT_RGB" and (back.height, back.width) == (H, W)
    np.testing.assert_array_equal(back.coeff_bytes, d.coeff_bytes)
    np.testing.assert_allclose(back.scale, d.scale, rtol=1e-8)
    l = _lights()
    truth = _poly(c, l) / 255.0  # (M, H, W, 3)
    got = back.render(l)
    step = (np.abs(ptm_basis(l)) @ back.scale) / 2 / 255.0  # per-light worst-case quantization error
    err = np.abs(got - truth).reshape(len(l), -1).max(axis=1)
    assert np.all(err <= step + 1e-5), (err, step)
    assert err.max() > 0  # quantization really happened: the comparison can fail


def test_lrgb_round_trip_and_factorization_exact_for_constant_chromaticity(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    g = _coeffs(1)[:, :, 0, :]  # one polynomial per pixel
    k = rng.uniform(0.2, 1.0, (H, W, 3))  # per-pixel colour that does not change with the light
    c = g[:, :, None, :] * k[..., None]
    lum, rgb = rgb_to_lrgb(c)
    assert rgb.max() <= 255.0 + 1e-9 and np.allclose(rgb.max(axis=2), 255.0)
    l = _lights()
    exact = _poly(lum, l)[..., None] / 255.0 * rgb[None] / 255.0
    np.testing.assert_allclose(exact, _poly(c, l) / 255.0, atol=1e-9)
    d = encode_lrgb(lum, rgb)
    p = tmp_path / "lrgb.ptm"
    write_ptm(p, d)
    back = read_ptm(p)
    assert back.format == "PTM_FORMAT_LRGB"
    got = back.render(l)
    # error budget: luminance quantization (step/2 per term) times colour <= 1, plus colour rounding 0.5/255
    lum_max = np.abs(_poly(lum, l)).max(axis=(1, 2)) / 255.0
    bound = (np.abs(ptm_basis(l)) @ back.scale) / 2 / 255.0 + lum_max * 0.5 / 255.0
    err = np.abs(got - exact).reshape(len(l), -1).max(axis=1)
    assert np.all(err <= bound + 1e-5), (err, bound)


@pytest.mark.parametrize("fmt", ["rgb", "lrgb"])
def test_independent_spec_reader_renders_the_same_image(tmp_path: Path, fmt: str) -> None:
    c = _coeffs(7)
    if fmt == "rgb":
        d = encode_rgb(c)
    else:
        d = encode_lrgb(*rgb_to_lrgb(c))
    p = tmp_path / f"{fmt}.ptm"
    write_ptm(p, d)
    for light in _lights()[:3]:
        theirs = spec_reader_render(p, tuple(light))
        ours = np.clip(np.rint(read_ptm(p).render(light[None])[0] * 255.0), 0, 255).astype(np.uint8)
        # the same bytes, evaluated in float64 vs float32: at most one 8-bit level apart at rounding ties
        assert np.abs(theirs.astype(int) - ours.astype(int)).max() <= 1
        assert np.mean(theirs == ours) > 0.97
    if fmt == "rgb":  # and the spec reader's image is the original polynomial within quantization
        l = _lights()[:1]
        truth = np.clip(_poly(c, l)[0], 0, 255)
        step = float((np.abs(ptm_basis(l)) @ d.scale)[0]) / 2
        assert np.abs(spec_reader_render(p, tuple(l[0])).astype(float) - truth).max() <= step + 0.5 + 1e-6


def test_ptm_1_1_lrgb_interleaved_is_read(tmp_path: Path) -> None:
    lum = np.arange(2 * 2 * 6, dtype=np.uint8).reshape(2, 2, 6)
    rgb = (100 + np.arange(12, dtype=np.uint8)).reshape(2, 2, 3)
    inter = np.concatenate([lum, rgb], axis=2)[::-1]
    p = tmp_path / "old.ptm"
    p.write_bytes(b"PTM_1.1\nPTM_FORMAT_LRGB\n2\n2\n1 1 1 1 1 1\n0 0 0 0 0 0\n" + inter.tobytes())
    back = read_ptm(p)
    np.testing.assert_array_equal(back.coeff_bytes, lum)
    np.testing.assert_array_equal(back.rgb_bytes, rgb)


def test_tolerated_header_variants(tmp_path: Path) -> None:
    body = bytes(range(18))
    for head in (b"PTM_1.2\r\nPTM_FORMAT_RGB\r\n1\r\n1\r\n1 1 1 1 1 1\r\n0 0 0 0 0 0\r\n",
                 b"PTM_1.2\nPTM_FORMAT_RGB\n1 1\n1.0 1 1 1 1 1e0\n0.0 0 0 0 0 0\n"):
        p = tmp_path / "v.ptm"
        p.write_bytes(head + body)
        d = read_ptm(p)
        assert d.coeff_bytes[0, 0].tolist() == [list(range(0, 6)), list(range(6, 12)), list(range(12, 18))]


# --- malformed files ----------------------------------------------------------------------------------
GOOD = b"PTM_1.2\nPTM_FORMAT_RGB\n2\n2\n1 1 1 1 1 1\n0 0 0 0 0 0\n" + bytes(72)


@pytest.mark.parametrize(
    ("blob", "match"),
    [
        (b"", "not a PTM file"),
        (GOOD[:-1], "truncated PTM payload"),
        (GOOD[:30], "truncated PTM header"),
        (b"PTM_9.9" + GOOD[7:], "not a PTM file"),
        (b"\x89PNG\r\n\x1a\n" + bytes(100), "not a PTM file"),
        (GOOD.replace(b"PTM_FORMAT_RGB", b"PTM_FORMAT_JPEG_LRGB"), "JPEG-compressed"),
        (GOOD.replace(b"PTM_FORMAT_RGB", b"PTM_FORMAT_XYZ"), "unsupported PTM format"),
        (GOOD.replace(b"\n2\n2\n", b"\n2\nx\n"), "must be integers"),
        (GOOD.replace(b"\n2\n2\n", b"\n0\n2\n"), "outside 1.."),
        (GOOD.replace(b"\n2\n2\n", b"\n-5\n2\n"), "outside 1.."),
        (GOOD.replace(b"\n2\n2\n", b"\n65536\n65536\n"), "outside 1.."),
        (GOOD.replace(b"\n2\n2\n", b"\n999999999999\n2\n"), "outside 1.."),
        (GOOD.replace(b"\n2\n2\n", b"\n60000\n4000\n"), "truncated PTM payload"),  # 4 GB claimed, none there
        (GOOD.replace(b"1 1 1 1 1 1", b"1 1 nan 1 1 1"), "non-finite"),
        (GOOD.replace(b"1 1 1 1 1 1", b"1 1 1 1 1 z"), "6 numbers"),
        (GOOD.replace(b"0 0 0 0 0 0\n", b"0 0 0 0 0 0\x0b"), "not terminated"),
    ],
)
def test_malformed_files_raise_one_line_input_errors(tmp_path: Path, blob: bytes, match: str) -> None:
    p = tmp_path / "bad.ptm"
    p.write_bytes(blob)
    with pytest.raises(InputError, match=match) as e:
        read_ptm(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_good_fixture_reads_and_missing_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "good.ptm"
    p.write_bytes(GOOD)
    assert read_ptm(p).coeff_bytes.shape == (2, 2, 3, 6)
    with pytest.raises(InputError, match="no such file"):
        read_ptm(tmp_path / "nope.ptm")


def test_writer_rejects_bad_data(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3, 6\)"):
        encode_rgb(np.zeros((2, 2, 6)))
    with pytest.raises(ValueError, match="positive"):
        write_ptm(tmp_path / "x.ptm", PtmData("PTM_FORMAT_RGB", np.zeros((1, 1, 3, 6), np.uint8),
                                              np.zeros(6), np.zeros(6)))


# --- conversion to/from the model objects --------------------------------------------------------------
def _fit_input(seed: int = 0, c: int = 3):
    from cbm.data import FitInput

    rng = np.random.default_rng(seed)
    az = np.deg2rad(np.arange(0, 360, 30))
    el = np.deg2rad(np.tile([25.0, 50.0, 75.0], 4))
    l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    n = rng.normal(size=(H, W, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    alb = rng.uniform(0.2, 0.9, (H, W, c))
    shade = np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)
    imgs = (shade[..., None] * alb[None]).astype(np.float32)
    return FitInput(light_dirs=l, direct=imgs)


@pytest.mark.parametrize(("kind", "fmt"), [("ptm", "rgb"), ("ptm", "lrgb"), ("ptm-lrgb", "lrgb"),
                                           ("ptm-lrgb", "rgb")])
def test_model_write_read_render_equals_in_memory_render(tmp_path: Path, kind: str, fmt: str) -> None:
    from cbm.io.ptm import model_from_ptm, ptm_from_model
    from cbm.models import get

    inp = _fit_input()
    model = get(kind).fit(inp)
    d = ptm_from_model(model, fmt=fmt)
    p = tmp_path / "m.ptm"
    write_ptm(p, d)
    back = model_from_ptm(read_ptm(p))
    l = _lights()
    ref = model.render(l)
    got = back.render(l)
    assert got.shape == ref.shape
    step = (np.abs(ptm_basis(l)) @ d.scale) / 2 / 255.0  # luminance/coefficient quantization per light
    if d.format == "PTM_FORMAT_LRGB":
        step = step + np.abs(ref).reshape(len(l), -1).max(axis=1) * 0.5 / 255.0 + 1e-4  # colour bytes
    exact_chroma = not (kind == "ptm" and fmt == "lrgb")  # RGB->LRGB factorization is approximate
    err = np.abs(got - ref).reshape(len(l), -1).max(axis=1)
    if exact_chroma:
        assert np.all(err <= step + 1e-5), (err, step)
    else:  # the surface is Lambertian with constant colour per pixel, so the factorization is near exact
        assert np.all(err <= step + 0.02), (err, step)


def test_grey_model_writes_three_equal_channels(tmp_path: Path) -> None:
    from cbm.io.ptm import ptm_from_model
    from cbm.models import get

    model = get("ptm").fit(_fit_input(c=1))
    d = ptm_from_model(model)
    assert d.coeff_bytes.shape == (H, W, 3, 6)
    np.testing.assert_array_equal(d.coeff_bytes[:, :, 0], d.coeff_bytes[:, :, 2])


def test_refit_of_a_non_ptm_model_and_srgb_encoding() -> None:
    from cbm.io.images import linear_to_srgb
    from cbm.io.ptm import ptm_from_model
    from cbm.models import get

    model = get("ptm").fit(_fit_input())
    # sRGB: the PTM is a least-squares fit to the encoded renders, so compare at the fitting lights' spread
    d = ptm_from_model(model, encoding="srgb")
    l = _lights()[:4]
    want = linear_to_srgb(model.render(l))
    got = d.render(l)
    assert np.abs(got - want).mean() < 0.03
    assert np.abs(got - model.render(l)).mean() > 0.05  # and really encoded, not linear
