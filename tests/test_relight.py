"""Relight/OpenLIME export: info.json fields, plane order, and a render from the planes (Relight's formulas,
written out here) that matches the model within the JPEG error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbm.io.relight import read_relight_planes, write_relight

H, W = 8, 12


def _fit_input():
    from cbm.data import FitInput

    rng = np.random.default_rng(5)
    az = np.deg2rad(np.arange(0, 360, 24))
    el = np.deg2rad(np.tile([20.0, 45.0, 70.0], 5))
    l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    yy, xx = np.mgrid[0:H, 0:W] / 10.0
    n = np.stack([np.sin(xx * 2), np.cos(yy * 3) * 0.3, np.ones_like(xx)], axis=2)  # smooth: JPEG-friendly
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    alb = 0.3 + 0.5 * rng.uniform(0.8, 1.0, (1, 1, 3)) * np.ones((H, W, 3))
    imgs = (np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)[..., None] * alb[None]).astype(np.float32)
    return FitInput(light_dirs=l, direct=imgs)


def _relight_render(info: dict, planes: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Relight's Rti::render for ptm/hsh, rgb/lrgb, in full-scale-1 units (no clamping)."""
    lx, ly, lz = light
    if info["type"] == "ptm":
        wts = np.array([1, lx, ly, lx * lx, lx * ly, ly * ly])  # monomials by degree
    else:
        phi = np.arctan2(ly, lx) % (2 * np.pi)
        theta = min(np.arccos(lz), np.pi / 2 - 0.01)
        ct, cp = np.cos(theta), np.cos(phi)
        s = np.sqrt(ct - ct * ct)
        pi = np.pi
        sp, q = np.sin(phi), ct * ct - ct
        wts = np.array([1 / np.sqrt(2 * pi), np.sqrt(6 / pi) * cp * s, np.sqrt(3 / (2 * pi)) * (2 * ct - 1),
                        np.sqrt(6 / pi) * s * sp, np.sqrt(30 / pi) * np.cos(2 * phi) * q,
                        np.sqrt(30 / pi) * cp * (2 * ct - 1) * s, np.sqrt(5 / (2 * pi)) * (1 + 6 * q),
                        np.sqrt(30 / pi) * (2 * ct - 1) * s * sp, np.sqrt(30 / pi) * q * np.sin(2 * phi)])
    if info["colorspace"] == "rgb":
        out = np.zeros(planes.shape[:2] + (3,))
        for p in range(info["nplanes"]):
            out[..., p % 3] += wts[p // 3] * planes[..., p]
        return out
    lum = sum(wts[p - 3] * planes[..., p] for p in range(3, info["nplanes"]))
    return lum[..., None] * planes[..., :3]


@pytest.mark.parametrize(("kind", "basis", "colorspace"), [("ptm", "ptm", "rgb"), ("ptm-lrgb", "ptm", "lrgb"),
                                                           ("hsh3", "hsh", "rgb")])
def test_relight_folder_renders_like_the_model(tmp_path: Path, kind: str, basis: str,
                                               colorspace: str) -> None:
    from cbm.models import get

    model = get(kind).fit(_fit_input())
    path = write_relight(tmp_path / "web", model, basis=basis, colorspace=colorspace, encoding="linear")
    info = json.loads(path.read_text())
    assert (info["type"], info["colorspace"], info["width"], info["height"]) == (basis, colorspace, W, H)
    assert info["nplanes"] == ({"ptm": 18, "hsh": 27}[basis] if colorspace == "rgb" else 9)
    assert len(info["materials"][0]["scale"]) == info["nplanes"] == len(info["materials"][0]["bias"])
    njpegs = (info["nplanes"] + 2) // 3
    names = sorted(p.name for p in (tmp_path / "web").glob("plane_*.jpg"))
    assert names == [f"plane_{k}.jpg" for k in range(njpegs)]
    info2, planes = read_relight_planes(tmp_path / "web")
    lights = np.array([[0.0, 0.0, 1.0], [0.5, 0.3, np.sqrt(1 - 0.34)], [-0.6, 0.1, np.sqrt(1 - 0.37)]])
    for l in lights:
        want = model.render(l[None])[0]
        got = _relight_render(info2, planes, l)
        err = np.abs(got - want)
        assert err.max() < 0.04, err.max()  # JPEG q95 of smooth coefficient planes
        assert err.mean() < 0.01


def test_relight_rejects_bad_choices(tmp_path: Path) -> None:
    from cbm.errors import InputError
    from cbm.models import get

    model = get("ptm").fit(_fit_input())
    with pytest.raises(InputError, match="basis"):
        write_relight(tmp_path / "x", model, basis="rbf")
    with pytest.raises(InputError, match="rgb"):
        write_relight(tmp_path / "x", model, basis="hsh", colorspace="lrgb")
    with pytest.raises(InputError, match="no info.json"):
        read_relight_planes(tmp_path / "nothing")
