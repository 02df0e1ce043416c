"""HSH .rti files: layout, round trip through the HSH model, malformed input."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from cbm.errors import InputError
from cbm.io.rti import RtiData, encode_hsh, model_from_rti, read_rti, rti_from_model, write_rti

H, W = 4, 6


def _lights() -> np.ndarray:
    az = np.deg2rad([10, 100, 190, 280, 45])
    el = np.deg2rad([70, 40, 25, 55, 15])
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _fit_input(seed: int = 0):
    from cbm.data import FitInput

    rng = np.random.default_rng(seed)
    az = np.deg2rad(np.arange(0, 360, 24))
    el = np.deg2rad(np.tile([20.0, 45.0, 70.0], 5))
    l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    n = rng.normal(size=(H, W, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    alb = rng.uniform(0.2, 0.9, (H, W, 3))
    imgs = (np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)[..., None] * alb[None]).astype(np.float32)
    return FitInput(light_dirs=l, direct=imgs)


def test_byte_layout_header_and_pixel_order(tmp_path: Path) -> None:
    coeff = np.zeros((2, 3, 3, 4), np.uint8)
    coeff[0, 2, 1, 3] = 200  # top row, x = 2, green, term 3
    coeff[1, 0, 2, 0] = 9  # bottom row, x = 0, blue, term 0
    scale = np.array([1, 2, 3, 4], np.float32)
    bias = np.array([-1, -2, -3, -4], np.float32)
    p = tmp_path / "a.rti"
    write_rti(p, RtiData(coeff, scale, bias))
    blob = p.read_bytes()
    head = b"#HSH1.2\r\n3\r\n3 2 3\r\n4 2 1\r\n"
    assert blob.startswith(head)
    rest = blob[len(head):]
    assert struct.unpack("<4f", rest[:16]) == (1, 2, 3, 4)
    assert struct.unpack("<4f", rest[16:32]) == (-1, -2, -3, -4)
    data = rest[32:]
    assert len(data) == 2 * 3 * 3 * 4
    assert data[((0 * 3 + 2) * 3 + 1) * 4 + 3] == 200  # rows top to bottom, pixel, channel, term
    assert data[((1 * 3 + 0) * 3 + 2) * 4 + 0] == 9
    back = read_rti(p)
    np.testing.assert_array_equal(back.coeff, coeff)
    got = back.coefficients()
    assert got[0, 2, 1, 3] == pytest.approx(200 / 255 * 4 - 4)
    assert got[1, 1, 0, 1] == pytest.approx(-2)


def test_quantization_error_is_half_a_step() -> None:
    rng = np.random.default_rng(1)
    c = rng.normal(size=(H, W, 3, 9))
    d = encode_hsh(c)
    err = np.abs(d.coefficients() - c)
    assert np.all(err <= d.scale / 510 + 1e-6)
    assert err.max() > 0


@pytest.mark.parametrize("order", [2, 3])
def test_hsh_model_write_read_render_equals_in_memory(tmp_path: Path, order: int) -> None:
    from cbm.models import get

    model = get(f"hsh{order}").fit(_fit_input())
    d = rti_from_model(model, order=order)
    p = tmp_path / "m.rti"
    write_rti(p, d)
    back = model_from_rti(read_rti(p), str(p))
    assert back.kind == f"hsh{order}"
    l = _lights()
    from cbm.models.hsh import hsh_basis

    step = (np.abs(hsh_basis(l, order)) @ d.scale) / 510.0
    err = np.abs(back.render(l) - model.render(l)).reshape(len(l), -1).max(axis=1)
    assert np.all(err <= step + 1e-5), (err, step)
    assert err.max() > 0


def test_float_element_size_is_read(tmp_path: Path) -> None:
    vals = np.arange(2 * 2 * 3 * 4, dtype="<f4").reshape(2, 2, 3, 4) / 10
    p = tmp_path / "f.rti"
    p.write_bytes(b"#HSH1.2\n# a comment\n3\n2 2 3\n4 2 4\n" + np.ones(4, "<f4").tobytes()
                  + np.zeros(4, "<f4").tobytes() + vals.tobytes())
    np.testing.assert_allclose(read_rti(p).coefficients(), vals)


def test_other_models_are_projected(tmp_path: Path) -> None:
    from cbm.models import get

    ptm = get("ptm").fit(_fit_input())
    d = rti_from_model(ptm, order=3)
    back = model_from_rti(d)
    l = _lights()[:4]
    assert np.abs(back.render(l) - ptm.render(l)).mean() < 0.02


GOOD = (b"#HSH1.2\r\n3\r\n2 2 3\r\n4 2 1\r\n" + np.ones(4, "<f4").tobytes() + np.zeros(4, "<f4").tobytes()
        + bytes(48))


@pytest.mark.parametrize(
    ("blob", "match"),
    [
        (b"", "not an HSH"),
        (b"PTM_1.2\n" + GOOD, "not an HSH"),
        (GOOD[:-1], "truncated .rti payload"),
        (GOOD[:20], "truncated .rti header"),
        (GOOD.replace(b"\r\n3\r\n", b"\r\n2\r\n", 1), "type 2"),
        (GOOD.replace(b"2 2 3", b"2 2 1"), "1 bands"),
        (GOOD.replace(b"2 2 3", b"0 2 3"), "outside 1.."),
        (GOOD.replace(b"2 2 3", b"70000 70000 3"), "outside 1.."),
        (GOOD.replace(b"2 2 3", b"60000 4000 3"), "truncated .rti payload"),
        (GOOD.replace(b"2 2 3", b"2 x 3"), "3 integers"),
        (GOOD.replace(b"4 2 1", b"5 2 1"), "5 HSH terms"),
        (GOOD.replace(b"4 2 1", b"4 2 2"), "element size 2"),
        (GOOD.replace(np.ones(4, "<f4").tobytes(), np.full(4, np.inf, "<f4").tobytes()), "non-finite"),
    ],
)
def test_malformed_files_raise_one_line_input_errors(tmp_path: Path, blob: bytes, match: str) -> None:
    p = tmp_path / "bad.rti"
    p.write_bytes(blob)
    with pytest.raises(InputError, match=match) as e:
        read_rti(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_good_fixture_reads(tmp_path: Path) -> None:
    p = tmp_path / "good.rti"
    p.write_bytes(GOOD)
    assert read_rti(p).coeff.shape == (2, 2, 3, 4)
    with pytest.raises(InputError, match="no such file"):
        read_rti(tmp_path / "absent.rti")
