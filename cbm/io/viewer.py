"""`cbm export MODEL --format viewer --out DIR`: a self-contained WebGL2 page that renders the model per pixel.

The page (``DIR/index.html``, no network needed) holds each model's per-pixel parameters as 8-bit planes,
four to an RGBA layer of a 2D texture array, each plane with its own scale and bias (``value = byte / 255 *
scale + bias``); the height field and horizon offset of CBM's shadow model get two planes each (16 bits), since
a shadow boundary moves with the horizon. The fragment shader (``cbm/viewer/index.html``) evaluates the same
formulas as the Python renderers:

- PTM (``ptm``, ``ptm-lrgb``) and HSH (``hsh2``, ``hsh3``) bases;
- CBM (``cbm.models.cbm.CbmModel``) with a lambert/lambert4/bilinear base, height-field horizon shadows or
  none, the eq. 7 lobe (Gaussian or Cauchy), and a cosine/linear/biquadratic/paraboloid/Gaussian global model;
- a validated model (``cbm.models.validated``): the part that won the most pixels among those above, with its
  choice map as a layer the page lays over the render ("choice map" toggle, legend with each model's share).

Up to two models side by side (e.g. PTM next to CBM). `pack_model` is what the page gets, as plain arrays,
so that a test can check the packing without a browser.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError

MAX_PLANES = 64


class _Planes:
    def __init__(self, h: int, w: int):
        self.h, self.w = h, w
        self.data: list[np.ndarray] = []
        self.scale: list[float] = []
        self.bias: list[float] = []
        self.names: list[str] = []

    def add(self, name: str, plane: np.ndarray) -> int:
        """An 8-bit plane; returns its index."""
        p = np.nan_to_num(np.asarray(plane, np.float64).reshape(self.h, self.w))
        lo, hi = float(p.min()), float(p.max())
        scale = hi - lo if hi > lo else 1.0
        q = np.clip(np.rint((p - lo) / scale * 255.0), 0, 255).astype(np.uint8)
        self.data.append(q)
        self.scale.append(scale)
        self.bias.append(lo)
        self.names.append(name)
        return len(self.data) - 1

    def add16(self, name: str, plane: np.ndarray) -> int:
        """A 16-bit value as two planes (high byte, low byte); returns the index of the high one.
        The shader reads ``(hi * 256 + lo) / 65535 * scale + bias`` with the scale/bias of the high plane."""
        p = np.nan_to_num(np.asarray(plane, np.float64).reshape(self.h, self.w))
        lo, hi = float(p.min()), float(p.max())
        scale = hi - lo if hi > lo else 1.0
        q = np.clip(np.rint((p - lo) / scale * 65535.0), 0, 65535).astype(np.uint32)
        self.data += [(q >> 8).astype(np.uint8), (q & 255).astype(np.uint8)]
        self.scale += [scale, 1.0]
        self.bias += [lo, 0.0]
        self.names += [name, name + ".lo"]
        return len(self.data) - 2

    def layers(self) -> np.ndarray:
        """(L, H, W, 4) uint8 texture-array layers, planes packed four per layer."""
        n = len(self.data)
        if n > MAX_PLANES:
            raise InputError(f"viewer: {n} planes is more than the shader's {MAX_PLANES}")
        nl = max(1, (n + 3) // 4)
        out = np.zeros((nl, self.h, self.w, 4), np.uint8)
        for i, d in enumerate(self.data):
            out[i // 4, :, :, i % 4] = d
        return out


def _dequant(planes: _Planes, i: int) -> np.ndarray:
    return planes.data[i].astype(np.float64) / 255.0 * planes.scale[i] + planes.bias[i]


def pack_model(model: Any, name: str = "model") -> dict[str, Any]:
    """The page's description of one fitted model: uniforms, plane scale/bias and the texture layers."""
    from cbm.models.hsh import HshModel
    from cbm.models.ptm import PtmModel

    fitted = getattr(model, "fitted", model)
    inner = getattr(fitted, "inner", None)
    if inner is not None:  # a DecodedModel (sRGB file): the viewer shows the file's values, as RTIViewer does
        fitted = inner
    from cbm.models.validated import ValidatedModel

    if isinstance(fitted, ValidatedModel):
        return _pack_validated(fitted, name)
    if isinstance(fitted, PtmModel | HshModel):
        return _pack_linear(fitted, name)
    from cbm.models.cbm import CbmModel

    if isinstance(fitted, CbmModel):
        return _pack_cbm(fitted, name)
    raise InputError(f"viewer: model kind {getattr(fitted, 'kind', '?')!r} is not supported (PTM, HSH, CBM)")


def _pack_linear(m: Any, name: str) -> dict[str, Any]:
    from cbm.models.ptm import PtmModel

    coef = np.asarray(m.coef, np.float64)  # (H, W, K, C)
    h, w, k, c = coef.shape
    pl = _Planes(h, w)
    if isinstance(m, PtmModel):
        basis, order = 0, 0
        lrgb = m.rgb is not None
    else:
        basis, order = 1, int(m.order)
        lrgb = False
    if c not in (1, 3):
        raise InputError(f"viewer: {c} channels; expected 1 or 3")
    if lrgb:
        for j in range(k):
            pl.add(f"lum{j}", coef[:, :, j, 0])
        rgb = np.asarray(m.rgb, np.float64)
        rgb = np.repeat(rgb, 3, axis=2) if rgb.shape[2] == 1 else rgb
        for ch in range(3):
            pl.add(f"rgb{ch}", rgb[:, :, ch])
    else:
        for j in range(k):
            for ch in range(3):
                pl.add(f"c{j}.{ch}", coef[:, :, j, ch if c == 3 else 0])
    margin = float(getattr(m, "params", {}).get("theta_margin", 0.01)) if basis == 1 else 0.0
    u = {"type": 1, "basis": basis, "order": order, "nterms": k, "lrgb": int(lrgb), "theta_margin": margin,
         "encoded": int(getattr(m, "space", "linear") == "encoded")}  # sRGB-encoded values (cbm.fitspace)
    return _describe(name, str(m.kind), pl, u)


def _pack_cbm(m: Any, name: str) -> dict[str, Any]:
    from cbm.shadows import HeightShadow

    if m.stack is not None or m.base is None:
        raise InputError(f"viewer: CBM variant {m.kind!r} (interpolation of stored images) is not supported")
    if m.shadow is not None and not isinstance(m.shadow, HeightShadow):
        raise InputError(f"viewer: CBM shadow model {type(m.shadow).__name__} is not supported "
                         "(height-field shadows, as in 'cbm', or none)")
    bc = np.asarray(m.base.coef, np.float64)
    h, w, f = bc.shape
    pl = _Planes(h, w)
    u: dict[str, Any] = {"type": 2, "base_kind": {"bilinear": 0, "lambert": 1, "lambert4": 2}[m.base.kind],
                         "base_n": f}
    u["base0"] = pl.add("base0", bc[..., 0])
    for j in range(1, f):
        pl.add(f"base{j}", bc[..., j])
    chroma = np.asarray(m.base.chroma, np.float64)
    chroma = np.repeat(chroma, 3, axis=2) if chroma.shape[2] == 1 else chroma
    u["chroma0"] = pl.add("chroma0", chroma[..., 0])
    pl.add("chroma1", chroma[..., 1])
    pl.add("chroma2", chroma[..., 2])
    u["has_shadow"] = int(m.shadow is not None)
    if m.shadow is not None:
        sh = m.shadow
        hgt = np.asarray(sh.height, np.float64)
        u["height"] = pl.add16("height", hgt)
        u["offset"] = pl.add16("offset", np.asarray(sh.offset, np.float64))
        span = float(np.asarray(sh.height, np.float32).max() - np.asarray(sh.height, np.float32).min())
        u["t_max"] = int(min(max(h, w), np.ceil(span / np.tan(np.radians(5.0))) + 2))
        u["shadow_scale"] = float(sh.scale)
        u["softness"] = float(max(sh.softness, 1e-4))
    u["has_spec"] = int(m.specular is not None)
    if m.specular is not None:
        sp = m.specular
        mu = np.asarray(sp.mu, np.float64)
        if sp.space == "normal":
            # a narrow lobe moves by a visible amount for a normal 8 bits would round: 16-bit normal
            # planes and log width
            u["spec_mu"] = pl.add16("n_x", mu[..., 0])
            pl.add16("n_y", mu[..., 1])
            pl.add("eta", np.asarray(sp.eta, np.float64))
            pl.add16("log_delta", np.log(np.maximum(np.asarray(sp.delta, np.float64), 1e-6)))
            u["spec_shape"] = {"ggx": 2, "beckmann": 3}[sp.shape]
            cam = sp.camera if sp.camera is not None else (0.0, 0.0, 0.0)
            u["cam_x"], u["cam_y"], u["cam_h"] = (float(x) for x in cam)
        else:
            u["spec_mu"] = pl.add("mu_x", mu[..., 0])
            pl.add("mu_y", mu[..., 1])
            pl.add("eta", np.asarray(sp.eta, np.float64))
            pl.add("delta", np.maximum(np.asarray(sp.delta, np.float64), 1e-6))
            u["spec_shape"] = {"gaussian": 0, "cauchy": 1}[sp.shape]
        u["spec_tint"] = -1
        if sp.tint is not None:
            t = np.asarray(sp.tint, np.float64)
            t = np.repeat(t, 3, axis=2) if t.shape[2] == 1 else t
            u["spec_tint"] = pl.add("tint0", t[..., 0])
            pl.add("tint1", t[..., 1])
            pl.add("tint2", t[..., 2])
    u["has_global"] = int(m.global_ is not None)
    if m.global_ is not None:
        g = m.global_
        gc = np.asarray(g.coef, np.float64)  # (H, W, K, F)
        kk, ff = gc.shape[2:]
        u["global_kind"] = {"gaussian": 0, "biquadratic": 1, "paraboloid": 2, "linear": 3, "cosine": 4}[g.kind]
        u["global_k"], u["global_f"] = int(kk), int(ff)
        u["global0"] = pl.add("g0.0", gc[:, :, 0, 0])
        for ch in range(kk):
            for j in range(ff):
                if ch or j:
                    pl.add(f"g{ch}.{j}", gc[:, :, ch, j])
        u["global_cap"] = float(g.cap)
        u["global_chroma"] = -1
        if g.chroma is not None:
            gch = np.asarray(g.chroma, np.float64)
            gch = np.repeat(gch, 3, axis=2) if gch.shape[2] == 1 else gch
            u["global_chroma"] = pl.add("gchroma0", gch[..., 0])
            pl.add("gchroma1", gch[..., 1])
            pl.add("gchroma2", gch[..., 2])
        reason = np.asarray(g.reason, np.float64)
        reason = reason[..., None] if reason.ndim == 2 else reason  # (H, W, K) per channel, or one for all
        u["global_reason"] = pl.add("greason0", reason[..., 0])
        for ch in range(1, reason.shape[2]):
            pl.add(f"greason{ch}", reason[..., ch])
        u["global_reason_k"] = int(reason.shape[2])
    return _describe(name, str(m.kind), pl, u)


# colours of the choice-map layer, by candidate index (the report uses the same)
CHOICE_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                 (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))


def _pack_validated(m: Any, name: str) -> dict[str, Any]:
    """A validated model: its largest part the page can render (CBM, PTM or HSH), plus the choice map as a
    layer the page can lay over the render (``choice``: tile size, map, candidate names, colours, shares)."""
    won = m.won()
    supported = [k for k in won if _renderable(m.parts[k])]
    if not supported:
        raise InputError(f"viewer: none of the validated model's parts ({', '.join(won)}) can be shown "
                         "(PTM, HSH, CBM)")
    shown = supported[0]
    d = pack_model(m.parts[shown], name)
    d["kind"] = f"validated, showing {shown}"
    ty, tx = m.choice.shape
    d["choice"] = {"tile": int(m.tile), "tiles": [int(ty), int(tx)], "names": list(m.candidates),
                   "map_b64": base64.b64encode(np.ascontiguousarray(m.choice, np.uint8).tobytes()).decode("ascii"),
                   "colors": [list(CHOICE_COLORS[j % len(CHOICE_COLORS)]) for j in range(len(m.candidates))],
                   "won": {k: round(v, 4) for k, v in won.items()}, "shown": shown}
    return d


def _renderable(part: Any) -> bool:
    from cbm.models.cbm import CbmModel
    from cbm.models.hsh import HshModel
    from cbm.models.ptm import PtmModel
    from cbm.shadows import HeightShadow

    if isinstance(part, PtmModel | HshModel):
        return True
    return (isinstance(part, CbmModel) and part.stack is None and part.base is not None
            and (part.shadow is None or isinstance(part.shadow, HeightShadow)))


def _describe(name: str, kind: str, pl: _Planes, u: dict[str, Any]) -> dict[str, Any]:
    layers = pl.layers()
    return {"name": name, "kind": kind, "width": pl.w, "height": pl.h, "nplanes": len(pl.data),
            "scale": pl.scale, "bias": pl.bias, "planes": pl.names, "uniforms": u, "layers": layers}


def viewer_html(descs: list[dict[str, Any]], title: str = "cbm viewer") -> str:
    """The page with the models embedded (base64 of the texture layers)."""
    # beside the package's modules (package data); not importlib.resources: the editable install can import
    # `cbm` as a namespace package outside the repository, where resources.files("cbm") fails
    template = (Path(__file__).resolve().parents[1] / "viewer" / "index.html").read_text(encoding="utf-8")
    payload = []
    for d in descs:
        dd = {k: v for k, v in d.items() if k != "layers"}
        dd["layers_b64"] = base64.b64encode(np.ascontiguousarray(d["layers"]).tobytes()).decode("ascii")
        dd["nlayers"] = int(d["layers"].shape[0])
        payload.append(dd)
    blob = json.dumps({"title": title, "models": payload}).replace("</", "<\\/")
    return template.replace("/*__CBM_DATA__*/null", blob).replace("__CBM_TITLE__", title)


def write_viewer(folder: str | os.PathLike[str], models: list[tuple[str, Any]], title: str = "cbm viewer"
                 ) -> Path:
    """Write ``folder/index.html`` for up to two (name, model) pairs of the same image size."""
    from cbm.io.atomic import atomic_write_bytes

    if not 1 <= len(models) <= 2:
        raise InputError(f"viewer: 1 or 2 models, got {len(models)}")
    descs = [pack_model(m, n) for n, m in models]
    if len({(d["width"], d["height"]) for d in descs}) != 1:
        raise InputError("viewer: side-by-side models must have the same image size")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "index.html"
    atomic_write_bytes(path, viewer_html(descs, title).encode("utf-8"))
    return path


# --- driving a headless browser (tests, benchmarks) ------------------------------------------------------
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_browser() -> str | None:
    """Path of a Chromium-family browser, or None (CBM_BROWSER overrides)."""
    import shutil

    env = os.environ.get("CBM_BROWSER")
    if env:
        return env if shutil.which(env) or Path(env).is_file() else None
    for b in BROWSERS:
        path = shutil.which(b)
        if path:
            return path
    return None


def _run_page(page: Path, query: str, timeout: float) -> str:
    import re
    import subprocess

    browser = find_browser()
    if browser is None:
        raise InputError("no Chromium-family browser found (install Debian's 'chromium' or set CBM_BROWSER)")
    cmd = [browser, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-gpu-sandbox", "--virtual-time-budget=60000", "--dump-dom",
           f"{Path(page).resolve().as_uri()}?{query}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    m = re.search(r'<pre id="result"[^>]*>(.*?)</pre>', r.stdout, re.S)
    if not m or not m.group(1).strip():
        raise InputError(f"{page}: the page produced no result (browser exit {r.returncode}: "
                         f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else 'no output'})")
    text = m.group(1).strip()
    if text.startswith("ERROR"):
        raise InputError(f"{page}: {text}")
    return text


def browser_render(page: str | os.PathLike[str], light_dirs: np.ndarray, timeout: float = 120.0) -> np.ndarray:
    """Render the page's first model at (M, 3) lights in headless Chromium: (M, H, W, 3) float32 linear,
    read back from a float framebuffer (the shader's own numbers, before display encoding)."""
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    spec = ";".join(",".join(f"{v:.8f}" for v in row) for row in l)
    parts = _run_page(Path(page), f"test={spec}", timeout).split()
    w, h, n = int(parts[1]), int(parts[2]), int(parts[3])
    arr = np.frombuffer(base64.b64decode(parts[4]), np.float32).reshape(n, h, w, 4)
    return np.ascontiguousarray(arr[:, ::-1, :, :3])  # framebuffer rows run bottom to top


def browser_bench(page: str | os.PathLike[str], frames: int = 30, timeout: float = 300.0) -> str:
    """The page's own 4 MP frame-rate line, measured in headless Chromium (software GL unless a GPU is used)."""
    return _run_page(Path(page), f"bench={int(frames)}", timeout)[len("BENCH "):]
