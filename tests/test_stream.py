"""The streamed fit of ptm/hsh on 8-bit sRGB files (cbm.stream) is the stack fit's model, without the stack."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm import stream
from cbm.errors import InputError
from cbm.fit import fit_model
from cbm.io.images import write_image
from cbm.io.inputs import read_input
from cbm.io.lp import write_lp
from cbm.lights import directions, hemisphere

H, W = 13, 11


def _capture(folder: Path, lights: np.ndarray, ext: str = "png", seed: int = 0) -> Path:
    """8-bit sRGB images of a smooth shaded surface with saturated and black samples, and their .lp."""
    rng = np.random.default_rng(seed)
    n = rng.normal([0, 0, 1], 0.3, (H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.uniform(0.2, 1.4, (H, W, 3))  # some samples clip at 255
    names = []
    for i, l in enumerate(lights):
        lin = np.clip(albedo * np.maximum(n @ l, 0.0)[..., None], 0, 1)
        codes = np.round(np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055) * 255)
        names.append(f"img_{i:02d}.{ext}")
        write_image(folder / names[-1], codes.astype(np.uint8), fsync=False)
    write_lp(folder / "dirs.lp", names, lights)
    return folder / "dirs.lp"


def _same_model(got, want) -> None:  # type: ignore[no-untyped-def]
    assert got is not None and got.kind == want.kind and got.info["streamed"] is True
    a, b = got.fitted, want.fitted
    assert a.coef.shape == b.coef.shape and a.coef.dtype == np.float32
    assert np.abs(a.coef - b.coef).max() <= 2e-6 * max(1.0, float(np.abs(b.coef).max()))  # float32 rounding
    np.testing.assert_array_equal(a.level, b.level)
    assert a.params == b.params and a.diagnostics == b.diagnostics and a.space == b.space == "encoded"
    assert got.shape == want.shape and got.encoding == want.encoding == "srgb" and got.names == want.names
    np.testing.assert_array_equal(got.light_dirs, want.light_dirs)


@pytest.mark.parametrize("kind", stream.KINDS)
def test_streamed_fit_is_the_stack_fit(kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In several batches (the last one shorter) and bands (the last one shorter), and in one of each."""
    lp = _capture(tmp_path, directions(hemisphere(17)))
    want = fit_model(read_input(lp), kind)
    for batch_bytes, band, workers in ((1, 40, 2), (1 << 30, 1 << 12, 1)):
        monkeypatch.setattr(stream, "BATCH_BYTES", batch_bytes)
        monkeypatch.setattr(stream, "BATCH", (5, 64))  # 17 images: batches of 5, 5, 5 and 2
        monkeypatch.setattr(stream, "BAND_PIXELS", band)
        _same_model(stream.fit_streamed(lp, kind, workers=workers), want)


def test_streamed_fit_of_a_ring_takes_the_fallback_basis(tmp_path: Path) -> None:
    """Lights at one elevation: the full PTM is not identifiable, every pixel takes the azimuthal level."""
    lp = _capture(tmp_path, directions([(a, 40.0) for a in range(0, 360, 30)]), ext="jpg")
    want = fit_model(read_input(lp), "ptm")
    got = stream.fit_streamed(lp, "ptm")
    _same_model(got, want)
    assert got is not None and (got.fitted.level == 1).all()


def test_streamed_fit_declines_what_it_does_not_fit(tmp_path: Path) -> None:
    lights = directions(hemisphere(9))
    lp = _capture(tmp_path, lights)
    assert stream.fit_streamed(lp, "cbm") is None and stream.fit_streamed(tmp_path, "ptm") is None
    (tmp_path / "light_intensities.txt").write_text("1 1 1\n" * len(lights))
    assert stream.fit_streamed(lp, "ptm") is None  # divided values are not the files' codes
    sixteen = tmp_path / "sixteen"
    sixteen.mkdir()
    write_image(sixteen / "a.png", np.full((H, W, 3), 300, np.uint16), fsync=False)
    write_lp(sixteen / "dirs.lp", ["a.png"], lights[:1])
    assert stream.fit_streamed(sixteen / "dirs.lp", "ptm") is None  # linear 16-bit: saturated samples masked


def test_streamed_fit_names_the_bad_file(tmp_path: Path) -> None:
    lp = _capture(tmp_path, directions(hemisphere(9)))
    write_image(tmp_path / "img_04.png", np.zeros((H + 1, W, 3), np.uint8), fsync=False)
    with pytest.raises(InputError, match=r"img_04\.png: image is \(14, 11, 3\), the first one was \(13, 11, 3\)"):
        stream.fit_streamed(lp, "ptm")
    write_image(tmp_path / "img_04.png", np.zeros((H, W, 3), np.uint16), fsync=False)
    with pytest.raises(InputError, match=r"img_04\.png: linear-encoded, but img_00\.png is srgb"):
        stream.fit_streamed(lp, "ptm")


def test_cbm_fit_streams_a_jpeg_ptm(tmp_path: Path) -> None:
    """`cbm fit X.lp --model ptm` on JPEGs takes the streamed fit: the model file holds the stack fit's model."""
    from cbm.cli import main
    from cbm.io.modelfile import load_model

    lp = _capture(tmp_path, directions(hemisphere(12)), ext="jpg")
    assert main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m.model"), "--no-progress"]) == 0
    got = load_model(tmp_path / "m.model", mmap=False)
    _same_model(got, fit_model(read_input(lp), "ptm"))
    assert got.info["source"] == str(lp)
