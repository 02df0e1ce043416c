"""Plain RTI input (an .lp of 8-bit sRGB JPEGs, no patterns): `cbm fit --model cbm` fits the plain-image
variant, beats PTM at held-out lights, and renders back in the inputs' encoding."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbm.cli import main
from cbm.io.images import linear_to_srgb, read_image, srgb_to_linear, write_image
from cbm.io.lp import write_lp
from cbm.lights import hemisphere
from cbm.synth.scene import light_dir, make_scene


@pytest.fixture(scope="module")
def rti_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rti")
    scene = make_scene("stone", (48, 48), 7)
    pairs = hemisphere(36)
    names, dirs = [], []
    for i, (a, e) in enumerate(pairs):
        l = light_dir(a, e)
        names.append(f"img{i:02d}.jpg")
        dirs.append(l)
        write_image(d / names[-1], (linear_to_srgb(scene.full(l)) * 255 + 0.5).astype(np.uint8))
    dirs_a = np.array(dirs)
    fit = [i for i in range(36) if i % 6 != 3]
    held = [i for i in range(36) if i % 6 == 3]
    write_lp(d / "fit.lp", [names[i] for i in fit], dirs_a[fit])
    write_lp(d / "held.lp", [names[i] for i in held], dirs_a[held])
    return d


def _eval(model: Path, lp: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, float]:
    capsys.readouterr()
    assert main(["eval", str(model), "--lp", str(lp), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cbm_on_plain_images_fits_the_rti_variant_and_beats_ptm(rti_set: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    for kind in ("cbm", "ptm"):
        assert main(["fit", str(rti_set / "fit.lp"), "--model", kind, "--out", str(rti_set / f"{kind}.cbm"),
                     "--no-progress"]) == 0
    cbm = _eval(rti_set / "cbm.cbm", rti_set / "held.lp", capsys)
    ptm = _eval(rti_set / "ptm.cbm", rti_set / "held.lp", capsys)
    assert cbm["kind"] == "cbm-rti-res" and cbm["units"] == "srgb"  # plain images: the physics + residual
    assert cbm["rmse"] < 0.95 * ptm["rmse"]


def test_render_of_a_jpeg_set_is_srgb_encoded_like_its_inputs(rti_set: Path) -> None:
    model = rti_set / "ptm2.cbm"
    # the render file's encoding is under test, not the fit space: a PTM of the encoded values (the default on
    # sRGB inputs) extrapolates to the zenith ~16% brighter on this simulator, whose physics is linear
    assert main(["fit", str(rti_set / "fit.lp"), "--model", "ptm", "--out", str(model), "--no-progress",
                 "--space", "linear"]) == 0
    l = light_dir(0, 90)
    out = rti_set / "r.png"
    assert main(["render", str(model), "--light", *map(str, l), "--out", str(out)]) == 0
    img = read_image(out)
    assert img.dtype == np.uint8
    truth = make_scene("stone", (48, 48), 7).full(l)
    lin = srgb_to_linear(img.astype(np.float32) / 255)
    # decoding the 8-bit render as sRGB gives the linear truth back (it was not written linear)
    assert abs(float(lin.mean()) - float(truth.mean())) < 0.1 * float(truth.mean())
