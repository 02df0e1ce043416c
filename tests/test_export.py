"""`cbm export` and `load_any`: a fitted model folder -> .ptm/.rti/Relight, and the files load back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.cli import main
from cbm.io.loaders import DecodedModel, load_any, sniff

H, W = 6, 9


def _model_folder(tmp_path: Path, kind: str) -> Path:
    from cbm.data import FitInput
    from cbm.fit import fit_model
    from cbm.io.modelfile import save_model

    rng = np.random.default_rng(2)
    az = np.deg2rad(np.arange(0, 360, 24))
    el = np.deg2rad(np.tile([20.0, 45.0, 70.0], 5))
    l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    n = rng.normal(size=(H, W, 3)) * 0.2 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    alb = rng.uniform(0.3, 0.9, (H, W, 3))
    imgs = (np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)[..., None] * alb[None]).astype(np.float32)
    folder = tmp_path / f"{kind}.model"
    save_model(fit_model(FitInput(light_dirs=l, direct=imgs), kind), folder)
    return folder


LIGHTS = np.array([[0.0, 0.0, 1.0], [0.4, -0.3, np.sqrt(0.75)], [-0.5, 0.5, np.sqrt(0.5)]])


@pytest.mark.parametrize(("kind", "fmt", "ext"), [("ptm", "ptm", ".ptm"), ("hsh3", "rti", ".rti")])
def test_linear_export_loads_back_and_renders_the_same(tmp_path: Path, kind: str, fmt: str, ext: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    folder = _model_folder(tmp_path, kind)
    out = tmp_path / f"x{ext}"
    assert main(["export", str(folder), "--format", fmt, "--out", str(out), "--encoding", "linear"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert sniff(out) == fmt
    ref = load_any(folder)
    back = load_any(out, encoding="linear")
    assert back.shape == ref.shape and back.encoding == "linear"
    err = np.abs(back.render(LIGHTS) - ref.render(LIGHTS)).max()
    assert 0 < err < 0.01  # quantization only


@pytest.mark.parametrize("fmt", ["ptm", "rti"])
def test_srgb_export_renders_as_rtiviewer_shows_the_model(tmp_path: Path, fmt: str) -> None:
    folder = _model_folder(tmp_path, "ptm")
    out = tmp_path / f"x.{fmt}"
    assert main(["export", str(folder), "--format", fmt, "--out", str(out)]) == 0
    back = load_any(out)  # default: the file holds sRGB values
    assert isinstance(back.fitted, DecodedModel) and back.encoding == "srgb"
    from cbm.model import linear_to_srgb

    ref = load_any(folder)
    want = linear_to_srgb(ref.render(LIGHTS, encoded=False))
    got = back.render(LIGHTS)  # encoded: what the file's viewer displays
    # a refit: a polynomial of sRGB values is not the linear polynomial encoded, so this is a fit error
    assert np.abs(got - want).mean() < 0.03
    assert np.abs(got - ref.render(LIGHTS, encoded=False)).mean() > 0.05  # really sRGB, not linear
    lin = back.render(LIGHTS, encoded=False)
    assert np.abs(lin - ref.render(LIGHTS, encoded=False)).mean() < 0.04


def test_ptm_to_rti_and_relight_from_a_file(tmp_path: Path) -> None:
    folder = _model_folder(tmp_path, "ptm")
    ptm = tmp_path / "a.ptm"
    assert main(["export", str(folder), "--format", "ptm", "--out", str(ptm)]) == 0
    rti = tmp_path / "a.rti"
    assert main(["export", str(ptm), "--format", "rti", "--out", str(rti)]) == 0
    web = tmp_path / "web"
    assert main(["export", str(ptm), "--format", "relight", "--out", str(web)]) == 0
    assert (web / "info.json").is_file() and (web / "plane_0.jpg").is_file()
    a, b = load_any(ptm), load_any(rti)
    assert np.abs(a.render(LIGHTS) - b.render(LIGHTS)).mean() < 0.02


def test_errors_are_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.ptm"
    bad.write_bytes(b"PTM_1.2\nPTM_FORMAT_RGB\n4\n4\n1 1 1 1 1 1\n0 0 0 0 0 0\n" + bytes(10))
    assert main(["export", str(bad), "--format", "rti", "--out", str(tmp_path / "o.rti")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cbm: error: ") and "truncated PTM payload" in err and err.count("\n") == 1
    (tmp_path / "junk.bin").write_bytes(b"hello")
    with pytest.raises(Exception, match="not a model folder"):
        load_any(tmp_path / "junk.bin")
    assert main(["export", str(tmp_path / "nothing"), "--format", "ptm", "--out", "x.ptm"]) == 2
