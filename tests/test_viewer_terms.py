"""The page draws every term of `cbm` (issue 19): the shadow residual carried between the captured lights
(`cbm.shadows.LightResidual`), the metal path's anisotropic lobes, `cbm-res`'s kernel residual (its
grid-point choice, alternatives and trend) and the per-pixel logistic horizons of `cbm-horizon` (`cbm`'s other
physical part, `cbm.shadows.LogisticShadow`). 1:1 pixels in headless Chromium against `cbm render`'s 8-bit
sRGB PNG within 2/255, and `undrawn_terms` empty for each."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_viewer_tiles import LIGHT, LOW, NEEDS_BROWSER, H, W, _cbm_render, _saved, _srgb

from cbm.io.viewer import browser_view, undrawn_terms, write_viewer

# between captured lights (30 over 15-80 deg): the residual kernels weigh several of them
MID = np.array([np.cos(np.radians(37)) * np.cos(np.radians(100)), np.cos(np.radians(37)) * np.sin(np.radians(100)),
                np.sin(np.radians(37))])


@pytest.fixture(scope="module")
def fitted() -> dict[str, Any]:
    from cbm.data import FitInput
    from cbm.lights import hemisphere
    from cbm.models import get
    from cbm.models.cbm_residual import add_residual
    from cbm.synth.scene import light_dir, make_scene

    l = np.array([light_dir(a, e) for a, e in hemisphere(30, 15, 80)])
    sc = make_scene("sponge", (H, W), seed=1)
    inp = FitInput(light_dirs=l, direct=np.stack([sc.direct(x) for x in l]),
                   global_=np.stack([sc.global_(x) for x in l]))
    # the physics with the shadow residual (`cbm` before it took the kernel residual, now `cbm-phys`); `cbm`
    # itself is that plus the residual, as "cbm-res" here
    cbm = get("cbm-phys").fit(inp)
    # plain images with the ambient (the base's share left in cast shadow) and the shadow residual: the
    # residual's gate then has two visibilities, with the ambient (base) and without (highlight)
    rti = get("cbm-rti").fit(FitInput(light_dirs=l, direct=inp.direct + inp.global_), ambient=True,
                             shadow_residual=True)
    return {"lights": l, "cbm": cbm, "cbm-res": add_residual(inp, cbm), "metal": metal_model(cbm), "cbm-rti": rti}


def metal_model(cbm: Any) -> Any:
    """`cbm` with the right half of the image made metal (the lobe all of the direct light, base 0), brushed
    along y (anisotropy ratio 3.5 at 90 deg), GGX, seen by a near camera: the metal path's terms."""
    from cbm.specular import Anisotropy, SpecularLobe

    coef = np.asarray(cbm.base.coef, np.float32).copy()
    n = coef[..., :3] / np.maximum(np.linalg.norm(coef[..., :3], axis=-1, keepdims=True), 1e-6)
    metal = np.zeros((H, W), bool)
    metal[:, W // 2:] = True
    sp = cbm.specular
    mu = np.where(metal[..., None], n[..., :2], np.asarray(sp.mu, np.float32))
    eta = np.where(metal, 0.6, np.asarray(sp.eta, np.float32)).astype(np.float32)
    delta = np.where(metal, 0.02, np.asarray(sp.delta, np.float32)).astype(np.float32)
    tint = np.where(metal[..., None], np.array([0.95, 0.8, 0.55], np.float32),
                    np.ones((H, W, 3), np.float32) if sp.tint is None else np.asarray(sp.tint, np.float32))
    coef[metal] = 0.0
    lobe = SpecularLobe(mu=mu.astype(np.float32), eta=eta, delta=delta, tint=tint.astype(np.float32),
                        present=np.asarray(sp.present) | metal, shape="ggx", space="normal",
                        camera=(W / 2, H / 2, 4.0 * W), metal=metal, aniso=Anisotropy(90.0, 3.5))
    return replace(cbm, base=replace(cbm.base, coef=coef), specular=lobe, _memo={},
                   params={**cbm.params, "spec_shape": "ggx", "spec_camera": list(lobe.camera),
                           "spec_aniso": [90.0, 3.5]})


def test_the_models_have_the_terms_and_nothing_is_left_undrawn(fitted: dict[str, Any]) -> None:
    from cbm.io.viewer import pack_model

    cbm, res, metal = fitted["cbm"], fitted["cbm-res"], fitted["metal"]
    assert cbm.shadow_residual is not None and res.physical.shadow_residual is not None
    assert (res.choice > 0).mean() > 0.5 and res.base is not None and res.trend is not None
    assert metal.specular.metal is not None and metal.specular.aniso.ratio == 3.5
    rti = fitted["cbm-rti"]
    assert rti.ambient is not None and rti.ambient.max() > 0.05 and rti.shadow_residual is not None
    for m in (cbm, res, metal, fitted["cbm-rti"]):
        assert undrawn_terms(m) == []
    d = pack_model(res)
    n = len(fitted["lights"])
    # the residual's planes: r per light and channel, and its grid point; the shadow residual's r and vf
    assert sum(p.startswith("res.r") for p in d["planes"]) == 3 * n
    assert sum(p.startswith("lr.r") for p in d["planes"]) == sum(p.startswith("lr.vf") for p in d["planes"]) == n
    # r = (K + lam I) alpha at the pixel's grid point: the model's own residuals at the fit lights
    from cbm.models.cbm_residual import _kernel

    g = int(res.choice[10, 10])
    assert g > 0
    eps, lam = res.grid[g - 1]
    c = np.asarray(res.centers, np.float64)
    r = (_kernel(c, c, eps) + lam * np.eye(n)) @ np.asarray(res.alpha[10, 10], np.float64)
    i = d["planes"].index("res.r3.1")
    q = d["layers"][i // 4, 10, 10, i % 4] / 255 * d["scale"][i] + d["bias"][i]
    assert abs(q - r[3, 1]) <= d["scale"][i] / 510 * 1.001


@NEEDS_BROWSER
@pytest.mark.parametrize(("kind", "bits", "light"), [("cbm", 16, LOW), ("cbm", 8, LIGHT), ("cbm-res", 8, LIGHT),
                                                     ("cbm-res", 16, LOW), ("metal", 8, LIGHT), ("metal", 16, MID),
                                                     ("cbm-rti", 16, LOW)])
def test_one_to_one_pixels_are_cbm_render_within_2_of_255(tmp_path: Path, fitted: dict[str, Any], kind: str,
                                                           bits: int, light: np.ndarray,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.cli import main

    model = _saved(tmp_path, fitted, kind)
    out = tmp_path / "viewer"
    assert main(["export", str(model), "--format", "viewer", "--bits", str(bits), "--out", str(out)]) == 0
    assert "not drawn" not in capsys.readouterr().err
    want = _cbm_render(tmp_path, model, light)
    q = "light=" + ",".join(f"{v:.8f}" for v in light)
    got, info = browser_view(out / "index.html", f"view=48,32,1&{q}", size=(64, 48))  # image x 16..80, y 8..56
    assert info["level"] == 0
    err = np.abs(got.astype(np.int16) - want[8:56, 16:80])
    assert err.max() <= 2, (err.max(), (err > 2).mean())
    # (8 bits at MID: 3/255 at 1 of the crop's 9216 values, a dark blue; cbm-height's 8-bit planes give the same)
    # the terms are there to see: without them the page would be further off than 2/255
    m = fitted[kind]
    if kind == "cbm-res":
        phys = np.rint(np.clip(_srgb(m.physical_values(light[None])[0]), 0, 1) * 255)[8:56, 16:80]
        assert np.abs(phys - want[8:56, 16:80]).max() > 4
    else:
        plain = replace(m, ambient=None, shadow_residual=None, _memo={})
        off = np.rint(_srgb(plain.render(light[None])[0]) * 255)[8:56, 16:80]
        assert np.abs(off - want[8:56, 16:80]).max() > 4


@NEEDS_BROWSER
def test_two_lights_and_the_residual_toggle(tmp_path: Path, fitted: dict[str, Any]) -> None:
    res = fitted["cbm-res"]
    page = write_viewer(tmp_path / "v", [("cbm-res", res)], bits=16, tile=32)
    man = json.loads((tmp_path / "v" / "manifest.json").read_text())
    assert man["version"] == 3
    l2 = np.array([-0.4, 0.2, np.sqrt(1 - 0.2)])
    q = ("view=48,32,1&light=" + ",".join(f"{v:.8f}" for v in MID) + "&light2=" + ",".join(f"{v:.8f}" for v in l2)
         + "&two=1&k1=0.7&k2=0.5")
    got, _ = browser_view(page, q)
    want = 0.7 * res.render(MID[None])[0] + 0.5 * res.render(l2[None])[0]
    assert np.abs(got - np.rint(_srgb(want) * 255)[8:56, 16:80]).max() <= 2
    got, _ = browser_view(page, "view=48,32,1&res=0&light=" + ",".join(f"{v:.8f}" for v in MID))
    phys = np.maximum(res.physical_values(MID[None])[0], 0)  # linear space: the physics alone
    assert np.abs(got - np.rint(_srgb(phys) * 255)[8:56, 16:80]).max() <= 2


@pytest.fixture(scope="module")
def horizon() -> dict[str, Any]:
    """`cbm-horizon` (per-pixel logistic horizons, `cbm.shadows.LogisticShadow`, and their residual) and a
    `cbm` whose physical part is `cbm-horizon` (forced: on this scene "auto" picks `cbm-phys`)."""
    from cbm.data import FitInput
    from cbm.lights import hemisphere
    from cbm.models import get
    from cbm.synth.scene import light_dir, make_scene

    l = np.array([light_dir(a, e) for a, e in hemisphere(30, 15, 80)])
    sc = make_scene("sponge", (H, W), seed=1)
    inp = FitInput(light_dirs=l, direct=np.stack([sc.direct(x) for x in l]),
                   global_=np.stack([sc.global_(x) for x in l]))
    return {"lights": l, "cbm-horizon": get("cbm-horizon").fit(inp),
            "cbm": get("cbm").fit(inp, physical="cbm-horizon"),
            # the paper's feature set, which the logistic fit takes as an option
            "biquadratic": get("cbm-horizon").fit(inp, shadow_features="biquadratic")}


def test_a_logistic_horizon_travels_as_six_coefficient_planes(horizon: dict[str, Any]) -> None:
    from cbm.io.viewer import _renderable, pack_model
    from cbm.shadows import LogisticShadow

    m = horizon["cbm-horizon"]
    assert isinstance(m.shadow, LogisticShadow) and m.shadow.features == "horizon"
    assert isinstance(horizon["cbm"].physical.shadow, LogisticShadow)
    assert horizon["biquadratic"].shadow.features == "biquadratic"
    assert pack_model(horizon["biquadratic"])["uniforms"]["shadow_features"] == 1
    assert _renderable(m) and _renderable(horizon["cbm"]) and undrawn_terms(horizon["cbm"]) == []
    d = pack_model(m, bits=16)
    u = d["uniforms"]
    assert u["has_shadow"] == 1 and u["shadow_kind"] == 1 and u["shadow_features"] == 0 and "height" not in u
    # 16-bit planes (a pair each in 8-bit storage), one per coefficient, in order
    assert d["planes"][u["lcoef"]:u["lcoef"] + 12:2] == [f"lcoef{j}" for j in range(6)]
    i = u["lcoef"] + 2 * 0  # the elevation's weight (the softness)
    q = d["layers"][i // 4, 10, 20, i % 4] / 65535 * d["scale"][i] + d["bias"][i]
    assert abs(q - m.shadow.coef[10, 20, 0]) <= d["scale"][i] / 65535
    # the residual's gate planes are the logistic visibility at each captured light
    n = len(horizon["lights"])
    assert sum(p.startswith("lr.vf") for p in d["planes"]) == n
    j = d["planes"].index("lr.vf3")
    vf = d["layers"][j // 4, 10, 20, j % 4] / 65535 * d["scale"][j] + d["bias"][j]
    assert abs(vf - m.shadow.mask(horizon["lights"][3:4])[0, 10, 20]) <= d["scale"][j] / 65535 * 1.001


@NEEDS_BROWSER
@pytest.mark.parametrize(("kind", "bits", "light"), [("cbm-horizon", 16, LOW), ("cbm-horizon", 8, LIGHT),
                                                     ("cbm", 8, LOW), ("cbm", 16, MID),
                                                     ("biquadratic", 16, LIGHT)])
def test_one_to_one_pixels_with_a_logistic_horizon_are_cbm_render(tmp_path: Path, horizon: dict[str, Any],
                                                                    kind: str, bits: int, light: np.ndarray,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.cli import main

    model = _saved(tmp_path, horizon, kind)
    out = tmp_path / "viewer"
    assert main(["export", str(model), "--format", "viewer", "--bits", str(bits), "--out", str(out)]) == 0
    assert "not drawn" not in capsys.readouterr().err
    man = json.loads((out / "manifest.json").read_text())
    assert man["models"][0]["aprons"] == [0]  # per pixel: no height field travels
    want = _cbm_render(tmp_path, model, light)
    q = "light=" + ",".join(f"{v:.8f}" for v in light)
    got, info = browser_view(out / "index.html", f"view=48,32,1&{q}", size=(64, 48))
    assert info["level"] == 0
    err = np.abs(got.astype(np.int16) - want[8:56, 16:80])
    assert err.max() <= 2, (err.max(), (err > 2).mean())
    # the logistic horizon (and its residual) are there to see: without either the page would be off by > 4/255
    m = horizon[kind]
    phys = m.physical if kind == "cbm" else m
    for drop in ({"shadow": None, "shadow_residual": None}, {"shadow_residual": None}):
        p = replace(phys, **drop, _memo={})
        off = (replace(m, physical=p) if kind == "cbm" else p).render(light[None])[0]
        assert np.abs(np.rint(_srgb(off) * 255)[8:56, 16:80] - want[8:56, 16:80]).max() > 4, drop
