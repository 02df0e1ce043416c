"""Our Relight/OpenLIME export opens in OpenLIME's own viewer (issue 19), and what it shows is the model.

OpenLIME's published code (cnr-isti-vclab/openlime: the npm package ``openlime``, whose ``dist/js`` bundle
is built from the repository's ``src/`` ES modules) is found in ``$OPENLIME_DIR``, else
``~/.cache/cbm-rig/tools/openlime``; either an npm package folder (``dist/js/openlime.min.js``) or a source
checkout (``src/Viewer.js``; the npm registry reached here has no ``openlime``, so the cache holds the
repository's sources, served as ES modules). Small PTM (RGB, LRGB) and HSH models are exported with
``write_relight``, served over HTTP beside OpenLIME, drawn by OpenLIME's ``Viewer`` and RTI layer in headless
Chromium (its shaders, its sRGB handling) at a few lights, and the canvas pixels are compared with
``Model.render``. Skips (one line) without Chromium or the OpenLIME files.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import http.server
import json
import os
import re
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cbm.io.relight import write_relight
from cbm.io.viewer import find_browser

H, W = 24, 32  # even sizes: OpenLIME's fit puts texel centres on pixel centres at zoom 1


def openlime_dir() -> Path | None:
    """OpenLIME's files: ``$OPENLIME_DIR`` or the tools cache, if it holds the bundle or the sources."""
    env = os.environ.get("OPENLIME_DIR")
    root = Path(env).expanduser() if env else Path.home() / ".cache" / "cbm-rig" / "tools" / "openlime"
    for d in (root, root / "package"):  # an `npm pack` tarball unpacks into package/
        if (d / "dist" / "js" / "openlime.min.js").is_file() or (d / "src" / "Viewer.js").is_file():
            return d
    return None


NEEDS = pytest.mark.skipif(
    find_browser() is None or openlime_dir() is None,
    reason="needs Chromium (apt-get install chromium) and OpenLIME's files in $OPENLIME_DIR or "
           "~/.cache/cbm-rig/tools/openlime (npm package folder or a source checkout)")

LIGHTS = np.array([[0.0, 0.0, 1.0], [0.45, 0.3, np.sqrt(1 - 0.2925)], [-0.55, -0.2, np.sqrt(1 - 0.3425)],
                   [0.1, -0.7, np.sqrt(1 - 0.5)]])

PAGE = """<!DOCTYPE html><html><head><meta charset="utf-8">
<style>html,body{margin:0;padding:0;background:black}.openlime{width:%(w)dpx;height:%(h)dpx}</style>
</head><body>%(divs)s<pre id="result"></pre>
<script>
window.addEventListener('error', e => { document.getElementById('result').textContent = 'ERROR ' + e.message; });
setTimeout(() => { const o = document.getElementById('result');
  if (!o.textContent) o.textContent = 'ERROR the page did not finish (' + (window.__step || 'modules not run') + ')'; },
  50000);
</script>
%(script)s
<script type="module" onerror="document.getElementById('result').textContent = 'ERROR module failed to load'">
%(imports)s
const out = document.getElementById('result');
const frame = () => new Promise(r => setTimeout(r, 20));  // headless virtual time runs timers, not frames
async function show(k, url, lights) {  // one OpenLIME viewer, its RTI layer at each light: RGBA bytes
  const lime = new OL.Viewer('#v' + k, {background: 'black', canvas: {preserveDrawingBuffer: true}});
  const layer = new OL.Layer({type: 'rti', layout: 'image', url: url, normals: false});
  lime.addLayer('rti', layer);
  for (let i = 0; i < 600 && layer.status != 'ready'; i++) { window.__step = url + ': ' + layer.status; await frame(); }
  if (layer.status != 'ready') throw new Error(url + ': layer status ' + layer.status);
  // what the viewer's ResizeObserver and animation frames do: viewport = the div, camera fitted (zoom 1 for
  // an image of the div's size)
  lime.resize(%(w)d, %(h)d);
  lime.camera.fitCameraBox(0);
  const gl = lime.canvas.gl;
  const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
  const all = new Uint8Array(lights.length * w * h * 4);
  for (let j = 0; j < lights.length; j++) {
    layer.setLight([lights[j][0], lights[j][1]], 0);
    let ready = false;  // every tile's planes uploaded (the image layout has one tile)
    for (let i = 0; i < 300 && !ready; i++) {
      window.__step = url + ': light ' + j;
      lime.canvas.prefetch();
      lime.canvas.draw(performance.now());
      await frame();
      const tiles = [...layer.tiles.values()];
      ready = tiles.length > 0 && tiles.every(t => t.missing === 0);
    }
    if (!ready) throw new Error(url + ': the planes never finished loading');
    lime.canvas.draw(performance.now() + 1e6);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, all.subarray(j * w * h * 4, (j + 1) * w * h * 4));
  }
  let s = '';
  for (let i = 0; i < all.length; i += 32768) s += String.fromCharCode.apply(null, all.subarray(i, i + 32768));
  return w + ' ' + h + ' ' + lights.length + ' ' + btoa(s);
}
try {
  const urls = %(urls)s, lights = %(lights)s;
  const lines = [];
  for (let k = 0; k < urls.length; k++) lines.push(await show(k, urls[k], lights));
  out.textContent = 'OK\\n' + lines.join('\\n');
} catch (e) { out.textContent = 'ERROR ' + e; }
</script></body></html>
"""

# bundle: the npm package's UMD build defines window.OpenLIME; sources: the same classes as ES modules
LOAD_BUNDLE = ('<script src="openlime/dist/js/openlime.min.js"></script>', "const OL = window.OpenLIME;")
LOAD_SOURCES = ("", 'import {Viewer} from "./openlime/src/Viewer.js"; import {Layer} from "./openlime/src/Layer.js"; '
                'import "./openlime/src/LayerRTI.js"; const OL = {Viewer, Layer};')


@contextlib.contextmanager
def serve(root: Path) -> Iterator[str]:
    """A static HTTP server for ``root`` on a free localhost port (ES modules do not load from file://)."""
    handler = functools.partial(_QuietHandler, directory=str(root))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    """Static files; an import without its ``.js`` (OpenLIME's sources leave some for the bundler) resolves
    to the ``.js`` file, as a bundler or a dev server resolves it."""

    def translate_path(self, path: str) -> str:
        p = super().translate_path(path)
        return p + ".js" if not os.path.exists(p) and os.path.isfile(p + ".js") else p

    def guess_type(self, path: str | os.PathLike[str]) -> str:
        return "text/javascript" if str(path).endswith(".js") else super().guess_type(path)

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 (the base class's name)
        pass


def openlime_render(folders: list[Path], lights: np.ndarray, tmp: Path) -> list[np.ndarray]:
    """For each Relight folder (all of one size), OpenLIME's canvas at each light: (M, H, W, 3) in [0, 1],
    top row first. One page, one browser run."""
    ol = openlime_dir()
    browser = find_browser()
    assert ol is not None and browser is not None
    site = tmp / "site"
    site.mkdir()
    (site / "openlime").symlink_to(ol.resolve())
    for k, f in enumerate(folders):
        (site / f"m{k}").symlink_to(Path(f).resolve())
    script, imports = LOAD_BUNDLE if (ol / "dist" / "js" / "openlime.min.js").is_file() else LOAD_SOURCES
    info = json.loads((Path(folders[0]) / "info.json").read_text())
    w, h = int(info["width"]), int(info["height"])
    divs = "".join(f'<div class="openlime" id="v{k}"></div>' for k in range(len(folders)))
    (site / "index.html").write_text(PAGE % {
        "w": w, "h": h, "divs": divs, "script": script, "imports": imports,
        "urls": json.dumps([f"m{k}/info.json" for k in range(len(folders))]),
        "lights": json.dumps(np.asarray(lights, np.float64).tolist())})
    with serve(site) as url:
        cmd = [browser, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--disable-gpu-sandbox", "--force-device-scale-factor=1", "--virtual-time-budget=60000",
               f"--window-size={w + 40},{(h + 20) * len(folders) + 200}", "--dump-dom", f"{url}/index.html"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, check=False)
    m = re.search(r'<pre id="result">(.*?)</pre>', r.stdout, re.S)
    text = m.group(1).strip() if m else ""
    assert text.startswith("OK"), f"OpenLIME page: {text[:300] or 'no result'} (stderr: {r.stderr[-300:]})"
    out = []
    for line in text.splitlines()[1:]:
        pw, ph, n, data = line.split()
        px = np.frombuffer(base64.b64decode(data), np.uint8).reshape(int(n), int(ph), int(pw), 4)
        out.append(px[:, ::-1, :, :3].astype(np.float64) / 255.0)  # GL rows run bottom to top
    assert len(out) == len(folders)
    return out


def _srgb_model(kind: str):  # type: ignore[no-untyped-def]
    """A small PTM/HSH fitted to 8-bit sRGB images in the stored encoding (what relight-cli fits)."""
    from cbm.data import make_fit_input
    from cbm.io.images import linear_to_srgb, srgb_to_linear
    from cbm.lights import directions, hemisphere
    from cbm.models import get

    l = directions(hemisphere(30))
    yy, xx = np.mgrid[0:H, 0:W] / np.float64(W)
    n = np.stack([0.5 * np.sin(6 * xx), 0.4 * np.cos(5 * yy), np.ones_like(xx)], axis=2)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    alb = np.stack([0.7 - 0.3 * xx, 0.3 + 0.4 * yy, 0.5 + 0.2 * np.sin(4 * xx)], axis=2)
    lin = np.clip(np.einsum("mk,hwk->mhw", l, n), 0, None)[..., None] * alb[None] * 0.9
    stored = np.round(linear_to_srgb(lin.astype(np.float32)) * 255) / np.float32(255)
    inp = make_fit_input(l, srgb_to_linear(stored), None, None, "srgb")
    return get(kind).fit(inp)


@NEEDS
def test_openlime_shows_what_cbm_render_writes(tmp_path: Path) -> None:
    """PTM (RGB and LRGB) and HSH, fitted to 8-bit sRGB images as RTI tools fit them, exported with
    ``write_relight``: OpenLIME's canvas equals the 8-bit sRGB render of the model (what ``cbm render``
    writes) within the planes' 8-bit JPEG storage and OpenLIME's 8-bit linear offscreen buffer."""
    from cbm.io.images import linear_to_srgb
    from cbm.io.relight import read_relight_planes

    cases = [("ptm", "ptm", "rgb"), ("hsh3", "hsh", "rgb"), ("ptm-lrgb", "ptm", "lrgb")]
    models, folders = [], []
    for kind, basis, cs in cases:
        models.append(_srgb_model(kind))
        folders.append(tmp_path / kind)
        write_relight(folders[-1], models[-1], basis=basis, colorspace=cs, encoding="srgb")
    shown = openlime_render(folders, LIGHTS, tmp_path)
    for (kind, _, cs), model, folder, got in zip(cases, models, folders, shown, strict=True):
        want = np.round(np.clip(linear_to_srgb(np.clip(model.render(LIGHTS), 0, None)), 0, 1) * 255) / 255
        assert got.shape == want.shape == (len(LIGHTS), H, W, 3)
        # the lights differ by far more than the tolerance, so a wrong term order, axis or light mapping fails
        assert np.abs(want[1] - want[2]).mean() > 20 / 255
        if cs == "lrgb":
            # OpenLIME's LRGB shader returns l * vec4(colour, 1): alpha = the luminance l, and its alpha
            # blending (layer into its offscreen buffer, then that onto the canvas) scales what it shows by
            # l^(1/2.2) * l^2 (OpenLIME's own behaviour: the same for Relight's LRGB files; RGB and HSH
            # are unaffected). Our planes are read right when the canvas is exactly that.
            info, planes = read_relight_planes(folder)
            b = np.stack([np.ones(len(LIGHTS)), LIGHTS[:, 0], LIGHTS[:, 1], LIGHTS[:, 0] ** 2,
                          LIGHTS[:, 0] * LIGHTS[:, 1], LIGHTS[:, 1] ** 2], axis=1)
            lum = np.clip(np.einsum("mk,hwk->mhw", b, planes[..., 3:]), 0, 1)[..., None]
            want = np.clip(want * lum ** (1 / 2.2 + 2), 0, 1)
        err = np.abs(got - want) * 255
        print(f"{kind}: |OpenLIME - cbm render| 8-bit mean {err.mean():.2f}, p99 {np.percentile(err, 99):.1f}")
        assert err.mean() < 1.0 and np.percentile(err, 99) <= 4.0, (kind, err.mean(), err.max())
