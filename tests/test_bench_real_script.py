"""bench/real.py on synthetic captures laid out like the real ones: skips cleanly without data, refuses the
reserved RealRTI items, reports a listed image that is missing, and scores exact data near-perfectly."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cbm.errors import InputError
from cbm.io.images import write_image
from cbm.models.ptm import ptm_basis
from tests.conftest import load_bench

H, W = 10, 12


@pytest.fixture(scope="module")
def real():
    return load_bench("real.py")


def _lights(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 0.95 - i / n * 0.7
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _rti_item(root: Path, name: str, n: int = 18, missing: tuple[int, ...] = ()) -> Path:
    """An item folder: dirs.lp + 8-bit JPEG-like PNGs whose stored values are an exact PTM polynomial."""
    folder = root / "RealRTI" / name
    folder.mkdir(parents=True)
    l = _lights(n)
    rng = np.random.default_rng(0)
    coef = rng.normal(scale=0.05, size=(H, W, 6, 3))
    coef[:, :, 5] += 0.5
    enc = np.einsum("nk,hwkc->nhwc", ptm_basis(l), coef)
    lines = [str(n)]
    for i in range(n):
        lines.append(f"image{i:02d}.png {l[i, 0]:.6f} {l[i, 1]:.6f} {l[i, 2]:.6f}")
        if i not in missing:
            write_image(folder / f"image{i:02d}.png", np.round(np.clip(enc[i], 0, 1) * 255).astype(np.uint8))
    (folder / "dirs.lp").write_text("\n".join(lines) + "\n")
    return folder


def test_no_cache_skips_in_one_line(real, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert real.main(["--data", str(tmp_path / "absent")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "skipped" in out[0]
    (tmp_path / "empty").mkdir()
    assert real.main(["--data", str(tmp_path / "empty")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "no RealRTI or DiLiGenT" in out[0]


def test_reserved_items_are_refused(real, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _rti_item(tmp_path, "item3", n=8)
    with pytest.raises(InputError, match="reserved"):
        real.read_realrti_item(folder)
    assert real.main(["--data", str(tmp_path), "--items", "item3", "--out", str(tmp_path / "o")]) == 2
    assert "reserved" in capsys.readouterr().err
    assert len(real.read_realrti_item(folder, reserved=True).index) == 8  # only with the explicit flag


def test_missing_image_is_reported_and_the_split_keeps_dirs_lp_order(real, tmp_path: Path) -> None:
    folder = _rti_item(tmp_path, "item2", n=18, missing=(9,))
    said: list[str] = []
    cap = real.read_realrti_item(folder, log=said.append)
    assert len(said) == 1 and "image09.png" in said[0] and "missing" in said[0]
    assert len(cap.index) == 17 and 9 not in cap.index.tolist()
    held = cap.index[cap.held_out(6, 3)].tolist()
    assert held == [3, 15]  # light 9 (i % 6 == 3) was listed but is absent; the others keep their index
    again = real.read_realrti_item(folder, log=said.append)  # from the .npy cache
    np.testing.assert_array_equal(again.images, cap.images)
    assert (folder.parent / ".npy-cache" / "item2.npy").is_file()


def test_exact_ptm_data_scores_near_perfectly_in_the_encoded_space(real, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    _rti_item(tmp_path, "item2", n=24)
    out = tmp_path / "out"
    argv = ["--data", str(tmp_path), "--items", "item2", "--models", "ptm,ptm:linear", "--out", str(out)]
    assert real.main(argv) == 0
    printed = capsys.readouterr().out
    assert "rl-PTM" in printed and "29.32" in printed  # relight-cli's reference for item 2
    with open(out / "real.csv", newline="") as f:
        rows = {r["model"]: r for r in csv.DictReader(f)}
    assert float(rows["ptm"]["psnr"]) > 45  # the stored values are a PTM: only 8-bit rounding left
    assert float(rows["ptm:linear"]["psnr"]) < float(rows["ptm"]["psnr"]) - 5  # linear fits cannot
    assert rows["ptm"]["space"] == "encoded" and rows["ptm:linear"]["space"] == "linear"
    assert (out / "real_RealRTI_item2.png").is_file()


def test_diligent_object_rmse_inside_the_mask(real, tmp_path: Path) -> None:
    folder = tmp_path / "DiLiGenT" / "bearPNG"
    folder.mkdir(parents=True)
    n = 24
    l = _lights(n)
    rng = np.random.default_rng(1)
    coef = rng.normal(scale=0.03, size=(H, W, 6, 3))
    coef[:, :, 5] += 0.3
    inten = rng.uniform(0.8, 1.2, (n, 3))
    lin = np.einsum("nk,hwkc->nhwc", ptm_basis(l), coef) * inten[:, None, None, :]
    names = [f"{i + 1:03d}.png" for i in range(n)]
    for nm, img in zip(names, lin, strict=True):
        write_image(folder / nm, np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16))
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", l)
    np.savetxt(folder / "light_intensities.txt", inten)
    mask = np.zeros((H, W), np.uint8)
    mask[2:8, 3:10] = 255
    write_image(folder / "mask.png", mask)
    cap = real.read_diligent_object(folder)
    assert cap.encoding == "linear" and int(cap.mask.sum()) == 42
    rows, _ = real.run_capture(cap, ["ptm", "rbf"], 8, 7, log=lambda s: None)
    by = {r["model"]: r for r in rows}
    assert by["ptm"]["held_lights"] == 3 and by["ptm"]["space"] == "linear"
    assert by["ptm"]["rmse8"] < 0.05  # exact PTM data after dividing by the intensities: 16-bit rounding
    assert by["rbf"]["rmse8"] > by["ptm"]["rmse8"]


def test_response_study_finds_the_curve_the_files_were_written_with(real, tmp_path: Path) -> None:
    n = 30
    l = _lights(n)
    rng = np.random.default_rng(3)
    nrm = rng.normal(scale=0.15, size=(H, W, 3)) + [0, 0, 1]
    nrm /= np.linalg.norm(nrm, axis=2, keepdims=True)
    alb = rng.uniform(0.3, 0.8, (H, W, 3))
    radiance = np.einsum("nk,hwk->nhw", l, nrm)[..., None] * alb[None] + 0.05
    folder = tmp_path / "RealRTI" / "item2"
    folder.mkdir(parents=True)
    from cbm.io.images import linear_to_srgb

    for written, expect in ((radiance, "lambert_g1.0"), (linear_to_srgb(radiance), "lambert_gsrgb")):
        imgs = np.round(np.clip(written, 0, 1) * 255).astype(np.uint8)
        cap = real.Capture("RealRTI", "item2", imgs, l, tuple(f"i{i}" for i in range(n)), np.arange(n), "srgb", ())
        study = real.response_study(cap, 6, 3)
        assert max(study, key=study.get) == expect, study
        assert study[expect] > 40  # the right curve leaves only 8-bit rounding
    # the '@linear' variant fits those values as they are: a linear-radiance capture scores as the physics says
    rows, _ = real.run_capture(cap, ["ptm@linear"], 6, 3, log=lambda s: None)
    assert rows[0]["kind"] == "ptm" and rows[0]["space"] == "linear"
