"""``validated``: the default fit. Every candidate model is scored on lights it did not see, and each region of
the image gets the one that predicted them best (docs/decisions/validated-fit.md).

1. **Candidates**: the CBM variant that fits the input (``cbm`` on components, ``cbm-rti-res`` on plain
   images) and the classic models ``ptm``, ``hsh3``, ``rbf``, fitted through the registry with the options
   of :func:`candidate_options` (the one place they are read from) and, on sRGB inputs, the response the
   CBM variant chooses for the whole image, once (:func:`fit_options`).
2. **Folds spread over the dome** (:func:`dome_folds`): lights in bands of ``folds`` by elevation, each band
   dealt one light per fold, the azimuths of a band matched to the folds so that each fold's lights stay far
   apart: no fold is all grazing or all from one side.
3. **Cheap held-out error**: the K fold fits of every candidate run on a sample of the image at full
   resolution (a CBM's shadows and highlights are pixel-scale: a strided sample makes it a coarser, harder
   surface): a 16th of its ``block`` x ``block`` squares (2 x 2 tiles), spread by farthest-point
   sampling and laid side by side in a mosaic, with (K-1)/K of the lights, in parallel. Each scores its
   held-out lights in the encoding the error is seen in (sRGB values for sRGB inputs, linear values for
   linear ones), and the lights of the next fold, which it was fitted to. With K = 4 they cost about
   4 x 3/4 x 1/16 of a CBM fit, plus the fixed costs of a fit.
4. **At a new light's distance** (:func:`distance_factor`): a held-out light is one light spacing from the
   fitted ones, a new light on the dome much nearer, and an interpolator's error grows with the distance.
   Each candidate's score is its squared error interpolated in the squared distance between its fold fits'
   error at their own lights (0) and their held-out error, at the mean of the target's new lights
   (``target="dome"``, the default; ``"captured"`` scores the held-out error itself).
5. **Per region**: scores summed over ``tile`` x ``tile`` pixel tiles; each sampled tile takes the
   candidate with the least (ties: the earlier candidate, CBM first), so the selection's score is never
   above any single candidate's; a tile outside the sample takes the candidate with the least score
   estimated from the sampled tiles around it (a normalized Gaussian average, as wide as their spacing). A
   CBM variant that wins under ``MIN_WHOLE_SHARE`` of the tiles gives them to their next best (its refit on
   the whole image would cost a CBM fit for a sliver; ``diagnostics["not_refitted"]``).
6. **Refit and blend**: the chosen candidates are refitted on all lights and pixels; a render is the sum of
   their renders weighted by the choice map box-filtered over ``blend`` pixels (a partition of unity), so a
   tile border never shows a seam and a tile's interior renders exactly as its chosen model.

The model file stores the parts (prefixed ``NAME.``), ``choice`` (tiles_y, tiles_x) uint8 (index into
``params.candidates``), ``cv_rmse`` (tiles_y, tiles_x, J) float32: each candidate's held-out RMSE per
tile in the scoring encoding (0..1), ``fit_rmse`` (tiles_y, tiles_x, J) float32: the fold fits' RMSE at
their own lights, and ``cv_sampled`` (tiles_y, tiles_x) uint8: 1 where the fold fits saw the tile (elsewhere
the errors are estimated from the sampled tiles around it); ``params.target`` and
``params.distance_factor`` give the score the choice minimizes (:meth:`ValidatedModel.score_rmse`). See
docs/decisions/model-file.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from cbm import models as registry
from cbm.data import FitInput
from cbm.errors import InputError
from cbm.models import FittedModel, apply_intensities, check_light_dirs, register

__all__ = ["ValidatedModel", "StoredAsLinear", "fit_validated", "dome_folds", "blend_weight", "part_box",
           "candidate_options", "default_candidates", "summary_line", "region_errors", "target_words", "AS_LINEAR",
           "TARGETS", "distance_factor", "query_directions", "fit_options", "PLAIN_CBM"]

CLASSIC = ("ptm", "hsh3", "rbf")
# the CBM variant of plain (not separated) images, the first one registered (docs/decisions/validated-fit.md)
PLAIN_CBM = ("cbm-rti-res", "cbm-rti")
FOLDS = 4
TILE = 16
SAMPLE_FRACTION = 1 / 16  # of the image's blocks the fold fits see (at full resolution)
MIN_SAMPLE_PIXELS = 2048  # ... but at least this many pixels (small images)
FOLD_TILE_PIXELS = 8192  # tile size of the fold fits
MIN_LIGHTS_PER_FOLD = 3
MIN_WHOLE_SHARE = 0.05  # a CBM variant (refitted on the whole image) must win this share of the tiles
AS_LINEAR = "@linear"  # candidate suffix: fitted to an sRGB input's stored values taken as linear
# the distance of the new lights each candidate is scored at: "dome" = a light anywhere on the fitted range
# of elevations (a user relighting interactively); "captured" = one light spacing, like a light held out of
# the captured set (the K-fold's own distance)
TARGETS = ("dome", "captured")
TARGET = "dome"
QUERY_DIRECTIONS = 4096  # the dome target's sample of new-light directions

# fit options of each candidate, read from this one place (the classic models' encoded-space fit for 8-bit
# sRGB inputs goes here once it is registered)
CANDIDATE_OPTIONS: dict[str, dict[str, Any]] = {}


def candidate_options(kind: str, inp: FitInput) -> dict[str, Any]:
    """Fit options the selector passes to candidate ``kind`` for ``inp`` (the same for the folds and the refit)."""
    return dict(CANDIDATE_OPTIONS.get(kind, {}))


def default_candidates(inp: FitInput) -> list[str]:
    """The CBM variant that fits ``inp`` first, then the classic models that are registered.

    The CBM variant is ``cbm`` on separated input and ``cbm-rti-res`` (physics + a kernel residual, chosen
    per pixel against rbf's own interpolant) on plain images, ``cbm-rti`` where that is not registered. On an
    sRGB-tagged (8-bit) input these choose the response (sRGB-decoded values, or the stored values taken as
    linear, as RealRTI's "calibrated" JPEGs hold: docs/decisions/real-captures.md) for the whole image
    themselves, once per fit (:func:`fit_options`). A variant that does not (``cbm-rti``) is offered twice:
    on the decoded values, and (``"<kind>@linear"``, :class:`StoredAsLinear`) on the stored values taken as
    linear; the held-out error decides between them for the whole image (the response is the capture's, not
    a region's)."""
    from cbm.models.cbm_residual import KINDS

    known = registry.names()
    plain = [k for k in PLAIN_CBM if k in known]
    cbm = plain[0] if inp.global_ is None and plain else "cbm"
    both = inp.encoding == "srgb" and inp.global_ is None and cbm in known and cbm not in KINDS
    return [k for k in (cbm, *((cbm + AS_LINEAR,) if both else ()), *CLASSIC) if k in known or k.endswith(AS_LINEAR)]


def fit_options(candidates: list[str], inp: FitInput, params: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each candidate's fit options for ``inp`` (:func:`candidate_options`), the same for its fold fits and
    its refit. A CBM variant that chooses its own response on sRGB input (``cbm``, ``cbm-rti-res``:
    :func:`cbm.models.cbm_residual.kind_response`) gets it chosen here, once, on the whole image, as it
    would choose it fitted alone (a fold fit on a sample of the image and (K-1)/K of the lights could choose
    otherwise, and then score a model the refit is not); recorded in ``params["response"]``
    (``"stored-as-linear"`` or ``"srgb-decoded"``) and ``params["response_loo_rmse"]``."""
    from cbm.models.cbm_residual import KINDS, kind_response

    out: dict[str, dict[str, Any]] = {}
    for c in candidates:
        opts = candidate_options(base_kind(c), inp)
        if c in KINDS and inp.encoding == "srgb" and "response" not in opts:
            resp, loo = kind_response(c, inp, **opts)
            opts.update(response=resp, response_loo_rmse=loo)
            params["response"] = "stored-as-linear" if resp == "stored" else "srgb-decoded"
            if loo:
                params["response_loo_rmse"] = {k: round(v, 6) for k, v in loo.items()}
        out[c] = opts
    return out


def base_kind(candidate: str) -> str:
    """The registered kind of a candidate name (``"cbm-rti@linear"`` -> ``"cbm-rti"``)."""
    return candidate[:-len(AS_LINEAR)] if candidate.endswith(AS_LINEAR) else candidate


class StoredAsLinear:
    """A model fitted to the *stored* values of an sRGB-tagged input taken as linear radiance.

    ``inner`` models the stored values (0..1, as the files hold them). The files say sRGB, so what they
    store is read as sRGB-encoded: ``render`` returns ``cbm.fitspace.decode(inner.render(l))``, linear
    values as the registry's contract asks, and ``Model.render(encoded=True)`` then gives the inner model's
    value clipped to 0..1: what the capture's files would hold at that light. ``render``, ``eval`` and
    ``export`` (through renders) honour it; the model file records it as the part name's ``@linear``.

    Parameters
    ----------
    inner : FittedModel
        Fitted to :func:`stored_as_linear` of the input.
    """

    def __init__(self, inner: FittedModel):
        self.inner = inner

    @property
    def kind(self) -> str:
        return self.inner.kind

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        from cbm.fitspace import decode

        return apply_intensities(decode(self.inner.render(light_dirs)), intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        return self.inner.arrays()

    def meta(self) -> dict[str, Any]:
        m = self.inner.meta()
        return {**m, "params": {**m.get("params", {}), "values": "stored-as-linear"}}


def stored_as_linear(inp: FitInput) -> FitInput:
    """An sRGB input's stored values (re-encoded from its linear arrays) taken as linear ones."""
    from cbm.fitspace import encode

    return replace(inp, direct=encode(inp.direct), encoding="linear")


def _fit_candidate(inp: FitInput, candidate: str, **opts: Any) -> FittedModel:
    """Fit one candidate through the registry (a ``@linear`` one on the stored values, wrapped)."""
    from cbm.fit import fit

    if candidate.endswith(AS_LINEAR):
        return StoredAsLinear(fit(stored_as_linear(inp), base_kind(candidate), **opts))
    return fit(inp, candidate, **opts)


def dome_folds(light_dirs: np.ndarray, folds: int) -> np.ndarray:
    """Fold index (0..folds-1) per light, every fold a spread-out subset of the dome.

    Lights are taken by elevation, highest first, in bands of ``folds``; each band gives one light to every
    fold, the assignment within a band chosen (of the ``folds!`` ones, or greedily past 6 folds) to maximize
    the smallest angle between a light and the lights its fold already holds.
    """
    l = np.asarray(light_dirs, np.float64)
    n = len(l)
    k = max(1, int(folds))
    order = np.argsort(-l[:, 2], kind="stable")
    fold = np.full(n, -1, np.int64)
    members: list[list[int]] = [[] for _ in range(k)]

    def gap(i: int, f: int) -> float:  # smallest angle (as 1 - cos) from light i to fold f's lights
        if not members[f]:
            return 2.0
        return float(np.min(1.0 - l[members[f]] @ l[i]))

    for b0 in range(0, n, k):
        band = [int(i) for i in order[b0:b0 + k]]
        g = np.array([[gap(i, f) for f in range(k)] for i in band])
        best: list[int] = []
        if k <= 6:
            best = list(max(itertools.permutations(range(k), len(band)),
                            key=lambda p: (min(g[a, f] for a, f in enumerate(p)),
                                           sum(g[a, f] for a, f in enumerate(p)))))
        else:
            free = list(range(k))
            for a in range(len(band)):
                f = free[int(np.argmax(g[a, free]))]
                best.append(f)
                free.remove(f)
        for a, f in enumerate(best):
            fold[band[a]] = f
            members[f].append(band[a])
    return fold


def query_directions(light_dirs: np.ndarray, count: int = QUERY_DIRECTIONS) -> np.ndarray:
    """(count, 3) directions spread uniformly in solid angle (a Fibonacci spiral) over the band of elevations
    the lights span, at every azimuth: where a user may put a new light on the dome."""
    z = np.clip(np.asarray(light_dirs, np.float64)[:, 2], -1.0, 1.0)
    z0, z1 = float(z.min()), float(z.max())
    i = np.arange(count) + 0.5
    zz = z0 + (z1 - z0) * i / count
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(np.maximum(0.0, 1.0 - zz * zz))
    return np.stack([r * np.cos(phi), r * np.sin(phi), zz], axis=1)


def _nearest_angle(q: np.ndarray, l: np.ndarray) -> np.ndarray:
    """Angle (radians) from each direction of ``q`` to the nearest of ``l``."""
    return np.arccos(np.clip((q @ l.T).max(axis=1), -1.0, 1.0))


def distance_factor(light_dirs: np.ndarray, fold: np.ndarray, target: str = TARGET) -> float:
    """Where between the fold fits' error at their own lights (0) and their held-out error (1) the error at
    a new light of ``target`` lies.

    A model's squared error at a light grows from its residual at a fitted light (distance 0) with the
    square of the distance to the nearest fitted light (an interpolant's error vanishes to the residual at
    the nodes and is smooth: first order in the distance); a light held out of fold ``f`` lies at ``d_i``
    from the nearest light of the other folds, so the held-out error measures the growth at ``d_i``. The
    factor is ``mean(d_q ** 2) / mean(d_i ** 2)`` over the new lights ``q`` of the target, clipped to 0..1
    (past one held-out distance the growth is not extrapolated): ``"dome"``, every direction of
    :func:`query_directions` against all lights; ``"captured"``, 1 (a held-out captured light is one light
    spacing away, as in the folds).

    Parameters
    ----------
    light_dirs : (N, 3) array
    fold : (N,) int array
        Fold of each light (:func:`dome_folds`).
    target : {"dome", "captured"}

    Returns
    -------
    float in [0, 1].
    """
    if target not in TARGETS:
        raise InputError(f"validated: target must be one of {', '.join(TARGETS)}, got {target!r}")
    if target == "captured":
        return 1.0
    l = np.asarray(light_dirs, np.float64)
    l = l / np.linalg.norm(l, axis=1, keepdims=True)
    f = np.asarray(fold)
    held = np.array([_nearest_angle(l[i:i + 1], l[f != f[i]])[0] for i in range(len(l))])
    cv = float(np.mean(held ** 2))
    if cv <= 0.0:
        return 1.0
    return float(np.clip(np.mean(_nearest_angle(query_directions(l), l) ** 2) / cv, 0.0, 1.0))


def _box(a: np.ndarray, width: int, axis: int) -> np.ndarray:
    """Mean over a centred window of ``width`` (odd) along ``axis``, edges replicated."""
    r = width // 2
    if r <= 0:
        return a
    pad = [(0, 0)] * a.ndim
    pad[axis] = (r + 1, r)
    c = np.cumsum(np.pad(a, pad, mode="edge"), axis=axis, dtype=np.float64)
    n = a.shape[axis]
    hi = np.take(c, np.arange(width, width + n), axis=axis)
    lo = np.take(c, np.arange(0, n), axis=axis)
    return (hi - lo) / width


def pixel_choice(choice: np.ndarray, tile: int, hw: tuple[int, int]) -> np.ndarray:
    """(tiles_y, tiles_x) choice -> (H, W) the candidate index at every pixel."""
    h, w = hw
    return np.asarray(choice)[np.arange(h) // tile][:, np.arange(w) // tile]


def blend_weight(choice: np.ndarray, tile: int, hw: tuple[int, int], j: int, blend: int) -> np.ndarray:
    """(H, W) float32 weight of candidate ``j``: where the pixel choice is ``j``, box-filtered over ``blend``
    pixels (odd). The weights of all candidates sum to 1 at every pixel, and are exactly 1 or 0 where the
    choice does not change within ``blend // 2`` pixels."""
    w = (pixel_choice(choice, tile, hw) == j).astype(np.float64)
    return _box(_box(w, blend, 0), blend, 1).astype(np.float32)


def part_box(choice: np.ndarray, tile: int, hw: tuple[int, int], j: int, blend: int) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): the pixels where candidate ``j`` has a nonzero blend weight (its tiles grown by
    ``blend // 2``), clipped to the image."""
    ty, tx = np.nonzero(np.asarray(choice) == j)
    if not len(ty):
        return 0, 0, 0, 0
    h, w = hw
    r = blend // 2
    return (max(0, int(ty.min()) * tile - r), min(h, (int(ty.max()) + 1) * tile + r),
            max(0, int(tx.min()) * tile - r), min(w, (int(tx.max()) + 1) * tile + r))


class ValidatedModel:
    """Per-region models chosen by held-out error, rendered as their blend (see the module docstring).

    Parameters
    ----------
    parts : dict name -> FittedModel
        The chosen candidates, refitted on all lights (only those that won some tile), each over its box
        ``params["boxes"][name]`` = (r0, r1, c0, c1) of the image (the whole image for CBM variants; the
        pixels where it has weight for per-pixel models).
    candidates : list of str
        Every candidate scored; ``choice`` indexes it.
    choice : (tiles_y, tiles_x) uint8
    cv_rmse : (tiles_y, tiles_x, J) float32
        Held-out RMSE of each candidate per tile, in the scoring encoding.
    shape : (H, W, C)
    params, diagnostics : dict
    sampled : (tiles_y, tiles_x) bool, optional
        Tiles the fold fits saw; the others' errors are estimated from the sampled tiles around them (all
        True when omitted).
    fit_rmse : (tiles_y, tiles_x, J) float32, optional
        RMSE of each candidate's fold fits at the lights they were fitted to, per tile (``cv_rmse`` when
        omitted: a model file from before it was stored, scored at the held-out distance alone).
    """

    kind = "validated"

    def __init__(self, parts: dict[str, FittedModel], candidates: list[str], choice: np.ndarray,
                 cv_rmse: np.ndarray, shape: tuple[int, int, int], params: dict[str, Any],
                 diagnostics: dict[str, Any], sampled: np.ndarray | None = None,
                 fit_rmse: np.ndarray | None = None):
        self.parts = dict(parts)
        self.candidates = list(candidates)
        self.choice = np.asarray(choice, np.uint8)
        self.cv_rmse = np.asarray(cv_rmse, np.float32)
        self.sampled = np.ones(self.choice.shape, bool) if sampled is None else np.asarray(sampled, bool)
        self.fit_rmse = self.cv_rmse if fit_rmse is None else np.asarray(fit_rmse, np.float32)
        self.shape = tuple(int(x) for x in shape)
        self.params = dict(params)
        self.diagnostics = dict(diagnostics)
        missing = {self.candidates[int(j)] for j in np.unique(self.choice)} - set(self.parts)
        if missing:
            raise InputError(f"validated model: the choice map names {sorted(missing)} but no such part is stored")
        self._weights: dict[str, np.ndarray] = {}

    @property
    def tile(self) -> int:
        return int(self.params["tile"])

    def box(self, name: str) -> tuple[int, int, int, int]:
        """(r0, r1, c0, c1) of the image that part ``name`` covers."""
        b = self.params.get("boxes", {}).get(name)
        h, w, _ = self.shape
        return (0, h, 0, w) if b is None else (int(b[0]), int(b[1]), int(b[2]), int(b[3]))

    def weight(self, name: str) -> np.ndarray:
        """(H, W) blend weight of candidate ``name`` (zero where it was not chosen)."""
        if name not in self._weights:
            h, w, _ = self.shape
            self._weights[name] = blend_weight(self.choice, self.tile, (h, w), self.candidates.index(name),
                                               int(self.params["blend"]))
        return self._weights[name]

    def pixel_choice(self) -> np.ndarray:
        """(H, W) index into ``candidates`` of the model each pixel's tile chose."""
        h, w, _ = self.shape
        return pixel_choice(self.choice, self.tile, (h, w))

    def score_rmse(self) -> np.ndarray:
        """(tiles_y, tiles_x, J) each candidate's estimated RMSE at a new light of ``params["target"]``: the
        choice map takes the least (:func:`distance_factor`)."""
        g = float(self.params.get("distance_factor", 1.0))
        f2, h2 = self.fit_rmse.astype(np.float64) ** 2, self.cv_rmse.astype(np.float64) ** 2
        return np.sqrt(np.maximum(f2 + g * (h2 - f2), 0.0)).astype(np.float32)

    def won(self) -> dict[str, float]:
        """Fraction of the image's pixels each chosen candidate won, largest first."""
        idx = self.pixel_choice()
        frac = {self.candidates[int(j)]: float((idx == j).mean()) for j in np.unique(idx)}
        return dict(sorted(frac.items(), key=lambda kv: -kv[1]))

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        h, w, c = self.shape
        out = np.zeros((len(l), h, w, c), np.float32)
        for name, m in self.parts.items():
            r0, r1, c0, c1 = self.box(name)
            wj = self.weight(name)[r0:r1, c0:c1]
            out[:, r0:r1, c0:c1] += m.render(l) * wj[None, :, :, None]
        return apply_intensities(out, intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        a: dict[str, np.ndarray] = {"choice": self.choice, "cv_rmse": self.cv_rmse, "fit_rmse": self.fit_rmse,
                                    "cv_sampled": self.sampled.astype(np.uint8)}
        a.update({f"{name}.{k}": v for name, m in self.parts.items() for k, v in m.arrays().items()})
        return a

    def meta(self) -> dict[str, Any]:
        pm = {name: m.meta() for name, m in self.parts.items()}
        comps: list[str] = []
        for m in pm.values():
            comps += [c for c in m.get("components", []) if c not in comps]
        params = {**self.params, "candidates": self.candidates, "parts": pm, "shape": list(self.shape)}
        diag = {**self.diagnostics, "won": {k: round(v, 6) for k, v in self.won().items()},
                "parts": {name: m.get("diagnostics", {}) for name, m in pm.items()}}
        return {
            "kind": self.kind,
            "params": params,
            "diagnostics": diag,
            "components": comps,
            "n_coefficients": int(sum(int(m.get("n_coefficients", 0)) for m in pm.values())),
            "shared_arrays": ["choice", "cv_rmse", "fit_rmse", "cv_sampled"] + [f"{name}.{k}" for name, m in pm.items()
                                                     for k in m.get("shared_arrays", [])],
            "optional_arrays": {f"{name}.{k}": v for name, m in pm.items()
                                for k, v in m.get("optional_arrays", {}).items()},
        }


def region_errors(fitted: ValidatedModel) -> dict[str, tuple[float, float, float]]:
    """Per chosen candidate, over the regions it won: (share of the pixels, RMSE of the score the choice
    minimized (:meth:`ValidatedModel.score_rmse`), K-fold held-out RMSE), both in the scoring encoding (0..1);
    ``"validated"``: the same over the whole image (each region its chosen candidate's). Regions are weighted
    by their pixels; regions the fold fits did not see count with their estimated errors."""
    h, w, _ = fitted.shape
    t = fitted.tile
    ty, tx = fitted.choice.shape
    area = (np.minimum(np.arange(1, ty + 1) * t, h) - np.arange(ty) * t)[:, None] * \
        (np.minimum(np.arange(1, tx + 1) * t, w) - np.arange(tx) * t)[None, :]
    idx = fitted.choice[..., None].astype(np.int64)
    chosen = [np.take_along_axis(a.astype(np.float64), idx, axis=2)[..., 0] ** 2
              for a in (fitted.score_rmse(), fitted.cv_rmse)]

    def rms(a: np.ndarray, where: np.ndarray) -> float:
        return float(np.sqrt((a * area)[where].sum() / max(float(area[where].sum()), 1.0)))

    out: dict[str, tuple[float, float, float]] = {}
    for name in fitted.won():
        on = fitted.choice == fitted.candidates.index(name)
        out[name] = (float(area[on].sum()) / (h * w), rms(chosen[0], on), rms(chosen[1], on))
    every = np.ones(fitted.choice.shape, bool)
    out["validated"] = (1.0, rms(chosen[0], every), rms(chosen[1], every))
    return out


def target_words(params: dict[str, Any]) -> str:
    """What the choice's score estimates, in words (``params["target"]``)."""
    return {"dome": "at a new light on the dome", "captured": "at a held-out captured light"}.get(
        str(params.get("target", "captured")), str(params.get("target")))


def summary_line(model: Any) -> str:
    """One line: the error the choice minimized and the K-fold held-out error (8-bit RMSE in the scoring
    encoding; the whole image, then over each model's regions), how much of the image each model won, and how
    it was validated."""
    fitted = getattr(model, "fitted", model)
    if not isinstance(fitted, ValidatedModel):
        return f"{getattr(fitted, 'kind', '?')}: one model for the whole image"
    p = fitted.params
    if not p.get("cv", True):
        won = ", ".join(f"{k} {100 * v:.0f}%" for k, v in fitted.won().items())
        return f"validated: {won} of pixels (too few lights to hold any out: {p.get('lights')} lights)"
    errs = region_errors(fitted)
    whole = errs.pop("validated")
    captured = str(p.get("target", "captured")) == "captured"

    def pair(e: tuple[float, float, float]) -> str:
        return f"{255 * e[2]:.2f}" if captured else f"{255 * e[1]:.2f}, K-fold {255 * e[2]:.2f}"

    won = ", ".join(f"{k} {100 * v:.0f}%" for k, v in fitted.won().items())
    per = "; ".join(f"{k} {pair(e)}" for k, e in errs.items())
    resp = {"stored-as-linear": "; CBM on the stored values taken as linear",
            "srgb-decoded": "; CBM on sRGB-decoded values"}.get(str(p.get("response")), "")
    return (f"validated: RMSE x255 {target_words(p)} {pair(whole)} ({per}); {won} of pixels "
            f"({p['folds']}-fold CV over {p['lights']} lights{resp})")


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> ValidatedModel:
    p = dict(meta.get("params", {}))
    pm = p.pop("parts")
    candidates = [str(x) for x in p.pop("candidates")]
    shape = tuple(int(x) for x in p.pop("shape"))
    diag = dict(meta.get("diagnostics", {}))
    part_diag = diag.pop("parts", {})
    diag.pop("won", None)
    parts: dict[str, FittedModel] = {}
    for name, m in pm.items():
        sub = {k[len(name) + 1:]: v for k, v in arrays.items() if k.startswith(name + ".")}
        m = dict(m)
        if name in part_diag:
            m["diagnostics"] = part_diag[name]
        if name.endswith(AS_LINEAR):
            params_ = {k: v for k, v in dict(m.get("params", {})).items() if k != "values"}
            parts[name] = StoredAsLinear(registry.load({**m, "params": params_}, sub))
        else:
            parts[name] = registry.load(m, sub)
    if len(shape) != 3:
        raise InputError(f"validated model: params.shape must be [H, W, C], got {list(shape)}")
    sampled, fit_rmse = arrays.get("cv_sampled"), arrays.get("fit_rmse")
    return ValidatedModel(parts, candidates, np.asarray(arrays["choice"]), np.asarray(arrays["cv_rmse"]),
                          (shape[0], shape[1], shape[2]), p, diag, None if sampled is None else np.asarray(sampled) > 0,
                          None if fit_rmse is None else np.asarray(fit_rmse))


# ---- fitting --------------------------------------------------------------------------------------------
def _encode(x: np.ndarray, encoding: str) -> np.ndarray:
    from cbm.model import linear_to_srgb

    return linear_to_srgb(x) if encoding == "srgb" else np.asarray(x, np.float32)


def sample_blocks(h: int, w: int, block: int, fraction: float) -> list[tuple[int, int]]:
    """Top-left corners of the full ``block`` x ``block`` squares the fold fits see: about ``fraction`` of
    them (at least one), spread over the image by farthest-point sampling from the centre. An image smaller
    than a block is one block (its whole self)."""
    nby, nbx = h // block, w // block
    if nby == 0 or nbx == 0:
        return [(0, 0)]
    yy, xx = np.mgrid[0:nby, 0:nbx]
    pts = np.stack([yy.ravel(), xx.ravel()], axis=1).astype(np.float64)
    want = int(min(len(pts), max(1, round(fraction * len(pts)))))
    d = ((pts - pts.mean(axis=0)) ** 2).sum(axis=1)
    pick = [int(np.argmin(d))]
    d = ((pts - pts[pick[0]]) ** 2).sum(axis=1)
    while len(pick) < want:
        i = int(np.argmax(d))
        pick.append(i)
        d = np.minimum(d, ((pts - pts[i]) ** 2).sum(axis=1))
    return sorted((int(pts[i, 0]) * block, int(pts[i, 1]) * block) for i in pick)


def _mosaic(inp: FitInput, corners: list[tuple[int, int]], block: int) -> tuple[FitInput, int]:
    """The blocks side by side in a near-square mosaic (full resolution), the last row's empty slots
    filled by repeating the first blocks (scored once). Returns the mosaic and its number of columns."""
    h, w, _ = inp.shape
    if corners == [(0, 0)] and (h < block or w < block):
        return inp, 1
    cols = int(math.ceil(math.sqrt(len(corners))))
    rows = -(-len(corners) // cols)
    slots = [corners[i % len(corners)] for i in range(rows * cols)]

    def tile_up(a: np.ndarray | None) -> np.ndarray | None:
        if a is None:
            return None
        cut = [a[:, y:y + block, x:x + block] for y, x in slots]
        return np.concatenate([np.concatenate(cut[r * cols:(r + 1) * cols], axis=2) for r in range(rows)], axis=1)

    d = tile_up(np.asarray(inp.direct))
    assert d is not None
    return replace(inp, direct=d, global_=tile_up(inp.global_), valid=tile_up(inp.valid),
                   reasons=tile_up(inp.reasons), row0=0, core=None), cols


def _tile_index(corners: list[tuple[int, int]], cols: int, block: int, tile: int,
                shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For each mosaic pixel (rows, columns), the image tile it belongs to; -1 for repeated slots."""
    mh, mw = shape
    ty = np.full((mh, mw), -1, np.int64)
    tx = np.full((mh, mw), -1, np.int64)
    r = np.arange(min(block, mh))
    c = np.arange(min(block, mw))
    for i, (y, x) in enumerate(corners):
        sy, sx = (i // cols) * block, (i % cols) * block
        ty[sy:sy + len(r), sx:sx + len(c)] = ((y + r) // tile)[:, None]
        tx[sy:sy + len(r), sx:sx + len(c)] = ((x + c) // tile)[None, :]
    return ty, tx


def _per_tile(px: np.ndarray, index: tuple[np.ndarray, np.ndarray], tiles: tuple[int, int]) -> np.ndarray:
    """Sum of a per-mosaic-pixel value (hs, ws) per image tile, repeated slots left out."""
    ty, tx = index
    ok = ty >= 0
    out = np.zeros(tiles, np.float64)
    np.add.at(out, (ty[ok], tx[ok]), np.asarray(px, np.float64)[ok])
    return out


def _fold_errors(sample: FitInput, kind: str, fold: np.ndarray, k: int, encoding: str,
                 index: tuple[np.ndarray, np.ndarray], tiles: tuple[int, int], opts: dict[str, Any]) -> np.ndarray:
    """Squared error of ``kind`` fitted without fold ``k``, summed per tile: (2, tiles_y, tiles_x) float64,
    [0] at the held-out lights (fold ``k``), [1] at the lights of the next fold, which it was fitted to (over
    the folds every light is held out once and a fitted one once: two renders of each light, not K)."""
    folds = int(fold.max()) + 1
    train, test = np.flatnonzero(fold != k), np.flatnonzero(fold == k)
    fitted = np.flatnonzero(fold == (k + 1) % folds)
    # tiled, so that a CBM's image-wide scalars are chosen on a sparse sample as in a large image's fit (a
    # whole-image fit chooses them on every pixel: 2.9 s against 1.3 s on a 160 x 128 mosaic)
    m = _fit_candidate(sample.lights(train), kind, tile_pixels=FOLD_TILE_PIXELS, **opts)
    out = np.zeros((2, *tiles), np.float64)
    for row, lights in ((0, test), (1, fitted)):
        part = sample.lights(lights)
        err = ((_encode(m.render(part.light_dirs), encoding) - _encode(part.total(), encoding)) ** 2).sum(axis=-1)
        v = part.total_valid()
        if v is not None:
            err = err * v
        out[row] = _per_tile(err.sum(axis=0, dtype=np.float64), index, tiles)
    return out


def _fold_counts(sample: FitInput, index: tuple[np.ndarray, np.ndarray], tiles: tuple[int, int],
                 channels: int) -> np.ndarray:
    """Held-out values per tile (every light is held out once): (tiles_y, tiles_x)."""
    v = sample.total_valid()
    n, hs, ws, _ = sample.direct.shape
    px = np.full((hs, ws), float(n)) if v is None else v.sum(axis=0).astype(np.float64)
    return _per_tile(px * channels, index, tiles)


def _interpolate(sse: np.ndarray, cnt: np.ndarray, sampled: np.ndarray) -> np.ndarray:
    """Mean squared held-out error (J, tiles_y, tiles_x) at every tile from the sampled tiles': a normalized
    Gaussian average over tiles (width: the mean spacing of the sampled tiles), falling back to the
    image-wide mean far from any sample."""
    from scipy.ndimage import gaussian_filter

    sigma = max(1.0, float(np.sqrt(sampled.size / max(int(sampled.sum()), 1))))
    den = gaussian_filter(np.where(sampled, cnt, 0.0), sigma, mode="constant") + 1e-3 * cnt.sum() / sampled.size
    out = np.empty(sse.shape, np.float64)
    for j in range(len(sse)):
        num = gaussian_filter(np.where(sampled, sse[j], 0.0), sigma, mode="constant")
        out[j] = (num + 1e-3 * sse[j].sum() / sampled.size) / den
    return out


def fit_validated(inp: FitInput, *, candidates: list[str] | tuple[str, ...] | None = None, folds: int = FOLDS,
                  tile: int = TILE, blend: int | None = None, block: int | None = None,
                  sample_fraction: float | None = None, tile_pixels: int | None = None, target: str = TARGET,
                  progress: Callable[[int, int], None] | None = None) -> ValidatedModel:
    """Fit the validated default model (see the module docstring).

    Parameters
    ----------
    inp : FitInput
    candidates : list of str, optional
        Registered kinds to choose from (default :func:`default_candidates`); the first wins ties.
    folds : int
        Folds of lights (fewer when there are fewer than ``MIN_LIGHTS_PER_FOLD`` lights per fold).
    tile : int
        Region size in pixels (square tiles).
    blend : int, optional
        Width in pixels of the box filter that blends regions (odd; default ``tile // 2 + 1``).
    block : int, optional
        Side of the full-resolution squares the fold fits see (default 2 tiles).
    sample_fraction : float, optional
        Fraction of the blocks they see (default ``SAMPLE_FRACTION``, or enough for ``MIN_SAMPLE_PIXELS``
        pixels on small images); 1 = the whole image.
    tile_pixels : int, optional
        Passed to ``cbm.fit.fit`` for the refits (memory bound).
    target : {"dome", "captured"}
        The distance of the new lights each candidate is scored at (:func:`distance_factor`): ``"dome"``
        (default), a light anywhere on the fitted range of elevations, as a user relighting drags it;
        ``"captured"``, one light spacing from the fitted ones, as a held-out captured light (the K-fold
        error itself).
    progress : callable (done, total), optional
    """
    from cbm.direct_base import parallel_map
    from cbm.fit import DEFAULT_TILE_PIXELS

    cands = list(candidates) if candidates else default_candidates(inp)
    for c in cands:
        if c == "validated":
            raise InputError("validated: a candidate cannot be 'validated' itself")
        registry.get(base_kind(c))
    if len(cands) > 255:
        raise InputError("validated: at most 255 candidates")
    h, w, ch = inp.shape
    n = inp.n_lights
    t = max(1, int(tile))
    bs = int(block) if block else 2 * t
    bs = max(t, bs // t * t)  # whole tiles
    frac = (float(sample_fraction) if sample_fraction is not None
            else max(SAMPLE_FRACTION, min(1.0, MIN_SAMPLE_PIXELS / max(h * w, 1))))
    b = int(blend) if blend is not None else t // 2 + 1
    b = max(1, b | 1)
    k = min(int(folds), n // MIN_LIGHTS_PER_FOLD)
    tiles = (-(-h // t), -(-w // t))
    tp = int(tile_pixels or DEFAULT_TILE_PIXELS)
    encoding = inp.encoding
    if target not in TARGETS:
        raise InputError(f"validated: target must be one of {', '.join(TARGETS)}, got {target!r}")
    params: dict[str, Any] = dict(folds=k, tile=t, blend=b, block=bs, lights=n, score_encoding=encoding,
                                  cv=k >= 2, target=target, distance_factor=1.0)
    opts = fit_options(cands, inp, params)
    jobs_cv = [(c, f) for f in range(k) for c in cands] if k >= 2 else []
    done = [0]
    total = [len(jobs_cv) + len(cands)]

    def tick(*_: Any) -> None:
        done[0] += 1
        if progress is not None:
            progress(min(done[0], total[0]), total[0])

    diag: dict[str, Any] = {}
    prefit: dict[str, FittedModel] = {}
    sampled = np.ones(tiles, bool)
    if k < 2:  # too few lights to hold any out: the CBM variant alone
        choice = np.zeros(tiles, np.uint8)
        cv = np.zeros((*tiles, len(cands)), np.float32)
        fit_rmse = cv
        params["fold_of_light"] = []
        params["sample_fraction"] = 0.0
    else:
        fold = dome_folds(inp.light_dirs, k)
        params["fold_of_light"] = [int(x) for x in fold]
        corners = sample_blocks(h, w, bs, frac)
        sample, cols = _mosaic(inp, corners, bs)
        if sample is inp:  # the whole image
            yy, xx = np.mgrid[0:h, 0:w]
            index = (yy // t, xx // t)
        else:
            index = _tile_index(corners, cols, bs, t, sample.shape[:2])
        params["sample_fraction"] = round(float((index[0] >= 0).sum()) / (h * w), 6)

        # an image of one tile: the first candidate's refit (almost always needed) runs beside the fold fits,
        # which keeps both CPUs busy through its serial steps; a tiled refit parallelizes its tiles itself
        # (not when a second response competes with it: the first may lose)
        early = (cands[0] if h * w <= tp and registry.get(base_kind(cands[0])).input == "components"
                 and not any(c.endswith(AS_LINEAR) for c in cands) else None)

        def job(cf: tuple[str, int]) -> np.ndarray | FittedModel:
            c, f = cf
            if f < 0:
                m = _fit_candidate(inp, c, tile_pixels=tp, **opts[c])
                tick()
                return m
            e = _fold_errors(sample, c, fold, f, encoding, index, tiles, opts[c])
            tick()
            return e

        out = parallel_map(job, ([(early, -1)] if early else []) + jobs_cv)
        if early:
            prefit[early] = out.pop(0)  # type: ignore[assignment]
        sse = np.zeros((2, len(cands), *tiles), np.float64)
        for (c, _), e in zip(jobs_cv, out, strict=True):
            sse[:, cands.index(c)] += np.asarray(e)
        held_sse, fit_sse = sse[0], sse[1]
        g = distance_factor(inp.light_dirs, fold, target)
        params["distance_factor"] = round(g, 6)
        # each candidate's squared error at a new light of the target distance: between its error at the
        # lights it was fitted to and its error one held-out distance away
        score = fit_sse + g * (held_sse - fit_sse)
        off = _one_response(score, cands, params)  # candidates that may not be chosen
        cnt = _fold_counts(sample, index, tiles, ch)
        sampled = cnt > 0
        total_cnt = max(float(cnt.sum()), 1.0)
        mse, mse_fit = held_sse / np.maximum(cnt, 1.0)[None], fit_sse / np.maximum(cnt, 1.0)[None]
        if not sampled.all():  # a tile no fold fit saw: its errors estimated from the sampled tiles around it
            est = _interpolate(np.concatenate([held_sse, fit_sse]), cnt, sampled)
            mse = np.where(sampled[None], mse, est[:len(cands)])
            mse_fit = np.where(sampled[None], mse_fit, est[len(cands):])
        choice, dropped = _choose(mse_fit + g * (mse - mse_fit), off, cands, set(prefit))
        if dropped:
            diag["not_refitted"] = dropped

        def image_rmse(a: np.ndarray) -> dict[str, float]:
            chosen_ = np.take_along_axis(a, choice[None].astype(np.int64), 0)[0]
            return {**{c: float(np.sqrt(a[j].sum() / total_cnt)) for j, c in enumerate(cands)},
                    "validated": float(np.sqrt(chosen_.sum() / total_cnt))}

        diag["cv_rmse"], diag["fit_rmse"], diag["score_rmse"] = (image_rmse(held_sse), image_rmse(fit_sse),
                                                                 image_rmse(score))
        cv = np.sqrt(mse).transpose(1, 2, 0).astype(np.float32)
        fit_rmse = np.sqrt(mse_fit).transpose(1, 2, 0).astype(np.float32)
    chosen = [cands[int(j)] for j in np.unique(choice)]
    total[0] = len(jobs_cv) + len(chosen)
    parts: dict[str, FittedModel] = {}
    boxes: dict[str, list[int]] = {}
    for c in chosen:
        # per-pixel models are refitted only where they have weight; a CBM variant on the whole image (its
        # height field integrates the whole surface)
        box = (part_box(choice, t, (h, w), cands.index(c), b) if registry.get(base_kind(c)).input == "image"
               else (0, h, 0, w))
        if c in prefit:
            parts[c] = prefit[c]
        else:
            part = inp if box == (0, h, 0, w) else _crop(inp, box)
            parts[c] = _fit_candidate(part, c, tile_pixels=tp, **opts[c])
            tick()
        boxes[c] = list(box)
    params["boxes"] = boxes
    return ValidatedModel(parts, cands, choice, cv, (h, w, ch), params, diag, sampled, fit_rmse)


def _choose(score: np.ndarray, off: np.ndarray, cands: list[str],
            fitted: set[str]) -> tuple[np.ndarray, dict[str, float]]:
    """Per tile the candidate with the least ``score`` (J, tiles_y, tiles_x), ``off`` ones excluded (first
    minimum: earlier candidates win ties). A candidate refitted on the whole image (a CBM variant, unless
    already ``fitted``) that wins under ``MIN_WHOLE_SHARE`` of the tiles gives them to their next best: its
    refit costs a whole CBM fit for a sliver of the image. Returns the choice (uint8) and the shares of the
    candidates so dropped."""
    off = np.asarray(off, bool).copy()
    dropped: dict[str, float] = {}
    while True:
        choice = np.argmin(np.where(off[:, None, None], np.inf, score), axis=0)
        sliver = {j: float((choice == j).mean()) for j, c in enumerate(cands)
                  if not off[j] and c not in fitted and registry.get(base_kind(c)).input != "image"}
        sliver = {j: v for j, v in sliver.items() if 0.0 < v < MIN_WHOLE_SHARE}
        if not sliver or int((~off).sum()) <= len(sliver):
            return choice.astype(np.uint8), dropped
        for j, v in sliver.items():
            off[j] = True
            dropped[cands[j]] = round(v, 6)


def _one_response(sse: np.ndarray, cands: list[str], params: dict[str, Any]) -> np.ndarray:
    """Of a CBM variant offered both on decoded and on stored-as-linear values, keep the one with the less
    held-out error over the whole sample (ties: the decoded one): the response is the capture's, and one
    CBM refit stays within the cost budget. Returns (J,) bool, True for the candidate that may not be chosen
    (its errors stay in ``cv_rmse``); records ``params["response"]``."""
    off = np.zeros(len(cands), bool)
    for j, c in enumerate(cands):
        if c.endswith(AS_LINEAR) and base_kind(c) in cands:
            i = cands.index(base_kind(c))
            linear = bool(sse[j].sum() < sse[i].sum())
            params["response"] = "stored-as-linear" if linear else "srgb-decoded"
            off[i if linear else j] = True
    return off


def _crop(inp: FitInput, box: tuple[int, int, int, int]) -> FitInput:
    """The pixels [r0, r1) x [c0, c1) of ``inp`` (views)."""
    r0, r1, c0, c1 = box
    ix = (slice(None), slice(r0, r1), slice(c0, c1))

    def cut(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[ix]

    return replace(inp, direct=inp.direct[ix], global_=cut(inp.global_), valid=cut(inp.valid),
                   reasons=cut(inp.reasons), row0=0, core=None)


def _fit(inp: FitInput, **opts: Any) -> ValidatedModel:
    return fit_validated(inp, **opts)


register("validated", _fit, _load, input="components", tileable=False,
         description="the default: each region gets the candidate (cbm, ptm, hsh3, rbf) with the least "
                     "error at a new light (K-fold over the lights, scored at a new light's distance), "
                     "refitted on all lights, regions blended")
