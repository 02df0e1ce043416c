"""CBM completed by a residual component: the physical terms where they hold, the data where they do not.

    render(l) = out( phys(l) + r(l) ),   r(l) = sum_i alpha_i exp(-|l - l_i|^2 / eps^2)

per pixel and channel, with the fit lights l_i as centres (docs/decisions/cbm-residual.md):

1. **Physical part**: a CBM variant (``cbm`` for separated input, ``cbm-rti`` for plain images) fitted as the
   registry fits it. ``response`` says which values it models on an sRGB input: ``"decoded"`` (linear
   radiance, the sRGB curve undone, as ``cbm-rti``) or ``"stored"`` (the stored values taken as linear, as
   ``cbm-rti@linear`` of :mod:`cbm.models.validated`; RealRTI's JPEGs hold nearly linear values).
2. **Residual** in ``space`` (``"encoded"``: the stored sRGB values, where the error is seen and the RTI
   baselines fit, the default for sRGB inputs; ``"linear"`` otherwise): ``r_i`` = the stored value at fit
   light i minus the physical part's value there, 0 at samples that are invalid (missing, not saturated:
   saturated samples are fitted in the encoded space, as ``cbm.fitspace`` does for the baselines).
3. **Kernel ridge, chosen by exact leave-one-out**: for each width ``eps`` (``EPS_FACTORS`` x the median
   nearest-light spacing) and smoothing ``lam`` (``LAMBDAS``; the kernel's diagonal is 1), ``alpha = (K + lam
   I)^-1 r``, one eigendecomposition of K per width shared by every pixel. The leave-one-out residual is
   exact in closed form, ``e = (I - H) r / (1 - diag H)`` with ``H = K (K + lam I)^-1``. Each pixel takes
   the (eps, lam), or **no residual at all**, whose squared LOO error (valid samples, all channels), box-
   filtered over ``(2 CHOICE_RADIUS + 1)^2`` pixels, is least: the residual is dropped where it does not
   predict unseen lights, so the model is no more than the data support. No trend: far from every fit light
   the residual decays to 0 and the physics alone renders, which is the point (a light between or beyond
   the samples gets the physics' shadow edge and highlight, corrected by what the neighbours saw).

``out`` is the decoding of the encoded value (clamped at 0, as :func:`cbm.fitspace.decode`) or, in the
linear space, the value clamped at 0. Renders are linear, as the registry's contract asks.

Registered as ``cbm-res`` (physical part ``cbm``) and ``cbm-rti-res`` (physical part ``cbm-rti``). Stores
the physical part's numbers plus ``N C + 1`` per pixel (alpha, the choice), like an RBF.

Model file: the physical part's arrays prefixed ``phys.`` (its meta in ``params.physical``), ``res.alpha``
(H, W, N, C) float32, ``res.choice`` (H, W) uint8 (0 = no residual, g >= 1: grid point g - 1 of
``params.grid``, the (eps, lam) pairs), ``res.centers`` (N, 3) (shared).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from cbm import models as registry
from cbm.data import FitInput
from cbm.errors import InputError
from cbm.fitspace import decode, encode, fitted_values, resolve_saturated, resolve_space
from cbm.models import FittedModel, apply_intensities, check_light_dirs, register

__all__ = ["ResidualModel", "fit_residual_cbm", "add_residual", "resolve_response", "residual_grid",
           "loo_kernel_ridge", "RESPONSES", "EPS_FACTORS", "LAMBDAS"]

EPS_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.5, 4.0)
LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0)
CHOICE_RADIUS = 2
RESPONSES = ("decoded", "stored", "auto")
RESPONSE_SAMPLE_PIXELS = 16384  # pixels of the strided sample an "auto" response is chosen on
PREFIX = "phys."
# the options this module reads; everything else goes to the physical part's fit
OWN_OPTIONS = ("response", "space", "physical", "eps_factors", "lambdas", "choice_radius", "response_loo_rmse")


def _nearest_spacing(l: np.ndarray) -> float:
    d = np.sqrt(np.maximum(((l[:, None] - l[None]) ** 2).sum(-1), 0.0))
    np.fill_diagonal(d, np.inf)
    nn = d.min(axis=1)
    med = float(np.median(nn[np.isfinite(nn)])) if np.isfinite(nn).any() else 0.0
    return med if med > 1e-6 else 0.5


def _kernel(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    d2 = np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0.0)
    return np.exp(-d2 / (eps * eps))


def residual_grid(light_dirs: np.ndarray, eps_factors: tuple[float, ...] = EPS_FACTORS,
                  lambdas: tuple[float, ...] = LAMBDAS) -> list[tuple[float, float]]:
    """The (eps, lam) pairs the residual chooses between, for a fit light set: widths in units of the
    median nearest-light spacing (chord distance), so the grid follows the light set, not a scene."""
    h0 = _nearest_spacing(np.asarray(light_dirs, np.float64))
    return [(float(k * h0), float(lm)) for k in eps_factors for lm in lambdas]


def loo_kernel_ridge(light_dirs: np.ndarray, r: np.ndarray, grid: list[tuple[float, float]],
                     weight: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Exact leave-one-out errors of kernel ridge on the residuals ``r``, for every grid point.

    Parameters
    ----------
    light_dirs : (N, 3)
        The fit lights (the kernel's centres).
    r : (N, P, C)
        Residuals per light, pixel and channel.
    grid : list of (eps, lam)
        From :func:`residual_grid`.
    weight : (N, P), optional
        1 where a sample counts in the error (valid), 0 where not; default all.

    Returns
    -------
    sse : (1 + G, P) float64
        Sum over lights and channels of the squared LOO errors: row 0 for no residual (``r`` itself), row
        g + 1 for grid point g.
    solvers : list of (N, N) float64
        ``(K + lam I)^-1`` per grid point: ``alpha = solvers[g] @ r``.
    """
    l = np.asarray(light_dirs, np.float64)
    n, p, c = r.shape
    rr = np.asarray(r, np.float64).reshape(n, p * c)
    w = np.ones((n, p)) if weight is None else np.asarray(weight, np.float64)
    sse = np.empty((1 + len(grid), p))
    sse[0] = (w * (rr.reshape(n, p, c) ** 2).sum(-1)).sum(0)
    solvers: list[np.ndarray] = []
    eig: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for g, (eps, lam) in enumerate(grid):
        if eps not in eig:
            s, u = np.linalg.eigh(_kernel(l, l, eps))
            s = np.maximum(s, 0.0)  # a Gaussian kernel is positive semi-definite; round-off below 0
            eig[eps] = (s, u, u.T @ rr)
        s, u, z = eig[eps]
        shrink = lam / (s + lam)  # I - H in the eigenbasis
        one_minus_h = (u * u) @ shrink  # diag(I - H) >= lam / (s_max + lam) > 0
        loo = (u @ (shrink[:, None] * z)) / one_minus_h[:, None]
        sse[g + 1] = (w * (loo.reshape(n, p, c) ** 2).sum(-1)).sum(0)
        solvers.append((u / (s + lam)) @ u.T)
    return sse, solvers


@dataclass(frozen=True, eq=False)
class ResidualModel:
    """A physical model plus a per-pixel kernel residual (see the module docstring).

    physical : FittedModel
        The CBM part; with ``response="stored"`` it models the stored values taken as linear.
    centers : (N, 3) float32
        The fit lights.
    alpha : (H, W, N, C) float32
        Kernel weights (0 where the choice is no residual).
    choice : (H, W) uint8
        0 = no residual, g >= 1: ``grid[g - 1]``.
    grid : list of (eps, lam)
    response, space : str
    """

    kind: str
    physical: FittedModel
    centers: np.ndarray
    alpha: np.ndarray
    choice: np.ndarray
    grid: list[tuple[float, float]]
    response: str = "decoded"
    space: str = "linear"
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def physical_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W, C) the physical part's values in the residual's space."""
        v = self.physical.render(light_dirs)
        return encode(v) if (self.space == "encoded" and self.response == "decoded") else v

    def residual(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W, C) the residual component in its space."""
        l = check_light_dirs(light_dirs)
        h, w, n, c = self.alpha.shape
        out = np.zeros((len(l), h, w, c), np.float32)
        centers = np.asarray(self.centers, np.float64)
        alpha = np.asarray(self.alpha)
        choice = np.asarray(self.choice)
        for eps in sorted({e for e, _ in self.grid}):
            codes = [g + 1 for g, (e, _) in enumerate(self.grid) if e == eps]
            sel = np.isin(choice, codes)
            if not sel.any():
                continue
            k = _kernel(l, centers, eps).astype(np.float32)  # (M, N)
            out[:, sel] = np.einsum("mn,pnc->mpc", k, alpha[sel], optimize=True)
        return out

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        v = self.physical_values(l) + self.residual(l)
        lin = decode(v) if self.space == "encoded" else np.maximum(v, np.float32(0.0))
        return apply_intensities(lin, intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        a = {PREFIX + k: v for k, v in self.physical.arrays().items()}
        a.update({"res.alpha": self.alpha, "res.choice": self.choice, "res.centers": self.centers})
        return a

    def meta(self) -> dict[str, Any]:
        pm = self.physical.meta()
        n, c = self.alpha.shape[2:]
        inner_params = {k: v for k, v in pm.items() if k != "diagnostics"}
        return {
            "kind": self.kind,
            "params": {**self.params, "response": self.response, "space": self.space,
                       "grid": [list(x) for x in self.grid], "physical": inner_params},
            "diagnostics": {**self.diagnostics, "physical": pm.get("diagnostics", {})},
            "components": list(pm.get("components", [])) + ["residual"],
            "n_coefficients": int(pm.get("n_coefficients", 0)) + n * c + 1,
            "coefficient_breakdown": {**pm.get("coefficient_breakdown", {}), "residual": n * c + 1},
            "shared_arrays": [PREFIX + k for k in pm.get("shared_arrays", [])] + ["res.centers"],
        }


def _physical_kind(inp: FitInput, physical: str | None) -> str:
    return physical if physical is not None else ("cbm" if inp.global_ is not None else "cbm-rti")


def _physical_input(inp: FitInput, response: str) -> FitInput:
    if response not in RESPONSES[:2]:
        raise InputError(f"response: expected one of {', '.join(RESPONSES)}, got {response!r}")
    if response == "stored" and inp.encoding == "srgb":
        from cbm.models.validated import stored_as_linear

        return stored_as_linear(inp)
    return inp


def _choose(sse: np.ndarray, hw: tuple[int, int], radius: int) -> np.ndarray:
    """Per pixel, the row of ``sse`` (1 + G, H W) least after a box filter over the neighbourhood."""
    h, w = hw
    if radius > 0:
        size = 2 * radius + 1
        sse = np.stack([ndimage.uniform_filter(s.reshape(h, w), size=size, mode="nearest").ravel() for s in sse])
    return np.argmin(sse, axis=0).astype(np.uint8)


def fit_residual_cbm(inp: FitInput, *, kind: str = "cbm-res", physical: str | None = None,
                     response: str = "auto", space: str | None = None,
                     eps_factors: tuple[float, ...] = EPS_FACTORS, lambdas: tuple[float, ...] = LAMBDAS,
                     choice_radius: int = CHOICE_RADIUS, response_loo_rmse: dict[str, float] | None = None,
                     **physical_opts: Any) -> ResidualModel:
    """Fit a CBM variant, then a kernel residual chosen per pixel by exact leave-one-out.

    Parameters
    ----------
    inp : FitInput
        Plain or separated input (a band of rows of a tiled fit, or the whole image).
    kind : str
        The registered name the model is stored as.
    physical : str, optional
        The physical part's registered kind (default ``cbm`` for separated input, ``cbm-rti`` for plain).
    response : "auto" | "decoded" | "stored"
        What the physical part models on an sRGB input: linear radiance, or the stored values taken as
        linear; ``"auto"``: the one that predicts left-out lights better (:func:`resolve_response`).
        Ignored (the same thing) for linear inputs.
    space : "encoded" | "linear" | None
        The residual's space (default: encoded for sRGB inputs, :func:`cbm.fitspace.resolve_space`).
    eps_factors, lambdas : tuple of float
        The grid (:func:`residual_grid`).
    choice_radius : int
        Half-size of the box the LOO errors are pooled over before each pixel's choice.
    response_loo_rmse : dict, optional
        What an ``"auto"`` response was chosen on before tiling (recorded in the params).
    **physical_opts
        Passed to the physical part's fit (``prepared`` from this kind's prepare, for instance).
    """
    pk = _physical_kind(inp, physical)
    grid: dict[str, Any] = {"space": space, "eps_factors": eps_factors, "lambdas": lambdas,
                            "choice_radius": choice_radius}
    params: dict[str, Any] = {"physical_kind": pk}
    resp, loo = resolve_response(inp, response, pk, **grid)
    loo = loo or dict(response_loo_rmse or {})
    if loo:
        params["response_loo_rmse"] = loo
    phys = registry.get(pk).fit(_physical_input(inp, resp), **physical_opts)
    return add_residual(inp, phys, kind=kind, response=resp, params=params, **grid)


def resolve_response(inp: FitInput, response: str, physical: str, *,
                     sample_pixels: int = RESPONSE_SAMPLE_PIXELS, **grid: Any) -> tuple[str, dict[str, float]]:
    """The response the physical part models: ``"decoded"`` for linear inputs (the two are the same); for
    sRGB inputs ``response`` itself, or with ``"auto"`` the one whose physics + residual has the lower
    leave-one-out RMSE (in the residual's space) on a strided sample of about ``sample_pixels`` pixels, as
    ``cbm.models.validated`` chooses its CBM candidate's response from held-out errors.

    Returns the response and, for ``"auto"``, each one's LOO RMSE on the sample (else ``{}``)."""
    if response not in RESPONSES:
        raise InputError(f"response: expected one of {', '.join(RESPONSES)}, got {response!r}")
    if inp.encoding != "srgb":
        return "decoded", {}
    if response != "auto":
        return response, {}
    h, w, _ = inp.shape
    sample = inp.strided(max(1, int(np.ceil(np.sqrt(h * w / sample_pixels)))))
    spec = registry.get(physical)
    loo: dict[str, float] = {}
    for resp in RESPONSES[:2]:
        m = add_residual(sample, spec.fit(_physical_input(sample, resp)), response=resp, **grid)
        loo[resp] = float(m.diagnostics["loo_rmse"])
    return min(loo, key=lambda k: loo[k]), loo


def add_residual(inp: FitInput, phys: FittedModel, *, kind: str = "cbm-res", response: str = "decoded",
                 space: str | None = None, eps_factors: tuple[float, ...] = EPS_FACTORS,
                 lambdas: tuple[float, ...] = LAMBDAS, choice_radius: int = CHOICE_RADIUS,
                 params: dict[str, Any] | None = None) -> ResidualModel:
    """The residual component of :func:`fit_residual_cbm` on top of an already fitted physical model ``phys``
    (fitted to ``inp``, or with ``response="stored"`` to its stored values taken as linear)."""
    sp = resolve_space(space, inp.encoding)
    resp = response
    l = np.asarray(inp.light_dirs, np.float64)
    n, (h, w, c) = inp.n_lights, inp.shape
    fin, target = fitted_values(inp, sp, resolve_saturated(None, sp))
    pv = phys.render(l)
    pred = encode(pv) if (sp == "encoded" and resp == "decoded") else pv
    r = np.asarray(target, np.float64) - pred
    valid = fin.valid_or_none()
    ok = np.isfinite(r).all(-1)
    if valid is not None:
        ok &= valid
    r = np.where(ok[..., None], r, 0.0).reshape(n, h * w, c)
    grid = residual_grid(l, tuple(eps_factors), tuple(lambdas))
    sse, solvers = loo_kernel_ridge(l, r, grid, ok.reshape(n, h * w))
    choice = _choose(sse, (h, w), int(choice_radius))
    alpha = np.zeros((h * w, n, c), np.float32)
    for g, m in enumerate(solvers):
        sel = np.flatnonzero(choice == g + 1)
        if sel.size:
            alpha[sel] = np.einsum("ij,jpc->pic", m, r[:, sel], optimize=True).astype(np.float32)
    r0, r1 = inp.core if inp.core is not None else (0, h)
    core = choice.reshape(h, w)[r0:r1]
    share = {"none": int((core == 0).sum())}
    share.update({f"eps{e:.3g}_lam{lm:g}": int((core == g + 1).sum()) for g, (e, lm) in enumerate(grid)})
    core_sse = sse.reshape(len(sse), h, w)[:, r0:r1].reshape(len(sse), -1)
    cnt = max(1, int(ok.reshape(n, h, w)[:, r0:r1].sum()) * c)
    picked = np.take_along_axis(core_sse, core.reshape(1, -1).astype(np.intp), 0)
    diag = {"residual_pixels": share,
            "loo_rmse_physical": float(np.sqrt(core_sse[0].sum() / cnt)),
            "loo_rmse": float(np.sqrt(picked.sum() / cnt))}
    params = {**(params or {}), "choice_radius": int(choice_radius)}
    return ResidualModel(kind, phys, l.astype(np.float32), alpha.reshape(h, w, n, c), choice.reshape(h, w),
                         grid, resp, sp, params, diag)


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> ResidualModel:
    p = dict(meta.get("params", {}))
    pm = dict(p.pop("physical"))
    diag = dict(meta.get("diagnostics", {}))
    pm["diagnostics"] = diag.pop("physical", {})
    sub = {k[len(PREFIX):]: v for k, v in arrays.items() if k.startswith(PREFIX)}
    phys = registry.load(pm, sub)
    grid = [(float(e), float(lm)) for e, lm in p.pop("grid")]
    response = str(p.pop("response"))
    space = str(p.pop("space"))
    return ResidualModel(str(meta["kind"]), phys, np.asarray(arrays["res.centers"]), np.asarray(arrays["res.alpha"]),
                         np.asarray(arrays["res.choice"]), grid, response, space, p, diag)


def _split(opts: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    own = {k: v for k, v in opts.items() if k in OWN_OPTIONS}
    return own, {k: v for k, v in opts.items() if k not in OWN_OPTIONS}


def _register(name: str, physical: str, description: str) -> None:
    def fit_fn(inp: FitInput, **opts: Any) -> FittedModel:
        own, rest = _split(opts)
        own.setdefault("physical", physical)
        return fit_residual_cbm(inp, kind=name, **own, **rest)

    def prepare(inp: FitInput, *, tile_pixels: int, progress: Callable[[int, int], None] | None = None,
                **opts: Any) -> dict[str, Any]:
        own, rest = _split(opts)
        pk = str(own.get("physical", physical))
        grid = {k: own[k] for k in ("space", "eps_factors", "lambdas", "choice_radius") if k in own}
        # one response for the whole image, chosen before tiling (every tile must model the same values)
        own["response"], loo = resolve_response(inp, str(own.get("response", "auto")), pk, **grid)
        if loo:
            own["response_loo_rmse"] = loo
        spec = registry.get(pk)
        if spec.prepare is None:
            return {**own, **rest}
        got = spec.prepare(_physical_input(inp, own["response"]), tile_pixels=tile_pixels, progress=progress,
                           **rest)
        return {**own, **got}

    def halo(opts: dict[str, Any]) -> int:
        own, rest = _split(opts)
        return max(registry.get(str(own.get("physical", physical))).halo_for(rest),
                   int(own.get("choice_radius", CHOICE_RADIUS)))

    fit_fn.__name__ = f"fit_{name.replace('-', '_')}"
    fit_fn.__module__ = __name__
    register(name, fit_fn, _load, description=description, input="components", halo=halo, prepare=prepare)


_register("cbm-res", "cbm", "CBM (ours) + a residual kernel component, width/smoothing or none per pixel by "
          "leave-one-out")
_register("cbm-rti-res", "cbm-rti", "cbm-rti (plain RTI images) + a residual kernel component, chosen per pixel "
          "by leave-one-out")
