"""The one evaluation core: named light protocols, held-out cases and the fit -> render -> compare loop that
every benchmark (``cbm bench``, ``bench/*``) runs.

**Protocols** (:data:`PROTOCOLS`, :func:`light_split`): a name for a pair of light sets, the lights a model is
fitted on and the held-out lights it is judged at, seeded, built from the generators of :mod:`cbm.lights`.
Held-out lights are never within :data:`cbm.lights.MIN_SEPARATION_DEG` of a fit light.

- ``dome30+8random`` (the default, the README's): 30 fit lights spread evenly over 15-85 deg elevation
  (:func:`cbm.lights.hemisphere`, the Fibonacci spiral capture position files use), 8 held-out lights uniform
  in solid angle over 20-75 deg (``numpy.random.default_rng(seed + 1000)``). ``domeN+Mrandom`` is the same
  with N fit and M held-out lights; ``domeN+Mrandom@LO-HI`` spreads the fit lights over LO-HI deg instead.
- ``rings``: 30 fit lights, on rings at 15 (8), 30 (8), 50 (8) and 70 (5) deg and the zenith; 10 held-out
  lights between the rings (22, 40, 60 deg) at azimuths between the fit azimuths. The seed is not used.
- ``random-dome``: 30 fit lights uniform in solid angle over 12-88 deg (``default_rng(seed + 100)``), 10
  held-out ones over 18-80 deg (``default_rng(seed + 200)``): an irregular, hand-held dome.

**Cases** (:class:`Case`, :func:`scene_case`): a fit input and the truth (direct + global) at the held-out lights,
with the true cast-shadow masks when the scene knows them.

**The loop** (:func:`run`, :func:`score`): fit a registered model (``cbm.fit.fit_model``) on the case, render its
held-out lights in linear units and compare with the truth (:func:`cbm.evaluate.compare`).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from cbm.data import FitInput, make_fit_input
from cbm.errors import InputError
from cbm.evaluate import compare
from cbm.fit import fit_model
from cbm.lights import directions, hemisphere, random_dome, rings
from cbm.model import Model

__all__ = ["DEFAULT_PROTOCOL", "PROTOCOLS", "Case", "LightProtocol", "LightSplit", "Scored", "SceneLike",
           "holdout_indices", "light_split", "protocol", "run", "scene_case", "score"]

DEFAULT_PROTOCOL = "dome30+8random"
DOME_BAND = (15.0, 85.0)
HELD_BAND = (20.0, 75.0)
RING_FIT = ((15.0, 8, 0.0), (30.0, 8, 22.5), (50.0, 8, 0.0), (70.0, 5, 36.0), (90.0, 1, 0.0))
RING_HELD = ((22.0, 4, 11.0), (40.0, 3, 34.0), (60.0, 3, 67.5))
_DOME_NAME = re.compile(r"dome(\d+)\+(\d+)random(?:@(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?))?")


@dataclass(frozen=True, eq=False)
class LightSplit:
    """The lights of one protocol and seed: ``fit`` (N, 3) and ``held`` (M, 3) unit directions."""

    protocol: str
    seed: int
    fit: np.ndarray
    held: np.ndarray


@dataclass(frozen=True)
class LightProtocol:
    """A named pair of light sets. ``build(seed) -> (fit (N, 3), held (M, 3))``."""

    name: str
    description: str
    n_fit: int
    n_held: int
    build: Callable[[int], tuple[np.ndarray, np.ndarray]]

    def split(self, seed: int = 0) -> LightSplit:
        """The protocol's lights for ``seed``."""
        lf, lh = self.build(int(seed))
        return LightSplit(self.name, int(seed), np.asarray(lf, np.float64), np.asarray(lh, np.float64))


def _dome(n_fit: int, n_held: int, band: tuple[float, float] = DOME_BAND) -> LightProtocol:
    lo, hi = band
    name = f"dome{n_fit}+{n_held}random" + ("" if band == DOME_BAND else f"@{lo:g}-{hi:g}")

    def build(seed: int) -> tuple[np.ndarray, np.ndarray]:
        lf = directions(hemisphere(n_fit, lo, hi))
        return lf, random_dome(n_held, seed + 1000, *HELD_BAND, avoid=lf)

    return LightProtocol(name, f"{n_fit} fit lights evenly spread over {lo:g}-{hi:g} deg (Fibonacci), {n_held} "
                         f"held out at random over {HELD_BAND[0]:g}-{HELD_BAND[1]:g} deg", n_fit, n_held, build)


def _rings(seed: int) -> tuple[np.ndarray, np.ndarray]:
    lf = directions(rings(RING_FIT))
    return lf, directions(rings(RING_HELD))


def _random_dome(seed: int) -> tuple[np.ndarray, np.ndarray]:
    lf = random_dome(30, seed + 100, 12.0, 88.0)
    return lf, random_dome(10, seed + 200, 18.0, 80.0, avoid=lf)


PROTOCOLS: dict[str, LightProtocol] = {p.name: p for p in (
    _dome(30, 8),
    LightProtocol("rings", "30 fit lights on rings at 15/30/50/70 deg and the zenith, 10 held out between "
                  "the rings and their azimuths", sum(n for _, n, _ in RING_FIT), sum(n for _, n, _ in RING_HELD),
                  _rings),
    LightProtocol("random-dome", "30 fit lights at random over 12-88 deg, 10 held out at random over 18-80 deg",
                  30, 10, _random_dome),
)}


def protocol(name: str) -> LightProtocol:
    """The protocol called ``name``: one of :data:`PROTOCOLS` or ``domeN+Mrandom[@LO-HI]``.

    Raises
    ------
    InputError
        For an unknown name (the message lists the known ones).
    """
    if name in PROTOCOLS:
        return PROTOCOLS[name]
    m = _DOME_NAME.fullmatch(name)
    if m is not None:
        n_fit, n_held = int(m[1]), int(m[2])
        band = DOME_BAND if m[3] is None else (float(m[3]), float(m[4]))
        if n_fit >= 1 and n_held >= 1 and 0 < band[0] <= band[1] <= 90:
            return _dome(n_fit, n_held, band)
    raise InputError(f"unknown light protocol {name!r}; expected one of {', '.join(PROTOCOLS)} or "
                     "domeN+Mrandom[@LO-HI] (N, M >= 1; 0 < LO <= HI <= 90 deg)")


def light_split(name: str = DEFAULT_PROTOCOL, seed: int = 0) -> LightSplit:
    """Fit and held-out lights of protocol ``name`` for ``seed`` (see the module docstring).

    Parameters
    ----------
    name : str
        A protocol name (:func:`protocol`).
    seed : int
        Seeds the random lights; the same name and seed always give the same lights.

    Returns
    -------
    LightSplit
        ``fit`` (N, 3) and ``held`` (M, 3) float64 unit directions, no held-out light within
        :data:`cbm.lights.MIN_SEPARATION_DEG` of a fit light.
    """
    return protocol(name).split(seed)


def holdout_indices(n: int, every: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The protocol of a captured light set (an ``.lp``): every ``every``-th light from ``every // 2`` is held
    out (the middle one when there are fewer than ``2 * every``). Returns (fit indices, held indices)."""
    held = np.arange(n)[every // 2::every] if n >= 2 * every else np.array([n // 2])
    return np.setdiff1d(np.arange(n), held), held


class SceneLike(Protocol):
    """What a case needs of a simulated scene: its components and the visibility of each light."""

    def direct(self, l: np.ndarray) -> np.ndarray: ...
    def global_(self, l: np.ndarray) -> np.ndarray: ...
    def visibility(self, l: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class Case:
    """A fit input and held-out truth (M, H, W, C) at ``held_dirs`` (M, 3); ``shadow`` (M, H, W) True = in cast
    shadow; ``scale`` divides renders before comparing (exposure gain)."""

    name: str
    fit: FitInput
    held_dirs: np.ndarray
    truth: np.ndarray
    shadow: np.ndarray | None = None
    scale: float = 1.0
    info: dict[str, Any] = field(default_factory=dict)


def scene_case(scene: SceneLike, split: LightSplit, *, name: str, fit: FitInput | None = None,
               info: dict[str, Any] | None = None) -> Case:
    """A case on a simulated scene.

    Parameters
    ----------
    scene : SceneLike
        ``direct(l)``, ``global_(l)`` (H, W, C) and ``visibility(l)`` (H, W) for a light direction ``l``.
    split : LightSplit
    name : str
    fit : FitInput, optional
        What the model is fitted on (e.g. components separated from simulated captures); default the scene's
        true direct and global at ``split.fit``.
    info : dict, optional
        Carried into the case's ``info`` (with ``protocol``).

    Returns
    -------
    Case
        Truth direct + global (M, H, W, C) float32 at ``split.held``; shadow = visibility < 0.5 (M, H, W).
    """
    if fit is None:
        d = np.stack([scene.direct(x) for x in split.fit]).astype(np.float32)
        g = np.stack([scene.global_(x) for x in split.fit]).astype(np.float32)
        fit = make_fit_input(split.fit, d, g)
    truth = np.stack([scene.direct(x) + scene.global_(x) for x in split.held]).astype(np.float32)
    shadow = np.stack([scene.visibility(x) < 0.5 for x in split.held])
    return Case(name, fit, split.held, truth, shadow, info={"protocol": split.protocol, **(info or {})})


def score(pred: np.ndarray, case: Case) -> dict[str, Any]:
    """Compare renders with the case's truth.

    Parameters
    ----------
    pred : (M, H, W, C) array
        Renders at ``case.held_dirs``, linear; divided by ``case.scale`` before comparing.
    case : Case

    Returns
    -------
    dict
        :func:`cbm.evaluate.compare`'s metrics: rmse, psnr, ssim, sharpness, the |error| distribution,
        rmse_per_light and, with the case's shadow masks, shadow_rmse and shadow_fraction.
    """
    return compare(np.asarray(pred, np.float32) / np.float32(case.scale), case.truth, case.shadow)


@dataclass(frozen=True, eq=False)
class Scored:
    """One model on one case: the model (the first fit), its held-out renders, the metrics of
    :func:`score` and the fit seconds (median over repeats, and each)."""

    model: Model
    pred: np.ndarray
    metrics: dict[str, Any]
    fit_s: float
    fit_times: tuple[float, ...]


def run(case: Case, kind: str, *, repeats: int = 1, **opts: Any) -> Scored:
    """The loop: fit, render the held-out lights, compare.

    Parameters
    ----------
    case : Case
    kind : str
        A registered model (``cbm.models``), fitted by ``cbm.fit.fit_model`` with options ``opts``.
    repeats : int
        Fits to time (the first one is kept); the held-out lights are rendered once, linear.

    Returns
    -------
    Scored
        The model, its renders, :func:`score`'s metrics and the median fit seconds. Exceptions of the model
        propagate (``cbm.benchmark.run_method`` records them instead).
    """
    times: list[float] = []
    m: Model | None = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        mi = fit_model(case.fit, kind, **opts)
        times.append(time.perf_counter() - t0)
        m = m or mi
    assert m is not None
    pred = m.render(case.held_dirs, encoded=False)
    return Scored(m, pred, score(pred, case), float(np.median(times)), tuple(times))
