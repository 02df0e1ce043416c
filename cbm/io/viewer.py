"""`cbm export MODEL --format viewer --out DIR`: a WebGL2 viewer over a tile pyramid of the model's planes.

``DIR`` holds ``index.html`` (the page, ``cbm/viewer/index.html``, with the manifest inlined), ``manifest.json``
(the same manifest, for other tools) and, per model, ``mN/LEVEL/ROW_COL.js``: one file per 256 x 256 tile of
each level of a pyramid (level 0 the full image, each next level half the size, down to one tile). A tile file
is one JavaScript call, ``cbmTile(model, level, row, col, "BASE64")``, so that a page opened from disk
(``file://``, where Chromium refuses ``fetch`` and reading back pixels of ``<img>`` tiles) can load it with a
``<script>`` element, and any static web server serves it as is. The base64 holds the zlib stream (the page
inflates it with ``DecompressionStream``) of the tile's planes, four to an RGBA layer, 8- or 16-bit
(``--bits``), each plane with its own scale and bias over the whole pyramid (``value = q / (2^bits - 1) *
scale + bias``), as RTI web formats quantize. Coarse levels average 2 x 2 quantized values (a sample for
planes holding codes); for PTM/HSH that is the exact average of the renders (they are linear in the
coefficients), for CBM it averages the parameters, which is what a coarse level costs (``bench/viewer.py``
measures it). CBM's height field also travels with an apron around each tile (the horizon march looks
``t_max`` pixels away), cut at 256 pixels.

The fragment shader evaluates the same formulas as the Python renderers:

- PTM (``ptm``, ``ptm-lrgb``) and HSH (``hsh2``, ``hsh3``) bases;
- CBM (``cbm.models.cbm.CbmModel``) with a lambert/lambert4/bilinear base, height-field horizon shadows,
  per-pixel logistic horizons (``cbm.shadows.LogisticShadow``, ``cbm-horizon``) or none, with the plain-RTI
  ambient and the shadow residual over the captured lights (``cbm.shadows.LightResidual``), the eq. 7 lobe
  (Gaussian or Cauchy, or GGX/Beckmann around the normal, and the metal path's anisotropic lobes with
  masking), and a cosine/linear/biquadratic/paraboloid/Gaussian global model;
- ``cbm-res`` (``cbm.models.cbm_residual.ResidualModel``): such a CBM plus the kernel residual over the fit
  lights, per pixel its (eps, lam) grid point, the alternative it is added to and the trend;
- a validated model (``cbm.models.validated``): the part that won the most pixels among those above, with its
  choice map and cross-validated error as layers.

Layers besides the render: normals and albedo (CBM: its lambert base; PTM/HSH: the least-squares lambert
fit of the model over a dome of lights, which the shader takes from the coefficients), CBM's shadow and
highlight masks at the current light, a validated model's choice map and CV error, and the held-out error
where ``--truth`` gives a capture with lights the fit did not use. Up to two models side by side, locked to
one view (e.g. PTM next to CBM). `pack_model` is what the page gets, as plain arrays, so a test can check
the packing without a browser.
"""

from __future__ import annotations

import base64
import json
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError

MAX_PLANES = 1024  # 256 RGBA layers: WebGL2's least MAX_ARRAY_TEXTURE_LAYERS
TILE = 256  # tile side (pixels) of every level
MAX_APRON = 256  # the height field's border around a tile; the horizon march is cut beyond it
BITS = (8, 16)


class _Planes:
    def __init__(self, h: int, w: int, bits: int = 8):
        if bits not in BITS:
            raise InputError(f"viewer: --bits must be 8 or 16, got {bits}")
        self.h, self.w, self.bits = h, w, bits
        self.full = (1 << bits) - 1
        self.data: list[np.ndarray] = []
        self.scale: list[float] = []
        self.bias: list[float] = []
        self.names: list[str] = []
        self.codes: set[int] = set()  # planes of integer codes: coarse levels sample them, never average
        self.pairs: set[int] = set()  # 8-bit storage: the high plane of a 16-bit value (the low one follows)

    def _quantize(self, plane: np.ndarray, full: int) -> tuple[np.ndarray, float, float]:
        p = np.nan_to_num(np.asarray(plane, np.float64).reshape(self.h, self.w), nan=0.0, posinf=0.0,
                          neginf=0.0)
        lo, hi = float(p.min()), float(p.max())
        scale = hi - lo if hi > lo else 1.0
        p -= lo
        p *= full / scale
        np.rint(p, out=p)
        np.clip(p, 0, full, out=p)
        return p.astype(np.uint16 if full > 255 else np.uint8), scale, lo

    def add(self, name: str, plane: np.ndarray, *, code: bool = False) -> int:
        """A plane of ``bits`` bits; returns its index."""
        q, scale, lo = self._quantize(plane, self.full)
        if code:
            self.codes.add(len(self.data))
        self.data.append(q)
        self.scale.append(scale)
        self.bias.append(lo)
        self.names.append(name)
        return len(self.data) - 1

    def add16(self, name: str, plane: np.ndarray) -> int:
        """A 16-bit value as two planes; returns the index of the first. 8-bit storage: high byte, low byte
        (the shader reads ``(hi * 256 + lo) / 65535 * scale + bias`` with the high plane's scale/bias);
        16-bit storage: the value, then an unused zero plane (so that plane indices do not depend on
        ``bits``)."""
        q, scale, lo = self._quantize(plane, 65535)
        if self.bits == 16:
            self.data += [q, np.zeros_like(q)]
        else:
            self.pairs.add(len(self.data))
            self.data += [(q >> 8).astype(np.uint8), (q & 255).astype(np.uint8)]
        self.scale += [scale, 1.0]
        self.bias += [lo, 0.0]
        self.names += [name, name + ".lo"]
        return len(self.data) - 2

    def nlayers(self) -> int:
        n = len(self.data)
        if n > MAX_PLANES:
            raise InputError(f"viewer: {n} planes is more than the shader's {MAX_PLANES}")
        return max(1, (n + 3) // 4)

    def layers(self) -> np.ndarray:
        """(L, H, W, 4) texture-array layers (uint8, or uint16 for 16-bit storage), four planes a layer."""
        return _layers(self.data, self.nlayers(), 0, self.h, 0, self.w, self.bits)

    def value16(self, i: int, data: list[np.ndarray] | None = None) -> np.ndarray:
        """The 16-bit integer value of the plane (pair) at ``i`` of ``data`` (default: level 0)."""
        d = self.data if data is None else data
        if self.bits == 16:
            return d[i]
        return (d[i].astype(np.uint16) << 8) | d[i + 1]


def _layers(data: list[np.ndarray], nl: int, y0: int, y1: int, x0: int, x1: int, bits: int) -> np.ndarray:
    out = np.zeros((nl * 4, y1 - y0, x1 - x0), np.uint8 if bits == 8 else np.uint16)
    for i, d in enumerate(data):
        out[i] = d[y0:y1, x0:x1]
    return np.ascontiguousarray(out.reshape(nl, 4, y1 - y0, x1 - x0).transpose(0, 2, 3, 1))


def _half(a: np.ndarray, code: bool = False) -> np.ndarray:
    """(H, W) integers -> (ceil(H/2), ceil(W/2)): the rounded mean of each 2 x 2 block (an odd edge row or
    column repeated), or its top-left sample for codes."""
    h, w = a.shape
    if code:
        return a[0::2, 0::2].copy()
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)), mode="edge")
    s = a[0::2, 0::2].astype(np.uint32)
    s += a[1::2, 0::2]
    s += a[0::2, 1::2]
    s += a[1::2, 1::2]
    s += 2
    s >>= 2
    return s.astype(a.dtype)


def _half_level(pl: _Planes, data: list[np.ndarray]) -> list[np.ndarray]:
    """The next level's planes: 16-bit pairs averaged as one value."""
    out: list[np.ndarray] = []
    i = 0
    while i < len(data):
        if i in pl.pairs:
            v = _half(pl.value16(i, data))
            out += [(v >> 8).astype(np.uint8), (v & 255).astype(np.uint8)]
            i += 2
            continue
        out.append(_half(data[i], i in pl.codes))
        i += 1
    return out


def level_sizes(h: int, w: int, tile: int = TILE) -> list[tuple[int, int]]:
    """(height, width) of each pyramid level: the image, then halves (rounded up) down to one tile."""
    sizes = [(int(h), int(w))]
    while max(sizes[-1]) > tile:
        hh, ww = sizes[-1]
        sizes.append(((hh + 1) // 2, (ww + 1) // 2))
    return sizes


def pack_model(model: Any, name: str = "model", bits: int = 8) -> dict[str, Any]:
    """The page's description of one fitted model: uniforms, plane scale/bias and the level-0 texture layers.

    Parameters
    ----------
    model : Model or FittedModel
        PTM, HSH, CBM (height-field, logistic-horizon or no shadows), `cbm` (such a CBM with a kernel
        residual) or a validated model with such a part.
    name : str
    bits : 8 or 16
        Bits per stored plane.

    Returns
    -------
    dict
        ``name, kind, width, height, nplanes, scale, bias, planes, uniforms`` and ``layers``, (L, H, W, 4)
        uint8 (uint16 for 16 bits), four planes a layer.
    """
    d = _pack(model, name, bits)
    d["nplanes"] = len(d["_planes"].data)
    d["layers"] = d["_planes"].layers()
    return d


def _drawn(model: Any) -> Any:
    """The fitted model the page draws: a `cbm.model.Model`'s fit, and a DecodedModel's (sRGB file) inner
    model, since the viewer shows the file's values, as RTIViewer does."""
    fitted = getattr(model, "fitted", model)
    inner = getattr(fitted, "inner", None)
    return fitted if inner is None else inner


def _pack(model: Any, name: str, bits: int) -> dict[str, Any]:
    from cbm.models.hsh import HshModel
    from cbm.models.ptm import PtmModel

    fitted = _drawn(model)
    from cbm.models.validated import ValidatedModel

    if isinstance(fitted, ValidatedModel):
        return _pack_validated(fitted, name, bits)
    if isinstance(fitted, PtmModel | HshModel):
        return _pack_linear(fitted, name, bits)
    from cbm.models.cbm import CbmModel

    if isinstance(fitted, CbmModel):
        return _pack_cbm(fitted, name, bits)
    from cbm.models.cbm_residual import ResidualModel

    if isinstance(fitted, ResidualModel):
        return _pack_residual(fitted, name, bits)
    raise InputError(f"viewer: model kind {getattr(fitted, 'kind', '?')!r} is not supported (PTM, HSH, CBM, "
                     "CBM with a kernel residual)")


def _pack_linear(m: Any, name: str, bits: int) -> dict[str, Any]:
    from cbm.models.ptm import PtmModel

    coef = np.asarray(m.coef)  # (H, W, K, C)
    h, w, k, c = coef.shape
    pl = _Planes(h, w, bits)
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
    u["lam"] = [[round(float(x), 9) for x in row] for row in _lambert_projection(basis, order, margin)]
    return _describe(name, str(m.kind), pl, u)


def _lambert_projection(basis: int, order: int, margin: float) -> np.ndarray:
    """(K, 3): a PTM/HSH pixel's lambert vector (albedo times normal) is ``coef.T @`` this: the least-squares
    lambert fit of the model's renders over a dome of lights. A PTM/HSH render is linear in its
    coefficients, so that fit is one matrix, ``pinv(L) B(L)``, which the shader applies to the planes it has
    (normals and albedo layers at no extra storage)."""
    from cbm.lights import directions, hemisphere
    from cbm.models.hsh import hsh_basis
    from cbm.models.ptm import ptm_basis

    l = directions(hemisphere(60, 10, 85))
    b = ptm_basis(l) if basis == 0 else hsh_basis(l, order, margin)
    return np.asarray((np.linalg.pinv(l) @ b).T)


def undrawn_terms(model: Any) -> list[str]:
    """What of ``model`` the page does not draw (one phrase each; empty when it draws all of it).

    The page draws every term of the CBM models it accepts: the height-field or per-pixel (logistic)
    horizon shadows with the shadow residual carried between the captured lights
    (`cbm.shadows.LightResidual`), the plain-RTI ambient, the microfacet lobe and the metal lobes
    (`cbm.specular.fit_metal`, anisotropic), the global part and a `cbm-res` residual (its alternatives and
    trend); `cbm export --format viewer` warns on stderr for any term listed here, rather than leaving a
    difference from `cbm render` unsaid.
    """
    fitted = _drawn(model)
    from cbm.models.validated import ValidatedModel

    if isinstance(fitted, ValidatedModel):
        won = [k for k in fitted.won() if _renderable(fitted.parts[k])]
        return undrawn_terms(fitted.parts[won[0]]) if won else []
    return []  # every term of the models _pack accepts (it refuses the others with a clear message)


def _pack_cbm(m: Any, name: str, bits: int) -> dict[str, Any]:
    from cbm.shadows import HeightShadow, LogisticShadow

    if m.stack is not None or m.base is None:
        raise InputError(f"viewer: CBM variant {m.kind!r} (interpolation of stored images) is not supported")
    if m.shadow is not None and not isinstance(m.shadow, HeightShadow | LogisticShadow):
        raise InputError(f"viewer: CBM shadow model {type(m.shadow).__name__} is not supported "
                         "(height-field shadows, as in 'cbm-phys', per-pixel horizons, as in 'cbm-horizon', "
                         "or none)")
    bc = np.asarray(m.base.coef, np.float64)
    h, w, f = bc.shape
    pl = _Planes(h, w, bits)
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
    if isinstance(m.shadow, LogisticShadow):
        _pack_logistic(m.shadow, pl, u)
        _pack_ambient_and_residual(m, pl, u)
    elif m.shadow is not None:
        sh = m.shadow
        u["shadow_kind"] = 0
        hgt = np.asarray(sh.height, np.float64)
        u["height"] = pl.add16("height", hgt)
        u["offset"] = pl.add16("offset", np.asarray(sh.offset, np.float64))
        span = float(np.asarray(sh.height, np.float32).max() - np.asarray(sh.height, np.float32).min())
        u["t_max"] = int(min(max(h, w), np.ceil(span / np.tan(np.radians(5.0))) + 2))
        u["shadow_scale"] = float(sh.scale)
        u["softness"] = float(max(sh.softness, 1e-4))
        _pack_ambient_and_residual(m, pl, u)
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
            u["metal"] = -1
            if sp.metal is not None and np.any(sp.metal):  # fit_metal's lobe: anisotropic, with masking
                u["metal"] = pl.add("metal", np.asarray(sp.metal, np.float64), code=True)
                a = sp.aniso
                u["aniso_angle"] = float(np.radians(0.0 if a is None else a.angle_deg))
                u["aniso_ratio"] = float(1.0 if a is None else a.ratio)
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
        u["global_reason"] = pl.add("greason0", reason[..., 0], code=True)
        for ch in range(1, reason.shape[2]):
            pl.add(f"greason{ch}", reason[..., ch], code=True)
        u["global_reason_k"] = int(reason.shape[2])
    return _describe(name, str(m.kind), pl, u)


LOGISTIC_FEATURES = ("horizon", "biquadratic")  # the shader's codes of cbm.shadows.shadow_features' sets


def _pack_logistic(sh: Any, pl: _Planes, u: dict[str, Any]) -> None:
    """A per-pixel horizon (`cbm.shadows.LogisticShadow`, ``cbm-horizon``): ``v = sigmoid(coef . f(l))``, the
    6 coefficients as 16-bit planes (on the sponge, 8-bit ones moved the visibility by up to 0.014 at 200
    random lights, 16-bit ones by 5e-5); the page computes the features of the light itself
    (``shadow_features``)."""
    coef = np.asarray(sh.coef, np.float64)  # (H, W, 6)
    if sh.features not in LOGISTIC_FEATURES or coef.shape[2] != 6:
        raise InputError(f"viewer: logistic shadow features {sh.features!r} with {coef.shape[2]} coefficients "
                         f"are not supported (6, one of {', '.join(LOGISTIC_FEATURES)})")
    u["shadow_kind"], u["shadow_features"] = 1, LOGISTIC_FEATURES.index(sh.features)
    u["lcoef"] = pl.add16("lcoef0", coef[..., 0])
    for j in range(1, 6):
        pl.add16(f"lcoef{j}", coef[..., j])


def _pack_ambient_and_residual(m: Any, pl: _Planes, u: dict[str, Any]) -> None:
    """A height-field or per-pixel horizon CBM's plain-RTI ambient (``v + (1 - v) ambient``) and shadow residual
    (`cbm.shadows.LightResidual`): per captured light i its residual r_i and the shadow term's own visibility
    there vf_i (the gate), planes; the kernel over the lights depends on the light alone, so the page
    computes it per frame (``lr_dirs``, widths, floor) and the shader takes, per pixel,
    ``v + sum_i g_i k_i r_i / (sum_i g_i k_i + floor)``, ``g_i = exp(-((v - vf_i) / gate)^2 / 2)``."""
    u["ambient"] = -1
    if m.ambient is not None:
        u["ambient"] = pl.add("ambient", np.asarray(m.ambient, np.float64))
    lr = m.shadow_residual
    u["lr_n"] = 0
    if lr is None:
        return
    res = np.asarray(lr.residual)
    n = res.shape[2]
    ld = np.asarray(lr.light_dirs, np.float64).reshape(-1, 3)
    u["lr_n"], u["lr_dirs"] = int(n), [[round(float(x), 9) for x in row] for row in ld]
    u["lr_width_el"], u["lr_width_az"] = float(lr.width_el), float(lr.width_az)
    u["lr_floor"], u["lr_gate"] = float(lr.floor), float(lr.gate)
    u["lr_res"] = pl.add("lr.r0", res[..., 0])
    for i in range(1, n):
        pl.add(f"lr.r{i}", res[..., i])
    # the gate compares with the visibility the residual was taken against: with the ambient for the base,
    # without it for the highlight (CbmModel.shadow_mask(ambient=...)); one set when there is no ambient.
    # One light at a time (a 24 MP model's N visibilities in float64 would be 6 GB)
    amb = None if m.ambient is None else np.asarray(m.ambient, np.float64)
    vf = [pl.add(f"lr.vf{i}", _visibility(m, ld[i], amb)) for i in range(n)]
    u["lr_vf"] = u["lr_vf0"] = vf[0]
    if amb is not None:  # without the ambient, for the highlight's gate
        u["lr_vf0"] = [pl.add(f"lr.vf0.{i}", _visibility(m, ld[i], None)) for i in range(n)][0]


def _visibility(m: Any, light: np.ndarray, ambient: np.ndarray | None) -> np.ndarray:
    v = np.asarray(m.shadow.mask(light[None])[0], np.float64)
    return v if ambient is None else v + (1.0 - v) * ambient


ALTERNATIVES = ("full", "no_lobe", "no_shadow", "trend")  # the shader's codes of cbm_residual's alternatives
MAX_RES_GRID = 31  # (eps, lam) grid points a residual may use: rows of the page's kernel texture


def _pack_residual(m: Any, name: str, bits: int) -> dict[str, Any]:
    """`cbm-res` (`cbm.models.cbm_residual.ResidualModel`): the physical CBM's planes, then the residual.

    The model renders ``sum_i k_i(l) alpha_i``, ``k_i(l) = exp(-|l - c_i|^2 / eps^2)``, with ``alpha = (K + lam
    I)^-1 r`` for the pixel's grid point (eps, lam) and ``r`` its residuals at the fit lights. The alphas of the
    wide kernels are large and cancel (|alpha| ~ 50 where r is ~ 0.1): 8-bit alpha planes were 0.56 off in a
    render, 16-bit 0.002. So the planes hold ``r = (K + lam I) alpha`` per light and channel (bounded by the
    data; 8 bits: 0.001 off) and the page takes ``w(l) = (K + lam I)^-1 k(l)``, which depends on the light and
    the grid point alone, per frame on the CPU: the shader's sum is ``w(l) . r``. A code plane says which grid
    point (0: no residual, s: the s-th of ``res_grid``), another the alternative the residual is added to
    (``ALTERNATIVES``), and 3 planes per channel the trend."""
    from cbm.models.cbm import CbmModel
    from cbm.models.cbm_residual import _kernel

    phys = _drawn(m.physical)
    if not isinstance(phys, CbmModel):
        raise InputError(f"viewer: the residual's physical part {getattr(phys, 'kind', '?')!r} is not a CBM")
    d = _pack_cbm(phys, name, bits)
    pl: _Planes = d["_planes"]
    u = d["uniforms"]
    alpha = np.asarray(m.alpha, np.float64)  # (H, W, N, C)
    n, c = alpha.shape[2:]
    if c not in (1, 3):
        raise InputError(f"viewer: residual of {c} channels; expected 1 or 3")
    centers = np.asarray(m.centers, np.float64)
    choice = np.asarray(m.choice)
    used = [int(g) for g in np.unique(choice) if g > 0]
    code = np.zeros(choice.shape, np.float64)
    r = np.zeros_like(alpha)
    for slot, g in enumerate(used):
        sel = choice == g
        eps, lam = m.grid[g - 1]
        code[sel] = slot + 1
        r[sel] = np.einsum("nm,pmc->pnc", _kernel(centers, centers, eps) + lam * np.eye(n), alpha[sel])
    u.update({"has_res": 1, "res_n": int(n), "res_c": int(c),
              "res_grid": [[float(m.grid[g - 1][0]), float(m.grid[g - 1][1])] for g in used],
              "res_centers": [[round(float(x), 9) for x in row] for row in centers],
              "res_encoded": int(m.space == "encoded"),
              "res_encode_phys": int(m.space == "encoded" and m.response == "decoded")})
    if len(used) > MAX_RES_GRID:
        raise InputError(f"viewer: the residual uses {len(used)} (eps, lam) grid points; the page takes "
                         f"{MAX_RES_GRID}")
    u["res_width"] = pl.add("res.grid", code, code=True)
    u["res_alpha"] = pl.add("res.r0.0", r[:, :, 0, 0])
    for i in range(n):
        for ch in range(c):
            if i or ch:
                pl.add(f"res.r{i}.{ch}", r[:, :, i, ch])
    u["res_alt"] = -1
    if m.base is not None:
        ids = np.array([ALTERNATIVES.index(a) for a in m.alternatives], np.float64)
        u["res_alt"] = pl.add("res.alt", ids[np.asarray(m.base, np.intp)], code=True)
    u["res_trend"] = -1
    if m.trend is not None:
        t = np.asarray(m.trend, np.float64)  # (H, W, 3, C)
        for k in range(3):
            for ch in range(c):
                j = pl.add(f"res.t{k}.{ch}", t[:, :, k, ch])
                u["res_trend"] = j if u["res_trend"] < 0 else u["res_trend"]
    d["kind"] = str(m.kind)
    return d


# colours of the choice-map layer, by candidate index (the report uses the same)
CHOICE_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                 (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))


def _pack_validated(m: Any, name: str, bits: int) -> dict[str, Any]:
    """A validated model: its largest part the page can render (CBM, PTM or HSH), plus the choice map and
    the CV error as layers (``choice``: region size, map, candidate names, colours, shares, the chosen
    candidate's CV RMSE per region and which regions the fold fits scored)."""
    won = m.won()
    supported = [k for k in won if _renderable(m.parts[k])]
    if not supported:
        raise InputError(f"viewer: none of the validated model's parts ({', '.join(won)}) can be shown "
                         "(PTM, HSH, CBM)")
    shown = supported[0]
    d = _pack(m.parts[shown], name, bits)
    d["kind"] = f"validated, showing {shown}"
    ty, tx = m.choice.shape
    cv = np.take_along_axis(np.asarray(m.cv_rmse, np.float32), m.choice[..., None].astype(np.intp), axis=2)[..., 0]
    d["choice"] = {"tile": int(m.tile), "tiles": [int(ty), int(tx)], "names": list(m.candidates),
                   "map_b64": _b64(np.asarray(m.choice, np.uint8)),
                   "colors": [list(CHOICE_COLORS[j % len(CHOICE_COLORS)]) for j in range(len(m.candidates))],
                   "won": {k: round(v, 4) for k, v in won.items()}, "shown": shown,
                   "cv_b64": _b64(np.nan_to_num(cv).astype("<f4")), "cv_max": float(np.nanmax(cv)) if cv.size else 0.0,
                   "sampled_b64": _b64(np.asarray(m.sampled, np.uint8))}
    return d


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _renderable(part: Any) -> bool:
    from cbm.models.cbm import CbmModel
    from cbm.models.hsh import HshModel
    from cbm.models.ptm import PtmModel
    from cbm.shadows import HeightShadow, LogisticShadow

    if isinstance(part, PtmModel | HshModel):
        return True
    from cbm.models.cbm_residual import ResidualModel

    if isinstance(part, ResidualModel):
        return _renderable(_drawn(part.physical))
    return (isinstance(part, CbmModel) and part.stack is None and part.base is not None
            and (part.shadow is None or isinstance(part.shadow, HeightShadow)
                 or (isinstance(part.shadow, LogisticShadow) and part.shadow.features in LOGISTIC_FEATURES)))


def _describe(name: str, kind: str, pl: _Planes, u: dict[str, Any]) -> dict[str, Any]:
    u.setdefault("heldout", -1)
    return {"name": name, "kind": kind, "width": pl.w, "height": pl.h, "nplanes": len(pl.data),
            "scale": pl.scale, "bias": pl.bias, "planes": pl.names, "uniforms": u, "_planes": pl}


def heldout_error(model: Any, truth: Any) -> tuple[np.ndarray, int]:
    """Per-pixel RMSE (linear) of ``model`` (a `cbm.model.Model`) at the lights of ``truth`` (a FitInput of the
    same capture) that the fit did not use (more than 0.5 degrees from every fit light).

    Returns
    -------
    (H, W) float32 RMSE over those lights and the channels, and how many lights that was.
    """
    fit_l = np.asarray(model.light_dirs, np.float64).reshape(-1, 3)
    if not len(fit_l):
        raise InputError("--truth: the model does not record its fit lights (a .ptm/.rti?), so no light is "
                         "known to be held out")
    l = np.asarray(truth.light_dirs, np.float64)
    cos = (l / np.linalg.norm(l, axis=1, keepdims=True)) @ (fit_l / np.linalg.norm(fit_l, axis=1)[:, None]).T
    held = np.flatnonzero(cos.max(axis=1) < np.cos(np.radians(0.5)))
    if not len(held):
        raise InputError("--truth: every light of the capture was used by the fit: no held-out lights to score")
    h, w, c = model.shape
    if tuple(truth.direct.shape[1:3]) != (h, w):
        raise InputError(f"--truth: images are {truth.direct.shape[2]}x{truth.direct.shape[1]}, the model "
                         f"{w}x{h}")
    sse = np.zeros((h, w), np.float64)
    for i in held:  # one light at a time: memory of one image
        want = truth.direct[i] if truth.global_ is None else truth.direct[i] + truth.global_[i]
        got = model.render(l[i:i + 1], encoded=False)[0]
        sse += ((got - want) ** 2).sum(axis=-1)
    return np.sqrt(sse / (len(held) * c)).astype(np.float32), int(len(held))


def _manifest_entry(d: dict[str, Any], folder: str, sizes: list[tuple[int, int]], aprons: list[int],
                    tile: int) -> dict[str, Any]:
    out = {k: v for k, v in d.items() if not k.startswith("_")}
    pl: _Planes = d["_planes"]
    out.update({"dir": folder, "nlayers": pl.nlayers(), "nplanes": len(pl.data),
                "levels": [list(s) for s in sizes], "aprons": aprons,
                "tiles": [[-(-hh // tile), -(-ww // tile)] for hh, ww in sizes]})
    return out


def _apron(pl: _Planes, u: dict[str, Any], level: int) -> int:
    """Border (pixels of ``level``) of the height field around each tile: the march's reach, at most
    MAX_APRON; 0 without shadows."""
    if not u.get("has_shadow") or u.get("shadow_kind"):  # a per-pixel horizon needs no neighbours
        return 0
    return int(min(MAX_APRON, -(-int(u["t_max"]) // (1 << level)) + 2))


def _tile_js(mi: int, k: int, ty: int, tx: int, body: bytes, level: int) -> bytes:
    z = zlib.compress(body, level) if level else body
    return b"cbmTile(%d,%d,%d,%d,\"" % (mi, k, ty, tx) + base64.b64encode(z) + b"\");\n"


def _write_level(folder: Path, mi: int, k: int, pl: _Planes, data: list[np.ndarray], apron: int,
                 u: dict[str, Any], tile: int, zlevel: int, pool: Any) -> None:
    hh, ww = data[0].shape
    nl = pl.nlayers()
    hpad = None
    if apron:
        hpad = np.pad(pl.value16(int(u["height"]), data), apron, mode="edge")
    (folder / str(k)).mkdir(parents=True, exist_ok=True)

    def one(ty: int, tx: int) -> None:
        y0, x0 = ty * tile, tx * tile
        y1, x1 = min(hh, y0 + tile), min(ww, x0 + tile)
        body = _layers(data, nl, y0, y1, x0, x1, pl.bits).astype("<u2" if pl.bits == 16 else np.uint8).tobytes()
        if hpad is not None:
            body += np.ascontiguousarray(hpad[y0:y1 + 2 * apron, x0:x1 + 2 * apron]).astype("<u2").tobytes()
        (folder / str(k) / f"{ty}_{tx}.js").write_bytes(_tile_js(mi, k, ty, tx, body, zlevel))

    jobs = [(ty, tx) for ty in range(-(-hh // tile)) for tx in range(-(-ww // tile))]
    list(pool.map(lambda j: one(*j), jobs))


def write_viewer(folder: str | os.PathLike[str], models: list[tuple[str, Any]], title: str = "cbm viewer",
                 *, bits: int = 8, tile: int = TILE, compress: int = 1,
                 heldout: dict[int, tuple[np.ndarray, int]] | None = None) -> Path:
    """Write the viewer folder for up to two (name, model) pairs of the same image size.

    Parameters
    ----------
    folder : path
        Created if missing; ``index.html``, ``manifest.json`` and ``m0/``, ``m1/`` (the tiles) go there.
    models : list of (name, Model or FittedModel)
        One, or two shown side by side (the first on the left).
    title : str
    bits : 8 or 16
        Bits per stored plane.
    tile : int
        Tile side in pixels.
    compress : int
        zlib level of the tiles (0: stored as is).
    heldout : dict, optional
        Model index -> ((H, W) held-out RMSE, number of held-out lights), as `heldout_error` gives: the
        held-out error layer of that model.

    Returns
    -------
    Path of ``index.html``.
    """
    from concurrent.futures import ThreadPoolExecutor

    from cbm.io.atomic import atomic_write_bytes

    if not 1 <= len(models) <= 2:
        raise InputError(f"viewer: 1 or 2 models, got {len(models)}")
    if not 16 <= tile <= 2048:
        raise InputError(f"viewer: tile side {tile} out of range (16..2048)")
    descs = [_pack(m, n, bits) for n, m in models]
    if len({(d["width"], d["height"]) for d in descs}) != 1:
        raise InputError("viewer: side-by-side models must have the same image size")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        for mi, d in enumerate(descs):
            pl: _Planes = d["_planes"]
            if heldout and mi in heldout:
                err, n_held = heldout[mi]
                d["uniforms"]["heldout"] = pl.add16("heldout", err)
                d["heldout_max"], d["heldout_lights"] = float(np.max(err)) if err.size else 0.0, int(n_held)
            sizes = level_sizes(pl.h, pl.w, tile)
            aprons = [_apron(pl, d["uniforms"], k) for k in range(len(sizes))]
            data = pl.data
            for k in range(len(sizes)):
                if k:
                    data = _half_level(pl, data)
                _write_level(out / f"m{mi}", mi, k, pl, data, aprons[k], d["uniforms"], tile, compress, pool)
            entries.append(_manifest_entry(d, f"m{mi}", sizes, aprons, tile))
    manifest = {"format": "cbm-viewer-tiles", "version": 3, "title": title, "tile": tile, "bits": bits,
                "compression": "zlib" if compress else "none", "models": entries}
    atomic_write_bytes(out / "manifest.json", json.dumps(manifest, indent=1).encode("utf-8"))
    path = out / "index.html"
    atomic_write_bytes(path, viewer_html(manifest).encode("utf-8"))
    return path


def viewer_html(manifest: dict[str, Any]) -> str:
    """The page, with ``manifest`` inlined (a page opened from disk cannot fetch a sibling JSON file)."""
    # beside the package's modules (package data); not importlib.resources: the editable install can import
    # `cbm` as a namespace package outside the repository, where resources.files("cbm") fails
    template = (Path(__file__).resolve().parents[1] / "viewer" / "index.html").read_text(encoding="utf-8")
    title = str(manifest.get("title", "cbm viewer"))
    blob = json.dumps(manifest).replace("</", "<\\/")
    return template.replace("/*__CBM_DATA__*/null", blob).replace("__CBM_TITLE__", _html_escape(title))


def _html_escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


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


def _browser_cmd(url: str, window: tuple[int, int], extra: list[str]) -> list[str]:
    browser = find_browser()
    if browser is None:
        raise InputError("no Chromium-family browser found (install Debian's 'chromium' or set CBM_BROWSER)")
    return [browser, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--disable-gpu-sandbox", "--hide-scrollbars", f"--window-size={window[0]},{window[1]}",
            "--force-device-scale-factor=1", "--virtual-time-budget=120000", *extra, url]


def page_url(page: str | os.PathLike[str], query: str = "") -> str:
    """``file://`` URL of a page (an ``http://`` URL is kept), with ``query``."""
    p = str(page)
    base = p if p.startswith(("http://", "https://", "file://")) else Path(p).resolve().as_uri()
    return f"{base}?{query}" if query else base


def run_page(page: str | os.PathLike[str], query: str, timeout: float = 120.0,
             window: tuple[int, int] = (800, 600)) -> str:
    """Open the page (path or URL) with ``query`` in headless Chromium; the text it leaves in ``#result``.

    Raises InputError when the page wrote nothing or an ``ERROR`` line."""
    import re
    import subprocess

    cmd = _browser_cmd(page_url(page, query), window, ["--dump-dom"])
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    m = re.search(r'<pre id="result"[^>]*>(.*?)</pre>', r.stdout, re.S)
    if not m or not m.group(1).strip():
        raise InputError(f"{page}: the page produced no result (browser exit {r.returncode}: "
                         f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else 'no output'})")
    text = m.group(1).strip()
    if text.startswith("ERROR"):
        raise InputError(f"{page}: {text}")
    return text



def browser_screenshot(page: str | os.PathLike[str], query: str, png: str | os.PathLike[str],
                       window: tuple[int, int] = (800, 600), timeout: float = 120.0) -> Path:
    """A PNG screenshot of the page (path or URL) with ``query`` at ``window`` size, taken once the page has
    loaded its tiles (virtual time: the browser runs the page until its loads and timers are done)."""
    import subprocess

    out = Path(png).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = _browser_cmd(page_url(page, query), window, [f"--screenshot={out}"])
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if not out.is_file():
        raise InputError(f"{page}: no screenshot (browser exit {r.returncode})")
    return out


def browser_render(page: str | os.PathLike[str], light_dirs: np.ndarray, timeout: float = 120.0) -> np.ndarray:
    """Render the page's first model at (M, 3) lights in headless Chromium: (M, H, W, 3) float32 linear,
    read back from a float framebuffer (the shader's own numbers, before display encoding), drawn from the
    full-resolution tiles."""
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    spec = ";".join(",".join(f"{v:.8f}" for v in row) for row in l)
    parts = run_page(Path(page), f"test={spec}", timeout).split()
    w, h, n = int(parts[1]), int(parts[2]), int(parts[3])
    arr = np.frombuffer(base64.b64decode(parts[4]), np.float32).reshape(n, h, w, 4)
    return np.ascontiguousarray(arr[:, ::-1, :, :3])  # framebuffer rows run bottom to top


def browser_view(page: str | os.PathLike[str], query: str, size: tuple[int, int] = (64, 48),
                 timeout: float = 120.0) -> tuple[np.ndarray, dict[str, Any]]:
    """What the page shows (its canvas, (H, W, 3) uint8 as displayed, ``size`` = (W, H) framebuffer
    pixels) at the view and light of ``query`` (``view=CX,CY,ZOOM&light=X,Y,Z&layer=...``: image pixel
    (CX, CY) at the centre, ZOOM framebuffer pixels per image pixel), once the tiles in view have loaded,
    and the page's own account of it (``level``, ``tiles_in_view``, ``tiles_requested``, ``renderer``)."""
    text = run_page(page, f"{query}&probe=shot&size={size[0]}x{size[1]}", timeout,
                    (max(320, size[0]), max(240, size[1])))
    head, _, b64 = text.partition("\n")
    info = json.loads(head[len("SHOT "):])
    arr = np.frombuffer(base64.b64decode(b64.strip()), np.uint8).reshape(info["height"], info["width"], 4)
    return np.ascontiguousarray(arr[::-1, :, :3]), info


class _ClockServer:
    """The page's folder over http on 127.0.0.1, with ``/__clock`` answering this machine's clock (seconds):
    the real time a headless page's probe reads (its own clock is virtual)."""

    def __init__(self, folder: Path):
        import threading
        from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

        class Handler(SimpleHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def do_GET(self) -> None:
                if self.path.startswith("/__clock"):
                    import time

                    body = f"{time.perf_counter():.6f}".encode()
                    self.send_response(200)
                    self.send_header("Content-Type", "text/plain")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                    return
                super().do_GET()

        self.srv = ThreadingHTTPServer(("127.0.0.1", 0), lambda *a: Handler(*a, directory=str(folder)))
        self.thread = threading.Thread(target=self.srv.serve_forever, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        return f"http://127.0.0.1:{self.srv.server_address[1]}"

    def __exit__(self, *exc: object) -> None:
        self.srv.shutdown()
        self.srv.server_close()


def _timed_probe(page: str | os.PathLike[str], query: str, timeout: float, window: tuple[int, int]) -> str:
    p = Path(page)
    with _ClockServer(p.parent) as base:
        return run_page(f"{base}/{p.name}", f"{query}&clock={base}/__clock", timeout, window)


def browser_frame_time(page: str | os.PathLike[str], frames: int = 5, size: tuple[int, int] = (1920, 1080),
                       query: str = "view=fit", timeout: float = 600.0) -> dict[str, Any]:
    """The page's frame time with a ``size`` framebuffer (the tiles in view loaded first, the light moving
    between frames), timed by the real clock: ``ms_per_frame``, ``renderer`` (the GL renderer string:
    SwiftShader when no GPU is used), ``level``, ``tiles_drawn``, ``width``, ``height``."""
    text = _timed_probe(page, f"{query}&probe=frames&frames={int(frames)}&size={size[0]}x{size[1]}", timeout,
                        (min(size[0], 1920), min(size[1], 1080)))
    return dict(json.loads(text[len("FRAMES "):]))


def browser_bench(page: str | os.PathLike[str], frames: int = 30, timeout: float = 300.0) -> str:
    """The page's own 4 MP frame-rate line, measured in headless Chromium (software GL unless a GPU is used)."""
    return _timed_probe(page, f"bench={int(frames)}", timeout, (800, 600))[len("BENCH "):]
