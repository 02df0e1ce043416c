"""The model registry: every relighting model (baselines and CBM variants) registers here, and `cbm.fit`,
`cbm.io.modelfile`, the CLI and `bench/models.py` find them by name.

Contract of a model (see docs/decisions/models.md):

- ``fit_fn(inp: FitInput, **opts) -> FittedModel``. Pure arrays in, arrays out. ``cbm.fit.fit`` may call it
  on a band of image rows (a tile, plus ``halo`` rows of context on each side when the model looks at
  neighbours), then stitches the tiles through ``load_fn``; a model must not assume it sees the whole
  image.
- ``load_fn(meta: dict, arrays: dict[str, np.ndarray]) -> FittedModel`` rebuilds the model from what
  ``meta()``/``arrays()`` returned (arrays may be read-only memory maps: never write into them).
- ``arrays()``: per-pixel arrays have shape ``(H, W, ...)``; arrays that are not per pixel (a shared light
  set, a kernel width) are named in ``meta()["shared_arrays"]`` and must be equal in every tile. A per-pixel
  array that a tile stores only where its data calls for it (a CBM's metal lobe) is named, with the value that
  means "absent", in ``meta()["optional_arrays"]``: the stitched model has it wherever one tile had it.
- ``meta()``: JSON-able dict with at least ``kind`` (the registered name), ``params`` (what was chosen),
  ``diagnostics`` (what went wrong where: integer counts are summed over tiles, floats averaged weighted by
  tile pixels, nested dicts merged the same way), ``components`` (list, e.g. ``["image"]`` or
  ``["direct", "global"]``) and ``n_coefficients`` (stored numbers per pixel, all channels, counted honestly).
- ``render(light_dirs, intensities=None, *, combine=False) -> (M, H, W, C)`` float32 linear, never NaN/inf.
  ``intensities`` (M,) or (M, C) scales each light's image; ``combine=True`` sums the scaled lights into one
  image (1, H, W, C): a multi-light render. Implementations call :func:`apply_intensities`.

Discovery: every module of this package (``cbm.models.*``) is imported on first use and registers its models
at import, so a new module (e.g. a CBM variant) shows up in ``names()`` without editing this file.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from cbm.data import all_finite
from cbm.errors import InputError


@runtime_checkable
class FittedModel(Protocol):
    """A fitted per-pixel model of appearance as a function of light direction."""

    @property
    def kind(self) -> str:
        """The registered name (a plain class attribute satisfies this too)."""
        ...

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        """(M, 3) unit light directions -> (M, H, W, C) float32 linear images (or (1, H, W, C) if combine)."""
        ...

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the model file stores."""
        ...

    def meta(self) -> dict[str, Any]:
        """JSON-able: kind, params, diagnostics, components, n_coefficients, shared_arrays."""
        ...


FitFn = Callable[..., FittedModel]
LoadFn = Callable[[dict[str, Any], dict[str, np.ndarray]], FittedModel]
PrepareFn = Callable[..., dict[str, Any]]


@dataclass(frozen=True)
class ModelSpec:
    """A registered model kind.

    input: "image" for single-stack models (baselines: PTM, HSH, RBF) that model one image per light;
    ``cbm.fit.fit`` hands them the full image direct+global (or each component separately, on request).
    "components" for models that take the FitInput as is (CBM: direct and global apart).
    halo: rows of context a tile needs on each side (spatial models); 0 = purely per pixel. An int, or a
    function of the fit options (``halo_for``) where the context depends on them.
    tileable: False when the model must see the whole image at once.
    prepare: optional ``prepare(inp, *, tile_pixels, progress, **opts) -> opts`` run once on the whole input
    before tiling, to make image-wide choices (a kernel width, noise levels, a height field) that every tile
    must share. It gets the input as given (possibly separated, for image models too) and should sample it
    sparsely or visit it tile by tile: memory must stay bounded by the tile. ``progress(done, total)``
    reports its own steps, if it has any worth a progress bar.
    """

    name: str
    fit: FitFn
    load: LoadFn
    description: str = ""
    input: str = "image"
    halo: int | Callable[[dict[str, Any]], int] = 0
    tileable: bool = True
    prepare: PrepareFn | None = None
    listed: bool = True
    module: str = field(default="", compare=False)

    def halo_for(self, opts: dict[str, Any]) -> int:
        """Rows of context each side of a tile, for these fit options."""
        return int(self.halo(opts)) if callable(self.halo) else int(self.halo)


_REGISTRY: dict[str, ModelSpec] = {}
_FAILED: dict[str, str] = {}
_discovered = False


def register(name: str, fit_fn: FitFn, load_fn: LoadFn, *, description: str = "", input: str = "image",
             halo: int | Callable[[dict[str, Any]], int] = 0, tileable: bool = True,
             prepare: PrepareFn | None = None,
             listed: bool = True) -> ModelSpec:
    """Register a model kind (call at import of the model's module). Re-registering a name replaces it.
    ``listed=False`` hides a kind from ``names()`` (containers that are loaded but never fitted by name)."""
    if input not in ("image", "components"):
        raise ValueError(f"register({name!r}): input must be 'image' or 'components', got {input!r}")
    if not callable(halo) and halo < 0:
        raise ValueError(f"register({name!r}): halo must be >= 0")
    spec = ModelSpec(name, fit_fn, load_fn, description, input, halo if callable(halo) else int(halo), tileable,
                     prepare, listed,
                     module=getattr(fit_fn, "__module__", ""))
    _REGISTRY[name] = spec
    return spec


def _discover() -> None:
    global _discovered
    if _discovered:
        return
    _discovered = True
    for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        full = f"{__name__}.{mod.name}"
        try:
            importlib.import_module(full)
        except Exception as exc:  # a colleague's half-written module must not hide the others
            _FAILED[full] = f"{type(exc).__name__}: {exc}"


def names() -> list[str]:
    """Fittable model kinds, in registration order (modules imported alphabetically)."""
    _discover()
    return [k for k, s in _REGISTRY.items() if s.listed]


# study-only kinds (the paper's CBM variants) register when this package is imported: benches and `cbm bench`
# import it, the product does not; ``get`` imports it on first use of a name it does not know (an old model
# file, ``cbm fit --model cbm-paper-class``)
STUDY_MODULE = "cbm.study"


def _study() -> None:
    try:
        importlib.import_module(STUDY_MODULE)
    except Exception as exc:  # reported with the unknown kind, as a broken model module is
        _FAILED[STUDY_MODULE] = f"{type(exc).__name__}: {exc}"


def get(name: str) -> ModelSpec:
    """The spec of a registered kind; InputError naming the known kinds otherwise."""
    _discover()
    if name not in _REGISTRY:
        _study()
    if name not in _REGISTRY:
        broken = f"; modules that failed to import: {sorted(_FAILED)}" if _FAILED else ""
        raise InputError(f"unknown model kind {name!r}; known: {', '.join(names())}{broken}")
    return _REGISTRY[name]


def failed_modules() -> dict[str, str]:
    """Model modules whose import raised, with the error (bench and CLI report them)."""
    _discover()
    return dict(_FAILED)


def load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> FittedModel:
    """Rebuild a fitted model from its meta and arrays (the model file's content)."""
    return get(str(meta["kind"])).load(meta, arrays)


# --- helpers shared by implementations ----------------------------------------------------------------
def check_light_dirs(light_dirs: np.ndarray) -> np.ndarray:
    """(M, 3) float64 unit vectors; (3,) is taken as one light. Normalizes; rejects zero/non-finite."""
    l = np.asarray(light_dirs, np.float64)
    if l.ndim == 1:
        l = l[None]
    if l.ndim != 2 or l.shape[1] != 3:
        raise InputError(f"light_dirs: expected shape (M, 3), got {l.shape}")
    n = np.linalg.norm(l, axis=1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-9):
        raise InputError("light_dirs: zero-length or non-finite light vector")
    return l / n


def apply_intensities(images: np.ndarray, intensities: np.ndarray | None, combine: bool) -> np.ndarray:
    """Scale per-light images (M, H, W, C) by intensities (M,) or (M, C); sum them when ``combine``.

    Returns float32 (M, H, W, C), or (1, H, W, C) when combining; non-finite values become 0.
    """
    out = np.asarray(images, np.float32)
    m, c = out.shape[0], out.shape[-1]
    if intensities is not None:
        k = np.asarray(intensities, np.float32)
        if k.ndim == 1 and k.shape[0] == m:
            k = k[:, None]
        if k.ndim != 2 or k.shape[0] != m or k.shape[1] not in (1, c):
            raise InputError(f"intensities: expected ({m},) or ({m}, {c}), got {k.shape}")
        out = out * k[:, None, None, :]
    if combine:
        out = out.sum(axis=0, keepdims=True, dtype=np.float32)
    if not all_finite(out):  # one reduction; no mask made
        out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    return out.astype(np.float32, copy=False)


def merge_diagnostics(parts: list[dict[str, Any]], weights: list[int]) -> dict[str, Any]:
    """Merge per-tile diagnostics: ints summed, floats weighted-averaged, dicts recursively, else first."""
    if not parts:
        return {}
    total_w = float(sum(weights)) or 1.0
    out: dict[str, Any] = {}
    keys: list[str] = []
    for p in parts:
        keys += [k for k in p if k not in keys]
    for k in keys:
        vals = [(p[k], w) for p, w in zip(parts, weights, strict=True) if k in p]
        v0 = vals[0][0]
        if isinstance(v0, bool):
            out[k] = any(bool(v) for v, _ in vals)
        elif isinstance(v0, int):
            out[k] = int(sum(int(v) for v, _ in vals))
        elif isinstance(v0, float):
            out[k] = float(sum(float(v) * w for v, w in vals) / (sum(w for _, w in vals) or total_w))
        elif isinstance(v0, dict):
            out[k] = merge_diagnostics([v for v, _ in vals], [w for _, w in vals])
        else:
            out[k] = v0
    return out
