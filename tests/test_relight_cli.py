"""bench/relight_cli.py: finding the binary, skipping cleanly without it, and (with it) relight-cli's PTM/HSH
of a small JPEG capture against ours fitted to the same files: the same least-squares fit in the stored
encoding, so the renders agree to relight-cli's 8-bit plane storage."""

from __future__ import annotations

import stat
from pathlib import Path

import numpy as np
import pytest

from bench import relight_cli

NEEDS_BINARY = pytest.mark.skipif(relight_cli.find_binary() is None,
                                  reason="relight-cli not built ($RELIGHT_CLI or ~/.cache/cbm-rig/tools/"
                                         "relight-build/relight-cli/relight-cli; README 'Real captures')")


def test_binary_from_env_and_clean_skip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    fake = tmp_path / "relight-cli"
    fake.write_text("#!/bin/sh\necho 'no such folder' >&2\nexit 3\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("RELIGHT_CLI", str(fake))
    assert relight_cli.find_binary() == fake
    with pytest.raises(relight_cli.RelightError, match="exit 3: no such folder"):
        relight_cli.fit(tmp_path, tmp_path / "out", "ptm")
    monkeypatch.setenv("RELIGHT_CLI", str(tmp_path / "absent"))
    monkeypatch.setattr(relight_cli, "CACHE_BINARY", tmp_path / "absent-too")
    assert relight_cli.find_binary() is None
    assert relight_cli.main(["--items", "2"]) == 0
    assert "relight-cli not found" in capsys.readouterr().out
    assert relight_cli.speed_rows("jpg", tmp_path / "x.lp", 1) == []


def _capture(folder: Path, size: tuple[int, int] = (24, 32), n: int = 24) -> tuple[Path, np.ndarray]:
    """A small 8-bit sRGB JPEG capture (Lambert + a lobe) with its .lp; returns (.lp, light directions)."""
    from cbm.io.images import linear_to_srgb, write_image
    from cbm.io.lp import write_lp
    from cbm.lights import directions, hemisphere

    h, w = size
    l = directions(hemisphere(n))
    yy, xx = np.mgrid[0:h, 0:w] / np.float64(w)
    nrm = np.stack([0.4 * np.sin(5 * xx), 0.3 * np.cos(4 * yy), np.ones_like(xx)], axis=2)
    nrm /= np.linalg.norm(nrm, axis=2, keepdims=True)
    alb = np.stack([0.7 - 0.3 * xx, 0.3 + 0.4 * yy, 0.5 + 0.2 * np.sin(4 * xx)], axis=2)
    names = []
    folder.mkdir(parents=True)
    for i, d in enumerate(l):
        lin = np.clip(nrm @ d, 0, None)[..., None] * alb * 0.85
        name = f"img{i:02d}.jpg"
        write_image(folder / name, np.round(linear_to_srgb(lin.astype(np.float32)) * 255).astype(np.uint8),
                    fsync=False, verify=False)
        names.append(name)
    write_lp(folder / "set.lp", names, l)
    return folder / "set.lp", l


@NEEDS_BINARY
@pytest.mark.parametrize(("kind", "basis"), [("ptm", "ptm"), ("hsh3", "hsh")])
def test_relight_cli_fits_what_we_fit(tmp_path: Path, kind: str, basis: str) -> None:
    from cbm.fit import fit_model
    from cbm.io.inputs import read_input

    lp, _ = _capture(tmp_path / "cap")
    run = relight_cli.fit(lp.parent, tmp_path / "rti", basis)
    assert run.wall_s > 0 and (tmp_path / "rti" / "info.json").is_file()
    ours = fit_model(read_input(lp), kind)
    # relight-cli's folder reads with our Relight reader into the coefficients we fit (its planes are 8-bit
    # JPEG, clamped to the central 99.5% of each plane): the format, plane order and scale/bias agree
    from cbm.io.relight import PTM_TO_RELIGHT, read_relight_planes

    info, planes = read_relight_planes(tmp_path / "rti")
    assert (info["type"], info["colorspace"], info["colorprofile"]) == (basis, "rgb", "sRGB")
    coef = np.asarray(ours.fitted.coef, np.float64)  # type: ignore[attr-defined]
    if kind == "ptm":
        coef = coef[:, :, list(PTM_TO_RELIGHT), :]
    theirs_coef = planes.reshape(coef.shape[0], coef.shape[1], -1, 3)
    assert np.median(np.abs(theirs_coef - coef)) < 0.01, np.median(np.abs(theirs_coef - coef))
    lights = np.array([[0.3, 0.2, np.sqrt(1 - 0.13)], [-0.4, 0.35, np.sqrt(1 - 0.2825)]])
    for i, light in enumerate(lights):
        theirs = relight_cli.render(tmp_path / "rti", light, tmp_path / f"r{i}.png").astype(np.float64)
        want = np.round(np.clip(ours.render(light[None], encoded=True)[0], 0, 1) * 255)  # what `cbm render` writes
        err = np.abs(theirs - want)
        # relight-cli stores 8-bit planes (JPEG q95) and truncates its renders: ~1 level; a different fit,
        # basis or light convention differs by tens of levels
        print(f"{kind}: |relight-cli - cbm render| 8-bit mean {err.mean():.2f}, p99 {np.percentile(err, 99):.1f}")
        assert err.mean() < 2.0 and np.percentile(err, 99) <= 6, (err.mean(), err.max())
