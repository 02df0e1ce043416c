"""The WebGL2 viewer: packing (no browser needed) and, in headless Chromium, the shader's image against
`cbm render`'s for the same lights (PTM, LRGB PTM, HSH, CBM with height-field shadows, lobe and global)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from cbm.errors import InputError
from cbm.io.viewer import browser_bench, browser_render, find_browser, pack_model, write_viewer

NEEDS_BROWSER = pytest.mark.skipif(
    find_browser() is None,
    reason="no Chromium-family browser on PATH (Debian: apt-get install chromium; or set CBM_BROWSER); "
           ".ci/run installs one")

LIGHTS = np.array([[0.3, 0.2, np.sqrt(1 - 0.13)], [-0.5, 0.4, np.sqrt(1 - 0.41)],
                   [np.cos(np.radians(18)), 0.0, np.sin(np.radians(18))],  # 18 degrees: cast shadows
                   [-0.15, -0.93, np.sqrt(1 - 0.8874)]])


@pytest.fixture(scope="module")
def models() -> dict[str, object]:
    from cbm.data import FitInput
    from cbm.lights import hemisphere
    from cbm.models import get
    from cbm.synth.scene import light_dir, make_scene

    l = np.array([light_dir(a, e) for a, e in hemisphere(30, 15, 80)])
    sc = make_scene("sponge", (32, 40), seed=0)  # deep pits: cast shadows at low lights
    d = np.stack([sc.direct(x) for x in l])
    g = np.stack([sc.global_(x) for x in l])
    out: dict[str, object] = {}
    for kind in ("ptm", "ptm-lrgb", "hsh3"):
        out[kind] = get(kind).fit(FitInput(light_dirs=l, direct=d + g))
    # the shader has the height-field term, not yet the shadow residual carried between the captured lights
    # (cbm.shadows.LightResidual): the model it renders is `cbm` without it
    out["cbm"] = dataclasses.replace(get("cbm-phys").fit(FitInput(light_dirs=l, direct=d, global_=g)),
                                     shadow_residual=None, kind="cbm")
    return out


def test_packing_quantizes_each_plane_within_half_a_step(models: dict[str, object]) -> None:
    desc = pack_model(models["ptm"])
    assert desc["nplanes"] == 18 and desc["layers"].shape == (5, 32, 40, 4)
    coef = np.asarray(models["ptm"].coef, np.float64)  # type: ignore[attr-defined]
    for j in range(6):
        for c in range(3):
            i = j * 3 + c
            q = desc["layers"][i // 4, :, :, i % 4].astype(np.float64) / 255 * desc["scale"][i] + desc["bias"][i]
            assert np.abs(q - coef[:, :, j, c]).max() <= desc["scale"][i] / 510 + 1e-12
    cbm = pack_model(models["cbm"])
    u = cbm["uniforms"]
    assert u["type"] == 2 and u["has_shadow"] == 1 and u["has_global"] == 1 and u["t_max"] >= 1
    assert cbm["planes"][u["height"] + 1] == "height.lo"  # 16-bit height: two planes


def test_unsupported_models_are_refused() -> None:
    class Other:
        kind = "rbf"

    with pytest.raises(InputError, match="not supported"):
        pack_model(Other())


def test_page_is_self_contained(tmp_path: Path, models: dict[str, object]) -> None:
    page = write_viewer(tmp_path / "v", [("cbm", models["cbm"])])
    html = page.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)  # nothing fetched from a network
    assert "import " not in html.split("<script>")[1].split("</script>")[0][:200]
    assert '"kind": "cbm"' in html


@NEEDS_BROWSER
@pytest.mark.parametrize("kind", ["ptm", "ptm-lrgb", "hsh3", "cbm"])
def test_shader_renders_what_cbm_render_does(tmp_path: Path, models: dict[str, object], kind: str) -> None:
    m = models[kind]
    page = write_viewer(tmp_path / "v", [(kind, m)])
    got = browser_render(page, LIGHTS)
    want = m.render(LIGHTS)  # type: ignore[attr-defined]
    assert got.shape == want.shape
    err = np.abs(got - want)
    # 8-bit planes (16-bit height): quantization only (a wrong term or axis gives errors of 0.05 and more)
    assert err.max() < 1e-2, err.max()
    assert err.mean() < 1e-3, err.mean()
    if kind == "cbm":  # the grazing light really casts shadows, so the horizon march was exercised
        mask = m.shadow_mask(LIGHTS[2:3])  # type: ignore[attr-defined]
        assert (mask < 0.5).mean() > 0.02


@NEEDS_BROWSER
def test_export_viewer_side_by_side_and_frame_rate(tmp_path: Path, models: dict[str, object]) -> None:
    from cbm.cli import main
    from cbm.io.modelfile import save_model
    from cbm.model import Model

    for name in ("ptm", "cbm"):
        fm = models[name]
        save_model(Model(fm, np.zeros((0, 3)), (32, 40, 3)), tmp_path / name)  # type: ignore[arg-type]
    out = tmp_path / "viewer"
    assert main(["export", str(tmp_path / "cbm"), "--format", "viewer", "--with", str(tmp_path / "ptm"),
                 "--out", str(out)]) == 0
    page = out / "index.html"
    got = browser_render(page, LIGHTS[:1])  # the first model of the page: the --with one, on the left
    assert np.abs(got - models["ptm"].render(LIGHTS[:1])).max() < 1e-2  # type: ignore[attr-defined]


@NEEDS_BROWSER
@pytest.mark.slow
def test_frame_rate_line_at_4mp(tmp_path: Path, models: dict[str, object]) -> None:
    # the overlay's 4 MP frame-rate line, on the PTM page: software GL (no GPU here) takes tens of seconds
    # per 4 MP frame of CBM's horizon march; bench/viewer.py measures CBM
    ptm_page = write_viewer(tmp_path / "pv", [("ptm", models["ptm"])])
    line = browser_bench(ptm_page, frames=1)
    assert re.match(r"[\d.]+ fps at 4 MP \(2048x2048, ptm, [\d.]+ ms/frame", line), line
