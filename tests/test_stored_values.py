"""The stored 8-bit codes a reader hands to an encoded-space fit: the same fit, bitwise, as re-encoding the
linear stack; never paired with images they did not come from; the fast kernels equal their fallbacks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cbm.data import FitInput, all_below
from cbm.fit import fit_model
from cbm.fitspace import encode, fitted_values, lookup
from cbm.io.images import write_image
from cbm.io.inputs import read_input
from cbm.io.lp import write_lp
from cbm.lights import directions, hemisphere
from cbm.linear import _apply


def _capture(tmp_path: Path, n: int = 12, intensities: bool = False) -> Path:
    """An 8-bit sRGB PNG capture (lossless, so the codes are known) with saturated samples."""
    rng = np.random.default_rng(7)
    dirs = directions(hemisphere(n))
    names = []
    for i in range(n):
        a = rng.integers(0, 256, (21, 17, 3)).astype(np.uint8)
        a[3 + i % 5, 2:6, i % 3] = 255  # saturated in one channel
        names.append(f"i{i:02d}.png")
        write_image(tmp_path / names[-1], a, fsync=False)
    write_lp(tmp_path / "a.lp", names, dirs)
    if intensities:
        (tmp_path / "light_intensities.txt").write_text("".join("1 1.5 2\n" for _ in range(n)))
    return tmp_path / "a.lp"


def _without(inp: FitInput) -> FitInput:
    return replace(inp, stored=None)


def test_reader_keeps_the_codes_the_stack_decodes_from(tmp_path: Path) -> None:
    inp = read_input(_capture(tmp_path))
    st = inp.stored_codes()
    assert st is not None and st.codes.dtype == np.uint8
    np.testing.assert_array_equal(inp.direct, st.table[st.codes])
    assert (st.codes == 255).any() and not inp.valid.all()


@pytest.mark.parametrize("kind", ["ptm", "ptm-lrgb", "hsh3", "rbf"])
def test_encoded_fit_from_codes_is_bitwise_the_re_encoded_fit(tmp_path: Path, kind: str) -> None:
    inp = read_input(_capture(tmp_path))
    assert inp.encoding == "srgb"
    fast, slow = fit_model(inp, kind, tile_pixels=64), fit_model(_without(inp), kind, tile_pixels=64)
    assert fast.fitted.space == "encoded"
    for name, a in fast.fitted.arrays().items():
        np.testing.assert_array_equal(a, slow.fitted.arrays()[name], err_msg=name)
    dirs = directions(hemisphere(5))
    np.testing.assert_array_equal(fast.render(dirs), slow.render(dirs))


def test_fitted_values_and_saturated_samples_match(tmp_path: Path) -> None:
    inp = read_input(_capture(tmp_path))
    for sat in ("fit", "mask"):
        a_inp, a = fitted_values(inp, "encoded", sat)
        b_inp, b = fitted_values(_without(inp), "encoded", sat)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, encode(inp.direct))
        np.testing.assert_array_equal(a_inp.valid, b_inp.valid)
    assert fitted_values(inp, "encoded", "fit")[0].valid.all()  # the saturated samples count again


def test_codes_follow_slices_and_are_dropped_with_other_images(tmp_path: Path) -> None:
    inp = read_input(_capture(tmp_path))
    for part in (inp.rows(3, 9), inp.lights([0, 4, 5]), inp.strided(2), replace(inp, core=(0, 1))):
        st = part.stored_codes()
        assert st is not None
        np.testing.assert_array_equal(part.direct, st.table[st.codes])
    assert replace(inp, direct=inp.direct.copy()).stored_codes() is None
    assert inp.with_components(inp.direct * 2, None).stored_codes() is None
    assert inp.with_components(inp.direct, inp.direct).stored_codes() is None  # separated: no codes


def test_no_codes_where_the_stack_is_not_the_files_values(tmp_path: Path) -> None:
    inp = read_input(_capture(tmp_path, intensities=True))  # divided by the light intensities
    assert inp.stored_codes() is None


@pytest.mark.parametrize(("shape", "dtype"), [((3, 8, 6, 3), np.uint8), ((2, 5, 4, 1), np.uint16),
                                              ((2, 5, 4, 4), np.uint8), ((2, 5, 4, 5), np.uint8),
                                              ((5, 7, 3), np.uint8)])
def test_all_below_is_the_channel_test(shape: tuple[int, ...], dtype: type) -> None:
    top = int(np.iinfo(dtype).max)
    a = np.random.default_rng(1).integers(top - 4, top + 1, shape).astype(dtype)
    for limit in (0, top - 2, top, top + 1):
        np.testing.assert_array_equal(all_below(a, limit), (a < limit).all(axis=-1))
    band = a[:, 1:4] if a.ndim == 4 else a[1:4]  # not contiguous
    np.testing.assert_array_equal(all_below(band, top), (band < top).all(axis=-1))
    out = np.zeros(shape[:-1], bool).T.copy().T  # an out that is not C-contiguous: the numpy passes
    np.testing.assert_array_equal(all_below(a, top, out=out), (a < top).all(axis=-1))


@pytest.mark.parametrize("shape", [(3, 9, 5, 3), (2, 600, 300, 1), (2, 4, 3, 5), (4, 6)])
def test_lookup_is_the_table_indexed(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(2)
    codes = rng.integers(0, 256, shape).astype(np.uint8)
    table = rng.normal(size=256).astype(np.float32)
    np.testing.assert_array_equal(lookup(codes, table), table[codes])
    if codes.ndim == 4:
        band = codes[:, 1:3]
        np.testing.assert_array_equal(lookup(band, table), table[band])


@pytest.mark.parametrize("c", [1, 3])
def test_apply_transposed_copy_is_the_product(c: int) -> None:
    rng = np.random.default_rng(4)
    m = rng.normal(size=(6, 11)).astype(np.float32)
    vals = rng.normal(size=(11, 37, c)).astype(np.float32)
    want = np.einsum("kn,npc->pkc", m, vals)
    np.testing.assert_allclose(_apply(m, vals), want, rtol=1e-5, atol=1e-5)
    out = np.empty((37, 6, c), np.float32)
    assert _apply(m, vals, out=out) is out
    np.testing.assert_array_equal(out, _apply(m, vals))
    strided = np.empty((37, 6, 2 * c), np.float32)[..., ::2]  # the fallback copy
    np.testing.assert_array_equal(_apply(m, vals, out=strided), out)
