"""Fitting entry point: `fit(inp, kind, **opts)` for any registered model, tiled so that working memory is
bounded by the tile, not the image.

Which images a single-stack baseline (PTM, HSH, RBF) sees when the input was separated is a choice
(``components``):

- ``"total"`` (default): the full image direct + global, which is what PTM/HSH users fit and what their
  files store; the fair baseline to compare CBM against.
- ``"separate"``: the baseline fitted to the direct and the global component apart and summed at render
  (a :class:`SumModel`); isolates what the component split alone buys.

Models registered with ``input="components"`` (CBM) always get the FitInput as is.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any, cast

import numpy as np

from cbm import models as registry
from cbm.data import FitInput
from cbm.direct_base import available_cpus, parallel_map
from cbm.errors import InputError
from cbm.io.modelfile import open_arrays
from cbm.model import Model
from cbm.models import FittedModel, merge_diagnostics
from cbm.models.composite import SumModel

DEFAULT_TILE_PIXELS = 1 << 16


def fit(inp: FitInput, kind: str, *, components: str = "total", tile_pixels: int = DEFAULT_TILE_PIXELS,
        progress: Callable[[int, int], None] | None = None, staged: Path | None = None,
        **opts: Any) -> FittedModel:
    """Fit model ``kind`` to ``inp``.

    Parameters
    ----------
    inp : FitInput
    kind : str
        A registered model name (``cbm.models.names()``).
    components : "total" | "separate"
        For single-stack baselines on separated input: fit direct+global, or each component apart.
    tile_pixels : int
        Pixels per tile (bands of whole rows); bounds memory.
    progress : callable (done, total), optional
        Called after each tile (the CLI draws a progress bar with it).
    staged : path, optional
        A staging folder of the model folder it will be saved as (:func:`cbm.io.modelfile.staging_folder`):
        a tiled fit copies each tile's rows into the model's arrays as files there (memory-mapped), as a Dask
        fit's workers write them, so the fit holds the input and the tiles at work but not the model (at 24
        MP a `cbm` model is 10 GB); ``save_model(model, out, staged=staged)`` keeps them in place.
    **opts
        Passed to the model's fit function.
    """
    spec = registry.get(kind)
    if components not in ("total", "separate"):
        raise InputError(f"components: expected 'total' or 'separate', got {components!r}")
    if spec.input == "image" and inp.global_ is not None:
        if components == "separate":
            d = fit(inp.with_components(inp.direct, None), kind, tile_pixels=tile_pixels, **opts)
            g = fit(inp.with_components(inp.global_, None), kind, tile_pixels=tile_pixels, progress=progress,
                    **opts)
            return SumModel({"direct": d, "global": g})
    # image models see direct + global, summed tile by tile so that no full-size sum is ever held
    as_image = spec.input == "image" and inp.global_ is not None
    _check_usable(inp, kind, as_image)

    def part(t: FitInput) -> FitInput:
        return t.as_image() if as_image else t

    h, w, _ = inp.shape
    plan = TilePlan.of(spec, opts, (h, w), tile_pixels, progress)
    if spec.prepare is not None:  # sees the input as given; samples it sparsely or tile by tile
        opts = dict(spec.prepare(inp, tile_pixels=int(tile_pixels), progress=plan.prepare_progress, **opts))

    if not plan.tiled:
        if not isinstance(inp, FitInput):  # a banded input (cbm.distributed.banded_input) of one band
            inp = inp.rows(0, h)
        one = spec.fit(part(inp), **opts)
        plan.tile_progress(1, 1)
        return one

    crops = plan.crops
    joined = Stitcher(crops, (h, w), allocate=None if staged is None else functools.partial(open_arrays, staged))

    def fit_band(i: int) -> None:
        a0, a1 = plan.windows[i][:2]
        joined.add(i, spec.fit(dataclasses.replace(part(inp.rows(a0, a1)), core=crops[i]), **opts))

    # tiles are independent: fitted on parallel threads (their own steps then run serially) and copied into
    # the model as each completes, so memory is bounded by (threads x tile) beside the model
    parallel_map(fit_band, range(len(plan.windows)), plan.tile_progress)
    return joined.result()


@dataclasses.dataclass
class TilePlan:
    """How a fit of one model on an (H, W) image is cut into row bands, and one progress scale over both of
    its stages (what ``prepare`` reports, its own steps, then the tiles). Used by `fit` and by the Dask fit
    (`cbm.distributed`), so both cut the same tiles.

    Attributes
    ----------
    windows : list of (a0, a1, r0, r1)
        Per band (`tile_windows`): its own rows [r0, r1) and the window [a0, a1) it is fitted on.
    tiled : bool
        False: one fit over the whole image (the model is not tileable, or one band holds it).
    shape : (H, W)
    progress : callable (done, total) or None
    """

    windows: list[tuple[int, int, int, int]]
    tiled: bool
    shape: tuple[int, int]
    progress: Callable[[int, int], None] | None = None
    prepared_steps: int = 0

    @classmethod
    def of(cls, spec: Any, opts: dict[str, Any], shape: tuple[int, int], tile_pixels: int,
           progress: Callable[[int, int], None] | None = None) -> TilePlan:
        """The plan for registered model ``spec`` with options ``opts`` (which set its halo)."""
        h, w = shape
        halo = spec.halo_for(opts)
        rows = tile_rows(tile_pixels, w, h, halo)
        tiled = bool(spec.tileable and rows < h)
        return cls(tile_windows(h, rows if tiled else h, halo), tiled, (h, w), progress)

    @property
    def crops(self) -> list[tuple[int, int]]:
        """Per band, its own rows within its window."""
        return [(r0 - a0, r1 - a0) for a0, _, r0, r1 in self.windows]

    def prepare_progress(self, done: int, total: int) -> None:
        self.prepared_steps = total
        if self.progress is not None:
            self.progress(done, total + len(self.windows))

    def tile_progress(self, done: int, total: int) -> None:
        if self.progress is not None:
            self.progress(self.prepared_steps + done, self.prepared_steps + total)


def tile_windows(height: int, rows: int, halo: int) -> list[tuple[int, int, int, int]]:
    """Per band of ``rows`` rows: ``(a0, a1, r0, r1)``, its own rows [r0, r1) and the window [a0, a1) with
    ``halo`` rows of context each side that it is fitted on."""
    return [(max(0, r0 - halo), min(height, r0 + rows + halo), r0, min(height, r0 + rows))
            for r0 in range(0, height, max(1, rows))]


# a band is at least this many times its context rows high where the image is narrow enough: thin bands spend
# most of their work on context (6000 px wide, 65536 px tiles: 10 rows + 2 x 3 context rows)
MIN_ROWS_PER_HALO = 16
# but a band's window (its rows and their context) stays within this many tiles' pixels: past ~2400 px of width
# the floor above would make a band's pixels (and a task's memory) grow with the image's width (305k px at
# 24 MP); so a wide image's bands get fewer rows, at the cost of more context work (docs/decisions/distributed.md)
MAX_WINDOW_TILES = 2


def tile_rows(tile_pixels: int, width: int, height: int, halo: int = 0) -> int:
    """Rows per tile band: within the pixel budget (at least 1 row, and at least ``MIN_ROWS_PER_HALO`` x
    ``halo`` while the window, context included, stays within ``MAX_WINDOW_TILES`` x ``tile_pixels`` (at least
    the default's): context
    costs at most 2 / 16 of the work where the image is narrow enough, and a band's pixels are bounded by the
    budget, not by the width), in bands of equal size in a number the CPUs share evenly (3 bands on 2 CPUs
    would leave one idle a third of the time)."""
    w = max(int(width), 1)
    # the budget is for memory: a tile budget below the default (tests, small images) keeps the floor
    budget = MAX_WINDOW_TILES * max(int(tile_pixels), DEFAULT_TILE_PIXELS)
    least = min(MIN_ROWS_PER_HALO * int(halo), max(1, budget // w - 2 * int(halo)))
    most = max(1, int(tile_pixels) // w, least)
    if most >= height:
        return most
    cpus = available_cpus()
    n = -(-int(height) // most)
    n = -(-n // cpus) * cpus
    balanced = max(1, -(-int(height) // n))
    return balanced if balanced >= least else most


def _check_usable(inp: FitInput, kind: str, as_image: bool) -> None:
    """A one-line :class:`InputError` when the input marks every sample ``kind`` would see invalid (a model
    fitted to none renders black): the mask of the sum for models of direct + global, the split's otherwise."""
    if not isinstance(inp, FitInput):  # a banded input: read tile by tile, never held whole to look at
        return
    mask = inp.total_valid() if as_image else inp.valid
    if mask is None or bool(mask.any()):
        return
    why = ""
    if inp.reasons is not None:
        from cbm.separation import REASONS

        bits = int(np.bitwise_or.reduce(np.asarray(inp.reasons, np.uint8), axis=None))
        why = " (" + ", ".join(name for bit, name in REASONS.items() if bits & bit) + ")"
    hint = ("; a separated capture whose patterns show too little contrast (a projector black level near 1, "
            "--black-level) cannot be split" if inp.global_ is not None and not as_image else "")
    raise InputError(f"input: every sample is marked invalid{why}: nothing to fit {kind} to{hint}")


def fit_model(inp: FitInput, kind: str, *, staged: Path | None = None, **opts: Any) -> Model:
    """`fit` wrapped in the container: fit light set, encoding, shape, provenance (fit seconds, options).
    ``staged``: as :func:`fit`'s (not an option of the model, so not recorded)."""
    t0 = time.perf_counter()
    fitted = fit(inp, kind, staged=staged, **opts)
    seconds = time.perf_counter() - t0
    info = {"fit_seconds": round(seconds, 4), "fit_options": {k: _jsonable(v) for k, v in opts.items()},
            "cbm_version": _version(), "separated": inp.separated}
    return Model(fitted, np.asarray(inp.light_dirs, np.float64), inp.shape, inp.encoding, inp.names, info)


def _version() -> str:
    # from the installed distribution: the editable install can import `cbm` as a namespace package
    # (outside the repository), where cbm/__init__.py and its __version__ are not loaded
    try:
        return metadata.version("cbm-rig")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v if isinstance(v, (str, int, float, bool, type(None), list, dict)) else repr(v)


def stitch(tiles: list[FittedModel], crops: list[tuple[int, int]], hw: tuple[int, int]) -> FittedModel:
    """Join row-band models into one through the kind's load function.

    Per-pixel arrays (leading dims = the tile's rows and W) are cropped to ``crops`` and concatenated;
    arrays named in ``meta()["shared_arrays"]`` are taken from the first tile; diagnostics are merged.
    """
    st = Stitcher(crops, hw)
    for i, t in enumerate(tiles):
        st.add(i, t)
    return st.result()


class Stitcher:
    """:func:`stitch` as the tiles arrive, in any order: each tile's per-pixel arrays are cropped to its own
    rows and copied into the image-size arrays at once, so that the tiles need not all be held until the last
    one (a fit then holds the model and the tiles at work, not every tile as well); the same model, bitwise.
    ``add`` may be called from several threads.

    Parameters
    ----------
    crops : list of (c0, c1)
        Per tile, its own rows within its window (:attr:`TilePlan.crops`).
    hw : (H, W)
    arrays : dict of name -> array, optional
        The image-size per-pixel arrays to copy the tiles into (e.g. memory maps of a model folder's files,
        laid out by :meth:`layout`); allocated from the first tile when None.
    allocate : callable, optional
        How they are allocated from the first tile: ``allocate(layout)`` -> arrays (default: ``np.empty``).
    """

    def __init__(self, crops: list[tuple[int, int]], hw: tuple[int, int],
                 arrays: dict[str, np.ndarray] | None = None,
                 allocate: Callable[[dict[str, tuple[np.dtype[Any], tuple[int, ...]]]], dict[str, Any]] | None = None
                 ) -> None:
        self.allocate = allocate
        self.crops, self.hw = list(crops), (int(hw[0]), int(hw[1]))
        self.starts = np.cumsum([0] + [c1 - c0 for c0, c1 in self.crops]).tolist()
        self.metas: list[dict[str, Any] | None] = [None] * len(self.crops)
        self.arrays: dict[str, np.ndarray] | None = arrays
        self.shared: dict[str, np.ndarray] = {}
        self.fills: dict[str, Any] = {}  # meta()["optional_arrays"] of the tiles seen
        self.lock = threading.Lock()

    def layout(self, tile: FittedModel) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
        """The image-size per-pixel arrays that ``tile``'s kind joins into: name -> (dtype, shape)."""
        meta, arrs = tile.meta(), tile.arrays()
        shared = set(meta.get("shared_arrays", []))
        return {k: (a.dtype, (self.starts[-1], *a.shape[1:]))
                for k, v in arrs.items() if k not in shared for a in [self._per_pixel(k, v, meta)]}

    def add(self, i: int, tile: FittedModel) -> None:
        """Tile ``i`` (in the order of ``crops``): its rows copied into place.

        Tiles may differ in the arrays a kind stores only where its data calls for them (a CBM's metal lobe:
        ``spec.tint``, ``spec.metal``), named with the value that means "absent" in ``meta()["optional_arrays"]``:
        an array one tile lacks gets that value in its rows, and one that first appears in a later tile is
        allocated then, with that value in the rows of the tiles before it. Any other difference is an error
        (tiles of one model joined into another model's arrays), never a dropped array."""
        meta, arrs = tile.meta(), tile.arrays()
        (c0, c1), r0 = self.crops[i], self.starts[i]
        shared = set(meta.get("shared_arrays", []))
        own = {k: self._per_pixel(k, v, meta) for k, v in arrs.items() if k not in shared}
        with self.lock:
            self.fills.update(meta.get("optional_arrays", {}))
            if self.arrays is None:
                self.arrays = self._allocate(self.layout(tile))
            elif set(own) - set(self.arrays):
                self._add_arrays({k: a for k, a in own.items() if k not in self.arrays}, meta)
            for k, out in self.arrays.items():
                if k not in own:
                    if k not in self.fills:
                        raise ValueError(f"stitch: tile {i} of {meta['kind']} has no array {k!r} that other tiles "
                                         "have (a kind names such arrays in meta()['optional_arrays'])")
                    out[r0:r0 + c1 - c0] = self.fills[k]
                    continue
                a = own[k][c0:c1]
                if a.dtype != out.dtype or a.shape[1:] != out.shape[1:]:  # as np.concatenate would join them
                    out = self.arrays[k] = out.astype(np.result_type(out, a))
                out[r0:r0 + len(a)] = a
            self._note(i, meta, arrs)

    def _allocate(self, layout: dict[str, tuple[np.dtype[Any], tuple[int, ...]]]) -> dict[str, np.ndarray]:
        return (dict(self.allocate(layout)) if self.allocate is not None
                else {k: np.empty(shape, dt) for k, (dt, shape) in layout.items()})

    def _add_arrays(self, new: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        """Arrays that a tile has and the tiles before it did not: allocated, "absent" in every row."""
        assert self.arrays is not None
        unknown = sorted(k for k in new if k not in self.fills)
        if unknown:
            raise ValueError(f"stitch: a tile of {meta['kind']} has arrays {unknown} that earlier tiles do not "
                             "(a kind names such arrays in meta()['optional_arrays'])")
        added = self._allocate({k: (a.dtype, (self.starts[-1], *a.shape[1:])) for k, a in new.items()})
        for k, out in added.items():
            out[...] = self.fills[k]
        self.arrays.update(added)

    def note(self, i: int, meta: dict[str, Any], arrays: dict[str, Any] | None = None) -> None:
        """Tile ``i``'s rows were copied into the arrays elsewhere (a Dask worker wrote them to their files):
        its ``meta`` (and, for tile 0, its ``arrays``, whose shared ones the model takes) recorded."""
        with self.lock:
            self._note(i, meta, arrays or {})

    def _note(self, i: int, meta: dict[str, Any], arrays: dict[str, Any]) -> None:
        if i == 0:
            self.shared = {k: arrays[k] for k in meta.get("shared_arrays", []) if k in arrays}
        self.metas[i] = meta

    def _per_pixel(self, k: str, v: Any, meta: dict[str, Any]) -> np.ndarray:
        a = np.asarray(v)
        if a.ndim < 2 or a.shape[1] != self.hw[1]:
            raise ValueError(f"stitch: array {k!r} of {meta['kind']} is not per-pixel (shape {a.shape}); name it "
                             "in meta()['shared_arrays']")
        return a

    def result(self) -> FittedModel:
        """The joined model (every tile added)."""
        missing = [i for i, m in enumerate(self.metas) if m is None]
        if missing or self.arrays is None:
            raise ValueError(f"stitch: tiles {missing} were not added")
        metas = cast(list[dict[str, Any]], self.metas)
        arrays = {**self.arrays, **self.shared}
        meta = dict(metas[0])
        meta["diagnostics"] = merge_diagnostics([m.get("diagnostics", {}) for m in metas],
                                                [(c1 - c0) * self.hw[1] for c0, c1 in self.crops])
        return registry.load(meta, arrays)
