"""The tiled viewer (`cbm export --format viewer`): the pyramid and tile files (no browser), and in headless
Chromium the requests a view makes, 1:1 pixels against `cbm render`, the layers, the split with a second
model, a 24 MP model (opt-in: CBM_VIEWER_24MP=1) and the frame time at 1920x1080."""

from __future__ import annotations

import base64
import json
import os
import re
import threading
import zlib
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbm.io.viewer import (
    browser_frame_time,
    browser_view,
    find_browser,
    heldout_error,
    level_sizes,
    pack_model,
    write_viewer,
)

NEEDS_BROWSER = pytest.mark.skipif(
    find_browser() is None,
    reason="no Chromium-family browser on PATH (Debian: apt-get install chromium; or set CBM_BROWSER)")
H, W = 64, 96
LIGHT = np.array([0.35, -0.25, np.sqrt(1 - 0.35**2 - 0.25**2)])
LOW = np.array([np.cos(np.radians(20)), 0.0, np.sin(np.radians(20))])  # casts shadows on the sponge


@pytest.fixture(scope="module")
def fitted() -> dict[str, Any]:
    from cbm.data import FitInput
    from cbm.lights import hemisphere
    from cbm.models import get
    from cbm.synth.scene import light_dir, make_scene

    l = np.array([light_dir(a, e) for a, e in hemisphere(30, 15, 80)])
    sc = make_scene("sponge", (H, W), seed=1)
    d = np.stack([sc.direct(x) for x in l])
    g = np.stack([sc.global_(x) for x in l])
    return {"lights": l, "scene": sc, "ptm": get("ptm").fit(FitInput(light_dirs=l, direct=d + g)),
            # cbm-height: the tests of the height-field term alone; `cbm` (its shadow residual too) in
            # tests/test_viewer_terms.py
            "cbm": get("cbm-height").fit(FitInput(light_dirs=l, direct=d, global_=g)),
            "cbm-full": get("cbm-phys").fit(FitInput(light_dirs=l, direct=d, global_=g))}


def read_tile(path: Path) -> tuple[tuple[int, ...], bytes]:
    m = re.fullmatch(r'cbmTile\((\d+),(\d+),(\d+),(\d+),"([A-Za-z0-9+/=]*)"\);\n', path.read_text())
    assert m, path
    return tuple(int(x) for x in m.groups()[:4]), zlib.decompress(base64.b64decode(m.group(5)))


def test_pyramid_tiles_hold_the_planes_and_coarse_levels_their_2x2_means(tmp_path: Path,
                                                                            fitted: dict[str, Any]) -> None:
    page = write_viewer(tmp_path / "v", [("ptm", fitted["ptm"])], tile=32)
    man = json.loads((tmp_path / "v" / "manifest.json").read_text())
    m = man["models"][0]
    assert m["levels"] == [[64, 96], [32, 48], [16, 24]] == [list(s) for s in level_sizes(H, W, 32)]
    assert m["tiles"] == [[2, 3], [1, 2], [1, 1]]
    files = sorted(p.relative_to(tmp_path / "v" / "m0").as_posix() for p in (tmp_path / "v" / "m0").rglob("*.js"))
    assert files == sorted([f"0/{y}_{x}.js" for y in range(2) for x in range(3)] + ["1/0_0.js", "1/0_1.js",
                                                                                     "2/0_0.js"])
    assert json.loads(re.search(r"const DATA = (.*);\n", page.read_text()).group(1))["models"][0]["levels"] \
        == m["levels"]  # the manifest is inlined: a page opened from disk cannot fetch it
    full = pack_model(fitted["ptm"])["layers"]  # (L, H, W, 4) uint8
    nl = full.shape[0]
    head, body = read_tile(tmp_path / "v" / "m0" / "0" / "1_2.js")
    assert head == (0, 0, 1, 2)
    np.testing.assert_array_equal(np.frombuffer(body, np.uint8).reshape(nl, 32, 32, 4), full[:, 32:64, 64:96])
    # level 1: the rounded mean of each 2 x 2 block of level 0's quantized values
    want = np.floor(full.astype(np.float64).reshape(nl, 32, 2, 48, 2, 4).mean(axis=(2, 4)) + 0.5)
    _, b1 = read_tile(tmp_path / "v" / "m0" / "1" / "0_1.js")
    np.testing.assert_array_equal(np.frombuffer(b1, np.uint8).reshape(nl, 32, 16, 4), want[:, :, 32:48])


def test_cbm_tiles_carry_the_height_field_with_an_apron(tmp_path: Path, fitted: dict[str, Any]) -> None:
    cbm = fitted["cbm"]
    write_viewer(tmp_path / "v", [("cbm", cbm)], tile=32)
    m = json.loads((tmp_path / "v" / "manifest.json").read_text())["models"][0]
    u, a = m["uniforms"], m["aprons"][0]
    assert u["has_shadow"] == 1 and a == min(256, u["t_max"] + 2)
    _, body = read_tile(tmp_path / "v" / "m0" / "0" / "1_1.js")
    main = m["nlayers"] * 32 * 32 * 4
    ap = np.frombuffer(body[main:], "<u2").reshape(32 + 2 * a, 32 + 2 * a)
    hgt = np.asarray(cbm.shadow.height, np.float64)
    q = np.rint((hgt - hgt.min()) / (hgt.max() - hgt.min()) * 65535)  # the 16-bit height, level 0
    rows = np.clip(np.arange(32 - a, 64 + a), 0, H - 1)  # edge pixels repeated beyond the image
    cols = np.clip(np.arange(32 - a, 64 + a), 0, W - 1)
    np.testing.assert_allclose(ap, q[np.ix_(rows, cols)], atol=1)


def test_16_bit_planes_quantize_within_half_a_step(fitted: dict[str, Any]) -> None:
    d = pack_model(fitted["ptm"], bits=16)
    assert d["layers"].dtype == np.uint16
    coef = np.asarray(fitted["ptm"].coef, np.float64)
    for j in range(6):
        for c in range(3):
            i = j * 3 + c
            q = d["layers"][i // 4, :, :, i % 4] / 65535 * d["scale"][i] + d["bias"][i]
            assert np.abs(q - coef[:, :, j, c]).max() <= d["scale"][i] / 131070 * 1.001


def test_heldout_error_scores_only_lights_the_fit_did_not_use(fitted: dict[str, Any]) -> None:
    from cbm.data import FitInput
    from cbm.model import Model

    sc, l = fitted["scene"], fitted["lights"]
    held = np.array([[0.5, 0.1, np.sqrt(0.74)], [-0.2, 0.6, np.sqrt(0.6)]])
    every = np.concatenate([l[:5], held])  # five fit lights and two the fit never saw
    truth = FitInput(light_dirs=every, direct=np.stack([sc.direct(x) + sc.global_(x) for x in every]))
    model = Model(fitted["ptm"], l, (H, W, 3))
    err, n = heldout_error(model, truth)
    want = np.sqrt(((fitted["ptm"].render(held) - truth.direct[5:]) ** 2).mean(axis=(0, 3)))
    assert n == 2
    np.testing.assert_allclose(err, want, rtol=1e-4, atol=1e-6)


# --- in the browser ---------------------------------------------------------------------------------------
class _Counting(SimpleHTTPRequestHandler):
    paths: list[str] = []

    def log_message(self, *args: Any) -> None:
        pass

    def do_GET(self) -> None:
        type(self).paths.append(self.path)
        super().do_GET()


def serve(folder: Path) -> tuple[ThreadingHTTPServer, list[str]]:
    """A static server over ``folder`` that records every request path."""
    paths: list[str] = []
    handler = type("H", (_Counting,), {"paths": paths})
    srv = ThreadingHTTPServer(("127.0.0.1", 0), lambda *a: handler(*a, directory=str(folder)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, paths


@NEEDS_BROWSER
def test_a_view_requests_only_the_tiles_in_view(tmp_path: Path, fitted: dict[str, Any]) -> None:
    write_viewer(tmp_path / "v", [("ptm", fitted["ptm"])], tile=32)
    srv, paths = serve(tmp_path / "v")
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}/index.html"
        # zoom 2 on a 64 x 48 framebuffer shows image x 32..64, y 20..44: level-0 tiles (0, 1) and (1, 1)
        _, info = browser_view(url, "view=48,32,2", size=(64, 48))
        tiles = sorted(p for p in paths if p.endswith(".js"))
        assert tiles == ["/m0/0/0_1.js", "/m0/0/1_1.js"], tiles
        assert info["tiles_in_view"] == 2 and info["tiles_requested"] == 2 and info["level"] == 0
        paths.clear()
        # the whole image at half size: level 1 (48 x 32, two tiles) and nothing of level 0
        got, info = browser_view(url, "view=fit&light=" + ",".join(f"{v:.8f}" for v in LIGHT), size=(48, 32))
        tiles = sorted(p for p in paths if p.endswith(".js"))
        assert tiles == ["/m0/1/0_0.js", "/m0/1/0_1.js"], tiles
        assert info["level"] == 1 and info["tiles_requested"] == info["tiles_in_view"] == 2
        # a PTM is linear in its coefficients: level 1 shows the mean of each 2 x 2 block of the render
        full = fitted["ptm"].render(LIGHT[None])[0].reshape(32, 2, 48, 2, 3).mean(axis=(1, 3))
        assert np.abs(got - _srgb(full) * 255).max() <= 3
    finally:
        srv.shutdown()
        srv.server_close()


def _saved(tmp_path: Path, fitted: dict[str, Any], kind: str) -> Path:
    from cbm.io.modelfile import save_model
    from cbm.model import Model

    path = tmp_path / kind
    # an sRGB capture's model: `cbm render` writes 8-bit sRGB, what the viewer displays
    save_model(Model(fitted[kind], fitted["lights"], (H, W, 3), encoding="srgb"), path)
    return path


def _cbm_render(tmp_path: Path, model: Path, light: np.ndarray) -> np.ndarray:
    from cbm.cli import main
    from cbm.io.images import read_image

    out = tmp_path / f"{model.name}.png"
    assert main(["render", str(model), "--light", *(f"{v:.8f}" for v in light), "--out", str(out)]) == 0
    img = read_image(out)
    assert img.dtype == np.uint8
    return img.astype(np.int16)


def test_export_warns_of_nothing_for_cbm_and_its_shadow_residual(tmp_path: Path, fitted: dict[str, Any],
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.cli import main
    from cbm.io.viewer import undrawn_terms

    # the page draws `cbm`'s shadow residual now (tests/test_viewer_terms.py checks its pixels)
    assert fitted["cbm-full"].shadow_residual is not None
    assert undrawn_terms(fitted["cbm"]) == [] and undrawn_terms(fitted["ptm"]) == []
    assert undrawn_terms(fitted["cbm-full"]) == []
    for kind in ("cbm", "cbm-full"):
        model = _saved(tmp_path, fitted, kind)
        assert main(["export", str(model), "--format", "viewer", "--out", str(tmp_path / f"v-{kind}")]) == 0
        err = capsys.readouterr().err
        assert "not drawn" not in err, err


@NEEDS_BROWSER
@pytest.mark.parametrize(("kind", "bits", "light"), [("ptm", 16, LIGHT), ("cbm", 16, LOW), ("cbm", 8, LIGHT)])
def test_one_to_one_pixels_are_cbm_render_within_2_of_255(tmp_path: Path, fitted: dict[str, Any], kind: str,
                                                           bits: int, light: np.ndarray) -> None:
    from cbm.cli import main

    model = _saved(tmp_path, fitted, kind)
    out = tmp_path / "viewer"
    assert main(["export", str(model), "--format", "viewer", "--bits", str(bits), "--out", str(out)]) == 0
    want = _cbm_render(tmp_path, model, light)
    q = "light=" + ",".join(f"{v:.8f}" for v in light)
    got, info = browser_view(out / "index.html", f"view=48,32,1&{q}", size=(64, 48))  # image x 16..80, y 8..56
    assert info["level"] == 0 and info["zoom"] == 1
    err = np.abs(got.astype(np.int16) - want[8:56, 16:80])
    assert err.max() <= 2, (err.max(), (err > 2).mean())
    if kind == "cbm" and light is LOW:  # the march ran: part of the crop is in cast shadow
        assert (fitted["cbm"].shadow_mask(light[None], ambient=False)[0, 8:56, 16:80] < 0.5).mean() > 0.02


def _srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


@NEEDS_BROWSER
def test_layers_show_normals_albedo_and_the_shadow_mask_at_the_light(tmp_path: Path,
                                                                     fitted: dict[str, Any]) -> None:
    cbm = fitted["cbm"]
    page = write_viewer(tmp_path / "v", [("cbm", cbm)], bits=16, tile=32)
    q = "view=48,32,1&light=" + ",".join(f"{v:.8f}" for v in LOW)
    a = np.asarray(cbm.base.coef, np.float64)[8:56, 16:80, :3]
    n = a / np.linalg.norm(a, axis=-1, keepdims=True)
    got, _ = browser_view(page, q + "&layer=normals")
    assert np.abs(got - (n * 0.5 + 0.5) * 255).max() <= 2
    chroma = np.asarray(cbm.base.chroma, np.float64)[8:56, 16:80]
    got, _ = browser_view(page, q + "&layer=albedo")
    assert np.abs(got - _srgb(np.linalg.norm(a, axis=-1, keepdims=True) * chroma) * 255).max() <= 2
    got, _ = browser_view(page, q + "&layer=shadow")
    mask = cbm.shadow_mask(LOW[None], ambient=False)[0, 8:56, 16:80]
    assert np.abs(got[..., 0] - mask * 255).max() <= 3 and (mask < 0.5).mean() > 0.02
    got, _ = browser_view(page, q + "&layer=choice")  # not a validated model: the checkered "n/a" pattern
    assert set(np.unique(got)) <= {56, 57, 76, 77}


RAMP = np.array([[0.19, 0.07, 0.23], [0.27, 0.53, 0.98], [0.11, 0.9, 0.71], [0.64, 0.99, 0.24],
                 [0.98, 0.73, 0.22], [0.89, 0.27, 0.04], [0.48, 0.02, 0.01]])  # the page's error ramp


@NEEDS_BROWSER
def test_choice_map_and_cv_error_layers_of_a_validated_model(tmp_path: Path, fitted: dict[str, Any]) -> None:
    from cbm.io.viewer import CHOICE_COLORS
    from cbm.models.validated import ValidatedModel

    choice = np.array([[0, 1, 0, 1, 0, 1], [1, 0, 1, 0, 1, 0], [0, 0, 1, 1, 0, 0], [1, 1, 0, 0, 1, 1]], np.uint8)
    cv = np.random.default_rng(0).uniform(0.01, 0.05, (4, 6, 2)).astype(np.float32)
    vm = ValidatedModel({"cbm": fitted["cbm"], "ptm": fitted["ptm"]}, ["cbm", "ptm"], choice, cv, (H, W, 3),
                        {"tile": 16, "blend": 0}, {})
    page = write_viewer(tmp_path / "v", [("validated", vm)], bits=16, tile=32)
    q = "view=48,32,1&light=" + ",".join(f"{v:.8f}" for v in LIGHT)
    render, _ = browser_view(page, q)
    got, _ = browser_view(page, q + "&layer=choice")
    grey = (render / 255) @ np.array([0.299, 0.587, 0.114])
    pc = vm.pixel_choice()[8:56, 16:80]
    want = 0.4 * grey[..., None] + 0.6 * np.asarray(CHOICE_COLORS)[pc]
    assert np.abs(got - want * 255).max() <= 2
    got, _ = browser_view(page, q + "&layer=cv")
    chosen = np.take_along_axis(cv, choice[..., None].astype(np.intp), 2)[..., 0]
    t = np.repeat(np.repeat(chosen, 16, 0), 16, 1)[8:56, 16:80] / chosen.max() * 6
    i = np.minimum(t.astype(int), 5)
    want = RAMP[i] + (RAMP[i + 1] - RAMP[i]) * (t - i)[..., None]
    assert np.abs(got - want * 255).max() <= 2


@NEEDS_BROWSER
@pytest.mark.parametrize("pair", ["split", "sbs"])
def test_second_model_is_locked_to_the_same_view(tmp_path: Path, fitted: dict[str, Any], pair: str) -> None:
    page = write_viewer(tmp_path / "v", [("ptm", fitted["ptm"]), ("cbm", fitted["cbm"])], bits=16, tile=32)
    q = f"view=48,32,1&pair={pair}&light=" + ",".join(f"{v:.8f}" for v in LIGHT)
    got, info = browser_view(page, q, size=(64, 48))
    want = {k: np.rint(_srgb(fitted[k].render(LIGHT[None])[0]) * 255) for k in ("ptm", "cbm")}
    if pair == "split":  # one view, the left half from the PTM, the right from CBM
        assert np.abs(got[:, :32] - want["ptm"][8:56, 16:48]).max() <= 2
        assert np.abs(got[:, 32:] - want["cbm"][8:56, 48:80]).max() <= 2
    else:  # two panes, each centred on the same image point
        assert np.abs(got[:, :32] - want["ptm"][8:56, 32:64]).max() <= 2
        assert np.abs(got[:, 32:] - want["cbm"][8:56, 32:64]).max() <= 2
    assert info["tiles_in_view"] == (8 if pair == "split" else 4)  # split: 2 x 2 tiles a half


@NEEDS_BROWSER
@pytest.mark.slow
def test_frame_time_at_1920x1080_is_recorded(tmp_path: Path, fitted: dict[str, Any]) -> None:
    page = write_viewer(tmp_path / "v", [("ptm", fitted["ptm"])])
    r = browser_frame_time(page, frames=1, size=(1920, 1080), query="view=fit")
    assert (r["width"], r["height"]) == (1920, 1080) and r["ms_per_frame"] > 0 and r["tiles_drawn"] == 1
    assert r["renderer"]  # e.g. "ANGLE (Google, Vulkan 1.3.0 (SwiftShader Device (Subzero) ...))"


def tiled_ptm(small: Any, reps: tuple[int, int]) -> Any:
    """A large PTM made of copies of a small fitted one (a 24 MP model without a 24 MP fit)."""
    from cbm.models.ptm import PtmModel

    return PtmModel(coef=np.tile(np.asarray(small.coef, np.float32), (*reps, 1, 1)),
                    level=np.zeros((small.coef.shape[0] * reps[0], small.coef.shape[1] * reps[1]), np.uint8))


@NEEDS_BROWSER
@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.skipif(os.environ.get("CBM_VIEWER_24MP") != "1",
                    reason="24 MP export and open take minutes on 2 shared cores: set CBM_VIEWER_24MP=1 "
                           "(bench/viewer.py times the export)")
def test_24_mp_model_exports_and_opens(tmp_path: Path, fitted: dict[str, Any]) -> None:
    small = fitted["ptm"]
    big = tiled_ptm(small, (63, 63))  # 4032 x 6048 = 24.4 MP
    page = write_viewer(tmp_path / "v", [("ptm-24mp", big)])
    m = json.loads((tmp_path / "v" / "manifest.json").read_text())["models"][0]
    assert (m["width"], m["height"]) == (6048, 4032) and len(m["levels"]) == 6
    want = np.rint(_srgb(small.render(LIGHT[None])[0]) * 255)
    q = "light=" + ",".join(f"{v:.8f}" for v in LIGHT)
    # 1:1 in the middle: image x 3000..3064, y 2000..2048
    got, info = browser_view(page, f"view=3032,2024,1&{q}", size=(64, 48))
    ys, xs = np.arange(2000, 2048) % H, np.arange(3000, 3064) % W
    assert np.abs(got - want[np.ix_(ys, xs)]).max() <= 3  # 8-bit planes
    assert info["tiles_requested"] == info["tiles_in_view"] <= 4
    _, info = browser_view(page, f"view=fit&{q}", size=(480, 320))
    assert info["level"] == 3 and info["tiles_requested"] == info["tiles_in_view"] == 6  # 756 x 504: 3 x 2


def test_export_truth_adds_the_heldout_layer_and_refuses_a_capture_without_unseen_lights(
        tmp_path: Path, fitted: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.cli import main
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp
    from cbm.io.modelfile import save_model
    from cbm.model import Model

    sc, l = fitted["scene"], fitted["lights"]
    save_model(Model(fitted["ptm"], l, (H, W, 3)), tmp_path / "ptm")
    held = np.array([[0.5, 0.1, np.sqrt(0.74)], [-0.2, 0.6, np.sqrt(0.6)]])

    def capture(name: str, dirs: np.ndarray) -> Path:
        (tmp_path / name).mkdir()
        names = [f"{i:02d}.exr" for i in range(len(dirs))]
        for n, x in zip(names, dirs, strict=True):
            write_image(tmp_path / name / n, (sc.direct(x) + sc.global_(x)).astype(np.float32))
        write_lp(tmp_path / name / "lights.lp", names, dirs)
        return tmp_path / name / "lights.lp"

    lp = capture("cap", np.concatenate([l[:4], held]))
    assert main(["export", str(tmp_path / "ptm"), "--format", "viewer", "--truth", str(lp),
                 "--out", str(tmp_path / "v")]) == 0
    m = json.loads((tmp_path / "v" / "manifest.json").read_text())["models"][0]
    assert m["heldout_lights"] == 2 and m["planes"][m["uniforms"]["heldout"]] == "heldout"
    assert m["heldout_max"] > 0
    seen = capture("seen", l[:4])
    assert main(["export", str(tmp_path / "ptm"), "--format", "viewer", "--truth", str(seen),
                 "--out", str(tmp_path / "v2")]) == 2
    assert "no held-out lights" in capsys.readouterr().err
