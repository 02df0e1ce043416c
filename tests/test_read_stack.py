"""read_stack: threaded decode into one stack, 8-bit through a table, bitwise the per-file formula."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.errors import InputError
from cbm.io.images import read_image, srgb_to_linear, to_float, write_image
from cbm.io.inputs import SATURATION, read_stack


def _images(tmp_path: Path, ext: str, dtype: type, n: int = 5) -> list[Path]:
    rng = np.random.default_rng(3)
    top = np.iinfo(dtype).max
    paths = []
    for i in range(n):
        a = rng.integers(0, top + 1, (9, 7, 3)).astype(dtype)
        a[0, i % 7, i % 3] = top  # one saturated sample per image, in a different channel
        p = tmp_path / f"f{i}.{ext}"
        write_image(p, a, fsync=False)
        paths.append(p)
    return paths


@pytest.mark.parametrize(("ext", "dtype", "enc"), [("png", np.uint8, "srgb"), ("jpg", np.uint8, "srgb"),
                                                   ("png", np.uint16, "linear")])
@pytest.mark.parametrize("workers", [1, 3])
def test_values_and_mask_are_the_per_file_formula(tmp_path: Path, ext: str, dtype: type, enc: str,
                                                  workers: int) -> None:
    paths = _images(tmp_path, ext, dtype)
    stack, valid, got_enc = read_stack(paths, workers=workers)
    assert got_enc == enc
    for i, p in enumerate(paths):
        f = to_float(read_image(p))
        want = srgb_to_linear(f) if enc == "srgb" else f
        np.testing.assert_array_equal(stack[i], want)
        np.testing.assert_array_equal(valid[i], ~(f >= SATURATION).any(axis=-1))
        if ext == "png":  # lossless: the saturated sample written is found
            assert not valid[i, 0, i % 7]
    assert valid.any()


def test_first_bad_file_in_order_is_named(tmp_path: Path) -> None:
    paths = _images(tmp_path, "png", np.uint8, n=6)
    odd = tmp_path / "odd.png"
    write_image(odd, np.zeros((4, 4, 3), np.uint8), fsync=False)
    wide = tmp_path / "wide.png"
    write_image(wide, np.zeros((4, 4, 3), np.uint16), fsync=False)
    with pytest.raises(InputError, match=r"odd\.png: image is \(4, 4, 3\), the first one was \(9, 7, 3\)"):
        read_stack([*paths[:3], odd, *paths[3:], wide], workers=3)
    with pytest.raises(InputError, match=r"wide\.png: linear-encoded, but f0\.png is srgb"):
        read_stack([*paths, wide, odd], workers=3)


def test_nonfinite_pixels_still_masked() -> None:
    d = np.ones((2, 3, 4, 3), np.float32)
    d[1, 2, 3, 1] = np.nan
    d[0, 0, 0, 2] = np.inf
    inp = make_fit_input(np.tile([0.0, 0.0, 1.0], (2, 1)), d)
    assert inp.valid is not None and int((~inp.valid).sum()) == 2
    assert not inp.valid[1, 2, 3] and not inp.valid[0, 0, 0] and np.isfinite(inp.direct).all()
    assert make_fit_input(np.tile([0.0, 0.0, 1.0], (2, 1)), np.ones((2, 3, 4, 3), np.float32)).valid is None


def test_finiteness_is_one_reduction_and_an_overflowing_sum_still_gives_the_right_answer() -> None:
    """all_finite: False for any NaN or infinity (also +inf and -inf together); for finite values whose sum
    overflows it says False, and its callers' slow paths then give what the values are (no mask, unchanged)."""
    from cbm.data import all_finite
    from cbm.models import apply_intensities

    a = np.ones((2, 3, 4, 3), np.float32)
    assert all_finite(a) and all_finite(np.zeros((0, 3), np.float32))
    for bad in ([np.nan], [np.inf], [-np.inf], [np.inf, -np.inf]):
        b = a.copy()
        b.flat[[5, 17][:len(bad)]] = bad
        assert not all_finite(b)
    huge = np.full((2, 3, 4, 3), 3e38, np.float32)  # finite, but the sum overflows
    assert not all_finite(huge)
    inp = make_fit_input(np.tile([0.0, 0.0, 1.0], (2, 1)), huge)
    assert inp.valid is None  # no sample masked
    assert np.array_equal(apply_intensities(huge, None, False), huge)
