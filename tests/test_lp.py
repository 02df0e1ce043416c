"""`.lp` light-position files: tolerant reading, strict writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.errors import InputError
from cbm.io.lp import apply_intensities, read_intensities, read_lp, write_lp


def _w(tmp_path: Path, text: str, name: str = "lights.lp") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8"))
    return p


def test_plain_file_with_count(tmp_path: Path) -> None:
    p = _w(tmp_path, "2\nimg_0.jpg 0 0 1\nimg_1.jpg 0.6 0.0 0.8\n")
    lp = read_lp(p)
    assert lp.names == ("img_0.jpg", "img_1.jpg")
    assert lp.paths == (tmp_path / "img_0.jpg", tmp_path / "img_1.jpg")
    np.testing.assert_allclose(lp.directions, np.array([[0, 0, 1], [0.6, 0, 0.8]]), atol=1e-12)
    assert lp.intensities is None
    assert len(lp) == 2


def test_no_count_line_decimal_commas_non_unit_comments_crlf_bom(tmp_path: Path) -> None:
    text = "\ufeff# exported by someone\r\n\r\na.tif 0,3 0,0 0,4\r\n  b.tif\t-2 0 0,000\r\n"
    lp = read_lp(_w(tmp_path, text))
    assert lp.names == ("a.tif", "b.tif")
    np.testing.assert_allclose(lp.directions, np.array([[0.6, 0, 0.8], [-1, 0, 0]]), atol=1e-12)


def test_surplus_rows_beyond_the_count_are_ignored(tmp_path: Path) -> None:
    lp = read_lp(_w(tmp_path, "1\na.png 0 0 1\nb.png 1 0 0\n"))
    assert lp.names == ("a.png",)
    assert lp.directions.shape == (1, 3)


def test_paths_are_relative_to_the_lp_and_windows_paths_resolve_beside_it(tmp_path: Path) -> None:
    sub = tmp_path / "capture"
    sub.mkdir()
    text = "3\nframes/a.jpg 0 0 1\nC:\\Users\\x\\jpeg-exports\\b.jpg 0 0 1\nsub\\c.jpg 0 0 1\n"
    lp = read_lp(_w(sub, text))
    assert lp.paths == (sub / "frames" / "a.jpg", sub / "b.jpg", sub / "sub" / "c.jpg")


def test_names_with_spaces_and_exponents(tmp_path: Path) -> None:
    lp = read_lp(_w(tmp_path, "my image 1.jpg 1e-1 0 -0.1E+0\n"))
    assert lp.names == ("my image 1.jpg",)
    np.testing.assert_allclose(lp.directions, [[np.sqrt(0.5), 0, -np.sqrt(0.5)]])


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("2\na.jpg 0 0 1\nb.jpg 0 x 1\n", ":3:"),  # bad number, line 3
        ("a.jpg 0 0 1\nb.jpg 0 1\n", ":2:"),  # too few fields
        ("a.jpg 0 0 0\n", ":1:"),  # zero vector
        ("# c\na.jpg nan 0 1\n", ":2:"),  # non-finite (not a number token)
        ("a.jpg 1e999 0 1\n", ":1:"),  # overflows to inf
        ("3\na.jpg 0 0 1\n", "count line says 3"),  # truncated
        ("0\n", "outside 1.."),
        ("99999999999\na.jpg 0 0 1\n", "outside 1.."),
        ("\n# only a comment\n", "empty file"),
    ],
)
def test_bad_rows_name_file_and_line(tmp_path: Path, text: str, where: str) -> None:
    p = _w(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_lp(p)
    msg = str(e.value)
    assert str(p) in msg and where in msg
    assert "\n" not in msg


def test_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_lp(tmp_path / "absent.lp")
    p = tmp_path / "bin.lp"
    p.write_bytes(b"1\na.jpg 0 0 1\x00\n")
    with pytest.raises(InputError, match="binary"):
        read_lp(p)


def test_diligent_intensities_beside_the_lp_are_read_and_applied(tmp_path: Path) -> None:
    _w(tmp_path, "2\na.png 0 0 1\nb.png 0 1 1\n")
    (tmp_path / "light_intensities.txt").write_text("1.0 2.0 4.0\n0,5 0,5 0,5\n")
    lp = read_lp(tmp_path / "lights.lp")
    np.testing.assert_array_equal(lp.intensities, [[1, 2, 4], [0.5, 0.5, 0.5]])
    stack = np.ones((2, 2, 3, 3), np.float32)
    out = apply_intensities(stack, lp.intensities)
    np.testing.assert_allclose(out[0, 0, 0], [1, 0.5, 0.25])
    np.testing.assert_allclose(out[1, 1, 2], [2, 2, 2])
    grey = apply_intensities(np.ones((2, 1, 1, 1), np.float32), lp.intensities)
    np.testing.assert_allclose(grey[:, 0, 0, 0], [3 / 7, 2])
    assert read_lp(tmp_path / "lights.lp", intensities=False).intensities is None


def test_intensity_errors(tmp_path: Path) -> None:
    p = tmp_path / "i.txt"
    p.write_text("1 1 1\n")
    with pytest.raises(InputError, match="1 intensity rows for 2 lights"):
        read_intensities(p, 2)
    p.write_text("1 0 1\n")
    with pytest.raises(InputError, match=":1:"):
        read_intensities(p, 1)
    with pytest.raises(ValueError, match="do not match"):
        apply_intensities(np.ones((3, 1, 1, 3)), np.ones((2, 3)))


def test_write_then_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(7, 3))
    d[:, 2] = np.abs(d[:, 2])
    names = [f"img_{i:03d}.png" for i in range(7)]
    p = tmp_path / "out.lp"
    write_lp(p, names, d * 3.0)
    text = p.read_text(encoding="ascii")
    assert text.splitlines()[0] == "7"
    assert "," not in text
    lp = read_lp(p)
    assert lp.names == tuple(names)
    np.testing.assert_allclose(lp.directions, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-8)


@pytest.mark.parametrize("bad", ["with space.png", "caf\u00e9.png", "", "#x.png"])
def test_write_rejects_names_other_tools_cannot_read(tmp_path: Path, bad: str) -> None:
    with pytest.raises(InputError, match="ASCII without spaces"):
        write_lp(tmp_path / "x.lp", [bad], np.array([[0.0, 0.0, 1.0]]))
    assert not (tmp_path / "x.lp").exists()


def test_write_rejects_bad_shapes(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        write_lp(tmp_path / "x.lp", ["a.png"], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-zero"):
        write_lp(tmp_path / "x.lp", ["a.png"], np.zeros((1, 3)))
