"""Fits that scale out on Dask (``dask.distributed``): the tiles of :func:`cbm.fit.fit` become tasks.

The default fit stays in one process (``cbm.fit``); this module is used only when a scheduler is named
(``cbm fit --scheduler local:N|ADDRESS``, ``cbm batch --scheduler ...``) and needs the optional extra
``cbm-rig[dask]``.

How a fit runs (see docs/decisions/distributed.md):

1. The client opens the input (:func:`open_source`). A plain ``.lp`` of image files is read by its workers
   band by band, by path (OpenImageIO reads the band's scanlines only). Other inputs (sessions, pattern
   folders, ``cbm separate`` output) need whole-image work to become components, so the client reads them
   once and stages the components as ``.npy`` files that workers memory-map band by band.
2. Image-wide parameters (the model's ``prepare``: CBM's scalars, base state and height field) are computed
   on the client, as in the local fit (for a plain ``.lp`` from its bands: :class:`BandedInput`); their
   large arrays are staged as files that the tasks memory-map (:func:`stage_state`), the rest broadcast.
3. The tiles (the same bands of rows, with the same ``halo`` of context, as the local fit) go to tasks, a
   few consecutive small bands per task (:func:`task_groups`): a task reads their rows, fits each with one
   BLAS thread (as the local fit's tiles are fitted) and writes their own rows into the model folder's
   ``.npy`` arrays (:func:`write_rows`; the first tasks return their bands, from which the client lays the
   files out: :func:`create_arrays`). A task whose worker dies is retried on another worker.
4. The client joins the bands' metas (:class:`cbm.fit.Stitcher`, which :func:`cbm.fit.stitch` and the local
   fit use) into a model whose arrays are memory maps of those files, so the result is the local fit's;
   ``save_model(..., staged=)`` commits the folder without copying them.

Workers read inputs (and staged inputs and state) by path and write the model's staging folder beside
``--out``: those paths must be the same shared storage on every worker.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from cbm import models as registry
from cbm.data import FitInput, make_fit_input
from cbm.errors import EnvironmentFailure, InputError
from cbm.model import Model

TASK_RETRIES = 3  # a tile's task is tried again this many times (a worker lost mid-task counts once)


# --- where the rows come from ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LpBands:
    """A plain ``.lp`` of image files, read one band of rows at a time by path (what a worker gets)."""

    paths: tuple[str, ...]
    light_dirs: np.ndarray
    intensities: np.ndarray | None
    names: tuple[str, ...]
    encoding: str
    shape: tuple[int, int, int]
    separated: bool = False

    def rows(self, a0: int, a1: int) -> FitInput:
        """Rows [a0, a1) of every image as a FitInput (``row0`` = a0), decoded by the same reader as
        :func:`cbm.io.inputs.read_lp_input` decodes whole images (every step is per pixel)."""
        from cbm.io.inputs import read_stack
        from cbm.io.lp import apply_intensities

        # one thread: a task runs on a single-thread worker, as a local tile runs its steps serially
        stack, valid, enc = read_stack([Path(p) for p in self.paths], workers=1, rows=(a0, a1))
        stack = apply_intensities(stack, self.intensities)
        inp = make_fit_input(self.light_dirs, stack, None, valid, enc, self.names)
        return dataclasses.replace(inp, row0=int(a0))


@dataclass(frozen=True)
class StagedBands:
    """Components staged by the client as ``.npy`` files in ``folder`` (on storage the workers share),
    memory-mapped by each task for its band only."""

    folder: str
    light_dirs: np.ndarray
    names: tuple[str, ...]
    encoding: str
    shape: tuple[int, int, int]
    separated: bool
    fields: tuple[str, ...]

    def rows(self, a0: int, a1: int) -> FitInput:
        """Rows [a0, a1) as a FitInput (``row0`` = a0)."""
        arrays = {k: np.array(np.load(Path(self.folder) / f"{k}.npy", mmap_mode="r")[:, a0:a1])
                  for k in self.fields}
        return FitInput(self.light_dirs, arrays["direct"], arrays.get("global_"), arrays.get("valid"),
                        self.encoding, self.names, arrays.get("reasons"), row0=int(a0))


Bands = LpBands | StagedBands


class BandedInput:
    """What a model's ``prepare`` reads of a plain ``.lp`` input, read band by band from its images
    (:meth:`LpBands.rows`) instead of held whole: its rows (``rows``), a sparse sample (``strided``) and
    ``direct`` / ``valid`` indexed by rows (``[:, a0:a1]``, ``[:, row_indices]``). Every value is decoded
    per pixel as the whole input's, so ``prepare`` gives the numbers it gives on the whole input; the client
    then holds the bands at work, not the N x H x W x C stack."""

    global_ = None
    reasons = None
    separated = False
    row0 = 0
    core = None

    def __init__(self, bands: LpBands) -> None:
        self.bands = bands
        self.shape = bands.shape
        self.n_lights = len(bands.paths)
        self.encoding = bands.encoding
        self.names = bands.names
        self.light_dirs = bands.rows(0, 1).light_dirs  # normalized as the reader normalizes them
        self.direct = _RowsOf(self, "direct")
        self.valid = _RowsOf(self, "valid")

    def rows(self, start: int, stop: int) -> FitInput:
        """Rows [start, stop) (``row0`` = start)."""
        return self.bands.rows(int(start), int(stop))

    def rows_at(self, index: np.ndarray) -> FitInput:
        """The rows ``index`` (increasing, not necessarily consecutive) as one FitInput (``row0`` 0)."""
        parts = [self.bands.rows(int(r), int(r) + 1) for r in index]
        h, w, c = self.shape
        valid = None
        if any(t.valid is not None for t in parts):
            valid = np.concatenate([np.ones((self.n_lights, 1, w), bool) if t.valid is None else t.valid
                                    for t in parts], axis=1)
        return FitInput(self.light_dirs, np.concatenate([t.direct for t in parts], axis=1), None, valid,
                        self.encoding, self.names)

    def strided(self, step: int) -> FitInput:
        """Every ``step``-th row and column, as :meth:`cbm.data.FitInput.strided`."""
        k = max(1, int(step))
        t = self.rows_at(np.arange(0, self.shape[0], k))
        return FitInput(t.light_dirs, t.direct[:, :, ::k], None, None if t.valid is None else t.valid[:, :, ::k],
                        t.encoding, t.names)


class _RowsOf:
    """``direct`` or ``valid`` of a :class:`BandedInput`, read on indexing by rows: ``a[:, rows]``."""

    def __init__(self, src: BandedInput, field: str) -> None:
        self.src, self.field = src, field
        n, (h, w, c) = src.n_lights, src.shape
        self.shape = (n, h, w, c) if field == "direct" else (n, h, w)

    def __getitem__(self, index: tuple[slice, slice | np.ndarray]) -> np.ndarray:
        lead, rows = index
        if lead != slice(None):
            raise TypeError("BandedInput arrays are indexed [:, rows]")
        if isinstance(rows, slice):
            a0, a1, step = rows.indices(self.shape[1])
            t = self.src.rows(a0, a1) if step == 1 else self.src.rows_at(np.arange(a0, a1, step))
        else:
            t = self.src.rows_at(np.asarray(rows))
        a = getattr(t, self.field)
        return np.ones(t.direct.shape[:3], bool) if a is None else a


@dataclass
class Source:
    """An input as the client sees it: its light set and shape, how workers read its rows, and (when it had
    to be read whole) the FitInput itself."""

    path: str
    light_dirs: np.ndarray
    names: tuple[str, ...]
    encoding: str
    shape: tuple[int, int, int]
    separated: bool
    black_level: float | None = None
    inp: FitInput | None = None
    by_path: bool = False  # a plain .lp of image files: workers read their rows from the images
    lights: tuple[int, ...] | None = None  # the lights of the input file used (None: all)

    def whole(self) -> FitInput:
        """The whole input (read now if it was not): what ``prepare`` sees."""
        if self.inp is None:
            from cbm.io.inputs import read_input

            inp = read_input(self.path, self.black_level)
            self.inp = inp if self.lights is None else inp.lights(list(self.lights))
        return self.inp

    def select(self, index: list[int]) -> Source:
        """The same input with only the lights ``index`` (e.g. all but those held out)."""
        idx = [int(i) for i in index]
        return dataclasses.replace(
            self, light_dirs=self.light_dirs[idx], names=tuple(self.names[i] for i in idx) if self.names else (),
            inp=None if self.inp is None else self.inp.lights(idx),
            lights=tuple(idx) if self.lights is None else tuple(self.lights[i] for i in idx))


def open_source(path: str | os.PathLike[str], black_level: float | None = None) -> Source:
    """Open an input for a distributed fit: a plain ``.lp`` of image files by its headers only; anything
    else (sessions, pattern folders, ``cbm separate`` output) read whole, as ``cbm fit`` reads it."""
    from cbm.io.inputs import read_input

    p = Path(path)
    plain = _plain_lp_source(p, black_level)
    if plain is not None:
        return plain
    # everything else, and every bad .lp, goes through the local reader (its one-line errors)
    inp = read_input(p, black_level)
    return Source(str(p), np.asarray(inp.light_dirs, np.float64), inp.names, inp.encoding, inp.shape,
                  inp.separated, black_level, inp)


def _plain_lp_source(p: Path, black_level: float | None) -> Source | None:
    """``p`` as a :class:`Source` read by path, from its images' headers only, where it is a plain ``.lp``
    whose images all exist and share one shape and encoding; None otherwise (the local reader's case)."""
    from cbm.io.images import image_encoding

    if not p.is_file():
        return None
    from cbm.io.lp import read_lp

    lp = read_lp(p)
    if not lp.paths or not all(q.is_file() for q in lp.paths):
        return None
    enc = image_encoding(lp.paths[0])
    shapes = {_image_shape(q) for q in lp.paths}
    encs = {image_encoding(q) for q in lp.paths}
    if len(shapes) != 1 or encs != {enc}:
        return None
    d = lp.directions / np.linalg.norm(lp.directions, axis=1, keepdims=True)
    return Source(str(p), np.asarray(d, np.float64), tuple(lp.names), enc, shapes.pop(), False, black_level,
                  by_path=True)


# image files whose band of scanlines OpenImageIO reads without decoding the rows above it (a PNG or a JPEG is
# decoded from its first row: a band read of it costs the rows above the band too)
RANDOM_ACCESS_SUFFIXES = (".tif", ".tiff", ".exr")
# ... when their strips or tiles are at most this many rows high: a band read decodes the strips it touches,
# and a TIFF written as one strip (some writers do) would decode the whole image for every band
MAX_BLOCK_ROWS = 256
# a local fit of a plain .lp of such files reads it band by band, each tile its rows, once its stack would be
# this large (float32): a 24 MP x 30-light capture is 8.6 GB read whole
BANDED_MIN_BYTES = 1 << 30


def banded_input(path: str | os.PathLike[str], kind: str) -> BandedInput | None:
    """What a local fit of ``kind`` reads of ``path`` instead of its whole image stack, or None to read it
    whole: a plain ``.lp`` of TIFF or EXR files of at least :data:`BANDED_MIN_BYTES`, for a tileable model.

    ``cbm.fit.fit`` then reads each tile's rows (with their context rows) from the files as it fits them, and
    ``prepare`` reads the image-wide parameters' samples the same way, as a Dask fit's client and tasks do. The
    model is bitwise the one fitted on the whole stack; the fit holds the tiles at work and never the stack."""
    spec = registry.get(kind)
    p = Path(path)
    if not spec.tileable or not p.is_file() or p.suffix.lower() != ".lp":
        return None
    from cbm.io.images import _native_stderr_held
    from cbm.io.lp import read_lp

    try:
        lp = read_lp(p)
        # the names first: a PNG or JPEG set (the usual RTI capture) opens no image header here
        if not lp.paths or any(q.suffix.lower() not in RANDOM_ACCESS_SUFFIXES for q in lp.paths):
            return None
        with _native_stderr_held():  # a decoder's lines about a bad file: the local reader's error says it
            src = _plain_lp_source(p, None)
    except InputError:
        return None  # the local reader says what is wrong, in its own words
    if src is None:
        return None
    h, w, c = src.shape
    if len(src.light_dirs) * h * w * c * 4 < BANDED_MIN_BYTES or not all(_reads_in_bands(q) for q in lp.paths):
        return None
    with bands_of(src, None) as bands:  # a plain .lp's bands: nothing is staged, nothing to remove
        assert isinstance(bands, LpBands)
        return BandedInput(bands)


def _reads_in_bands(path: Path) -> bool:
    """Whether a band of ``path``'s rows is read without decoding much more: a TIFF or EXR file stored in
    strips or tiles of at most :data:`MAX_BLOCK_ROWS` rows."""
    if path.suffix.lower() not in RANDOM_ACCESS_SUFFIXES:
        return False
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        return False
    try:
        s = inp.spec()
        if s.tile_height > 0:
            return int(s.tile_height) <= MAX_BLOCK_ROWS
        if inp.format_name() == "tiff":
            rows = s.getattribute("tiff:RowsPerStrip")
            return rows is not None and 0 < int(rows) <= MAX_BLOCK_ROWS
        return inp.format_name() == "openexr"  # scanline blocks of 1 to 256 rows, by its compression
    finally:
        inp.close()


def _image_shape(path: Path) -> tuple[int, int, int]:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: not a readable image ({oiio.geterror().strip() or 'unknown format'})")
    try:
        s = inp.spec()
        return int(s.height), int(s.width), int(s.nchannels)
    finally:
        inp.close()


@contextlib.contextmanager
def bands_of(src: Source, scratch: str | os.PathLike[str] | None) -> Iterator[Bands]:
    """How workers read ``src``'s rows: by path from its images, or from components staged in a temporary
    folder under ``scratch`` (removed afterwards)."""
    if src.by_path:
        from cbm.io.lp import read_lp

        lp = read_lp(src.path)
        idx = list(range(len(lp.paths))) if src.lights is None else list(src.lights)
        # the .lp's own directions: make_fit_input normalizes them as the local reader does
        yield LpBands(tuple(str(lp.paths[i].resolve()) for i in idx), lp.directions[idx],
                      None if lp.intensities is None else lp.intensities[idx], src.names, src.encoding, src.shape,
                      False)
        return
    inp = src.whole()
    with _staging(scratch) as folder:
        fields = []
        for k in ("direct", "global_", "valid", "reasons"):
            a = getattr(inp, k)
            if a is not None:
                np.save(folder / f"{k}.npy", np.ascontiguousarray(a), allow_pickle=False)
                fields.append(k)
        yield StagedBands(str(folder), src.light_dirs, src.names, src.encoding, src.shape, src.separated,
                          tuple(fields))


@contextlib.contextmanager
def _staging(scratch: str | os.PathLike[str] | None) -> Iterator[Path]:
    """A new temporary folder under ``scratch`` (the system's temporary folder if None), removed afterwards."""
    base = Path(scratch) if scratch is not None else Path(tempfile.gettempdir())
    base.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=".cbm-staged-", dir=base)).resolve()
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# --- image-wide state ------------------------------------------------------------------------------------
MAP_BYTES = 1 << 20  # arrays of prepared state this large are staged as files and memory-mapped by the tasks


@dataclass(frozen=True)
class Mapped:
    """A prepared value (a dataclass, e.g. CBM's :class:`cbm.parts.CbmPrepared`) whose large arrays were
    staged as ``.npy`` files: each task memory-maps them, so a worker holds only the pages its tiles read
    (a band's rows of the per-pixel state), not a copy of the whole image's."""

    value: Any  # the dataclass with the staged fields set to None
    paths: tuple[tuple[str, str], ...]  # (field, file)

    def load(self) -> Any:
        """The value with its arrays memory-mapped (read-only)."""
        return dataclasses.replace(self.value, **{k: np.load(f, mmap_mode="r") for k, f in self.paths})


def stage_state(opts: dict[str, Any], folder: Path) -> dict[str, Any]:
    """``opts`` with every dataclass value that holds arrays of at least ``MAP_BYTES`` as a :class:`Mapped`
    (those arrays saved in ``folder``, on storage the workers share): what is broadcast to the workers."""
    out = dict(opts)
    for k, v in opts.items():
        if not dataclasses.is_dataclass(v) or isinstance(v, type):
            continue
        big = [f.name for f in dataclasses.fields(v)
               if isinstance(getattr(v, f.name), np.ndarray) and getattr(v, f.name).nbytes >= MAP_BYTES]
        paths = []
        for name in big:
            f = folder / f"{k}.{name}.npy"
            np.save(f, np.ascontiguousarray(getattr(v, name)), allow_pickle=False)
            paths.append((name, str(f)))
        if paths:
            out[k] = Mapped(dataclasses.replace(v, **{name: None for name in big}), tuple(paths))
    return out


# --- the cluster ------------------------------------------------------------------------------------------
# A LocalCluster's settings (its worker processes get them from their nannies): what only the dashboard shows
# (the workers' statistical profiler, sampling every 10 ms; the event loop's GIL contention monitor) is off,
# and the resource monitors sample less often. Measured idle on 2 workers: 0.148 CPU s per second of wall in
# all with Dask's defaults, 0.088 with these (docs/decisions/distributed.md); on 2 cores shared with the fit.
QUIET_CLUSTER = {"distributed.worker.profile.enabled": False,
                 "distributed.admin.system-monitor.gil.enabled": False,
                 "distributed.admin.system-monitor.interval": "2s",
                 "distributed.worker.memory.monitor-interval": "1s",
                 # the nanny's default environment without MALLOC_TRIM_THRESHOLD_=65536: setting it turns off
                 # glibc's dynamic mmap threshold, so every numpy temporary over 128 KB is a fresh mmap, paged
                 # in and zeroed again: measured, one cbm-rti task took 2x the CPU with it (the same band fitted
                 # in one process: 4.5-6.0 s without, 8.9-11.9 s with; docs/decisions/distributed.md)
                 "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                                                         "OPENBLAS_NUM_THREADS": 1}}


@contextlib.contextmanager
def connect(scheduler: str) -> Iterator[Any]:
    """A ``distributed.Client`` for ``scheduler``: ``local:N`` starts a LocalCluster of N single-threaded
    worker processes on the loopback interface (closed afterwards); anything else is the address of a running
    scheduler (``tcp://host:8786``)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise EnvironmentFailure("dask.distributed", OSError(errno.ENOPKG, "not installed"), action="import",
                                 hint="pip install 'cbm-rig[dask]', then run the command again") from exc
    # Dask's own lifecycle lines (workers starting, closing) are not the user's business at cbm's log level
    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger("distributed").level))
    if scheduler.startswith("local:"):
        n = scheduler.removeprefix("local:")
        if not n.isdigit() or int(n) < 1:
            raise InputError(f"--scheduler: expected local:N with N >= 1 workers, got {scheduler!r}")
        import dask.config

        # loopback only, no dashboard: nothing is served beyond this machine; without the dashboard's
        # monitors (QUIET_CLUSTER), which cost CPU on the fit's own cores
        with dask.config.set(QUIET_CLUSTER), LocalCluster(
                n_workers=int(n), threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                worker_dashboard_address=None) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise EnvironmentFailure(f"scheduler {scheduler}", OSError(errno.ECONNREFUSED, str(exc) or "no answer"),
                                 action="reach", hint="start it or check --scheduler, then run the command again"
                                 ) from exc
    with client:
        yield client


def _value(x: Any) -> Any:
    return x


# --- the model's arrays, written by the tasks ---------------------------------------------------------------
@dataclass(frozen=True)
class ArrayFile:
    """One image-size array of the model, a ``.npy`` file in the model's staging folder (shared storage):
    ``shape[0]`` rows of ``row_bytes`` bytes each from byte ``offset``; tasks write their rows into it."""

    path: str
    offset: int
    dtype: str
    shape: tuple[int, ...]

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.shape[1:], dtype=np.int64)) * np.dtype(self.dtype).itemsize


def create_arrays(folder: Path, layout: dict[str, tuple[np.dtype[Any], tuple[int, ...]]]) -> dict[str, ArrayFile]:
    """The model's per-pixel arrays (``Stitcher.layout``) as ``.npy`` files of their full size in ``folder``
    (sparse until written), named as the model file names them."""
    from cbm.io.modelfile import open_arrays

    maps = open_arrays(folder, layout)
    out = {name: ArrayFile(str(mm.filename), int(mm.offset), mm.dtype.str, tuple(int(v) for v in mm.shape))
           for name, mm in maps.items()}
    del maps
    return out


def write_rows(files: dict[str, ArrayFile], tile: Any, row: int, crop: tuple[int, int]) -> bool:
    """Write ``tile``'s own rows (``crop`` of its window) at image row ``row`` of ``files``, each array as one
    ``pwrite`` of exactly its bytes (no page of a neighbouring band's rows is rewritten: safe for writers on
    several hosts of shared storage). False, writing nothing, when the tile's arrays are not laid out as the
    files (another dtype, say): the caller joins that tile itself."""
    meta, arrs = tile.meta(), tile.arrays()
    shared = set(meta.get("shared_arrays", []))
    own = {k: np.asarray(v) for k, v in arrs.items() if k not in shared}
    if set(own) != set(files) or any(a.dtype.str != files[k].dtype or a.ndim < 2
                                     or a.shape[1:] != files[k].shape[1:] for k, a in own.items()):
        return False
    c0, c1 = crop
    for k, a in own.items():
        f = files[k]
        buf = np.ascontiguousarray(a[c0:c1]).data.cast("B")
        at = f.offset + int(row) * f.row_bytes
        fd = os.open(f.path, os.O_WRONLY)
        try:
            while len(buf):
                n = os.pwrite(fd, buf, at)
                buf, at = buf[n:], at + n
        finally:
            os.close(fd)
    return True


def _fit_tiles(bands: Bands, kind: str, group: tuple[tuple[int, int, tuple[int, int] | None], ...],
               as_image: bool, opts: dict[str, Any], files: dict[str, ArrayFile] | None = None) -> list[Any]:
    """One task: the consecutive bands ``group`` ((a0, a1, core) each: a window of rows and the rows it owns
    within it, None when untiled), their rows read at once, each fitted as the local fit fits a tile (one
    BLAS thread, the model's own parallel steps serial). Per band, in order: its model, or, given the model's
    array ``files``, its rows written there and only its ``meta()`` returned (a model whose arrays do not
    match the files is returned whole)."""
    from threadpoolctl import threadpool_limits

    from cbm import direct_base

    opts = {k: v.load() if isinstance(v, Mapped) else v for k, v in opts.items()}
    first, last = group[0][0], max(a1 for _, a1, _ in group)
    rows = bands.rows(first, last)
    fit = registry.get(kind).fit
    out: list[Any] = []
    # the local fit runs its tiles on pool threads, where nested parallel steps run serially
    was = getattr(direct_base._pool_worker, "active", False)
    direct_base._pool_worker.active = True
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            for a0, a1, core in group:
                t = rows.rows(a0 - first, a1 - first)  # row0 = a0, as a band read alone
                if as_image:
                    t = t.as_image()
                if core is not None:
                    t = dataclasses.replace(t, core=core)
                m = fit(t, **opts)
                written = files is not None and core is not None and write_rows(files, m, a0 + core[0], core)
                out.append(Written(m.meta()) if written else m)
    finally:
        direct_base._pool_worker.active = was
    return out


@dataclass(frozen=True)
class Written:
    """What a task returns for a band whose rows it wrote into the model's files: the band model's meta."""

    meta: dict[str, Any]


# a task fits consecutive bands of up to this many tiles' pixels in all (their windows): one read of their rows
# and one result transfer for several small bands (PTM's 11-row bands of a 24 MP image: 4 per task); a band
# larger than that (CBM's, >= 16 x its context rows) is a task alone
TASK_TILES = 4


def task_groups(windows: list[tuple[int, int, int, int]], width: int, tiled: bool,
                task_pixels: int) -> list[tuple[tuple[int, int, tuple[int, int] | None], ...]]:
    """The plan's bands (``TilePlan.windows``) in consecutive groups, one per task: bands are added to a group
    while its windows' pixels stay within ``task_pixels`` (a band alone may exceed it)."""
    groups: list[list[tuple[int, int, tuple[int, int] | None]]] = []
    size = 0
    for a0, a1, r0, r1 in windows:
        px = (a1 - a0) * int(width)
        if not groups or size + px > task_pixels:
            groups.append([])
            size = 0
        groups[-1].append((a0, a1, (r0 - a0, r1 - a0) if tiled else None))
        size += px
    return [tuple(g) for g in groups]


def fit_distributed(src: Source, kind: str, client: Any, *, components: str = "total",
                    tile_pixels: int | None = None, progress: Callable[[int, int], None] | None = None,
                    scratch: str | os.PathLike[str] | None = None, staged: Path | None = None,
                    **opts: Any) -> Model:
    """Fit model ``kind`` to ``src`` on the cluster of ``client``; the same :class:`~cbm.model.Model` as
    ``cbm.fit.fit_model`` on the whole input.

    Parameters
    ----------
    src : Source
        From :func:`open_source`.
    kind : str
        A registered model name.
    client : distributed.Client
    components : "total"
        Only the default: a separate fit of each component is not distributed.
    tile_pixels : int, optional
        Pixels per tile (default ``cbm.fit.DEFAULT_TILE_PIXELS``): the tiles are those of the local fit.
    progress : callable (done, total), optional
        Called as ``prepare`` reports and as tiles complete (one scale over both).
    scratch : path, optional
        Where the prepared state, and the components of inputs that are not plain ``.lp`` sets, are staged
        (shared storage; removed after the fit).
    staged : path, optional
        The model folder's staging folder (``cbm.io.modelfile.staging_folder`` for the ``--out`` it will be
        saved to, on shared storage): the tasks write the model's per-pixel arrays there, and the returned
        model's arrays are memory maps of those files, which ``save_model(model, out, staged=staged)`` keeps
        in place. Without it they are written to a temporary folder under ``scratch``, removed after the fit
        (the maps stay readable).
    **opts
        Passed to the model's prepare and fit functions.
    """
    from cbm.fit import DEFAULT_TILE_PIXELS, TilePlan, _jsonable, _version

    spec = registry.get(kind)
    if components not in ("total", "separate"):
        raise InputError(f"components: expected 'total' or 'separate', got {components!r}")
    if components == "separate" and spec.input == "image" and src.separated:
        raise InputError("--components separate is not available with --scheduler (fit without it)")
    t0 = time.perf_counter()
    tp = DEFAULT_TILE_PIXELS if tile_pixels is None else int(tile_pixels)
    as_image = spec.input == "image" and src.separated
    h, w, _ = src.shape
    plan = TilePlan.of(spec, opts, (h, w), tp, progress)  # the same tiles as the local fit
    windows = plan.windows
    token = uuid.uuid4().hex[:8]
    try:
        fitted, groups = _fit_on(client, src, spec, kind, plan, opts, tp, as_image, token, scratch, staged)
    except BaseException:
        if staged is not None:  # no model will be saved from it
            shutil.rmtree(staged, ignore_errors=True)
        raise
    seconds = time.perf_counter() - t0
    info = {"fit_seconds": round(seconds, 4),
            "fit_options": {k: _jsonable(v) for k, v in {"components": components, **opts}.items()},
            "cbm_version": _version(), "separated": src.separated,
            "scheduler": {"address": str(client.scheduler.address), "tasks": len(groups), "tiles": len(windows)}}
    return Model(fitted, np.asarray(src.light_dirs, np.float64), src.shape, src.encoding, src.names, info)


def _fit_on(client: Any, src: Source, spec: Any, kind: str, plan: Any, opts: dict[str, Any], tp: int,
            as_image: bool, token: str, scratch: str | os.PathLike[str] | None,
            staged: Path | None) -> tuple[Any, list[Any]]:
    """`fit_distributed`'s work: prepare, stage, run the tasks; (the fitted model, the tasks' groups)."""
    h, w, _ = src.shape
    fit_opts = dict(opts)
    with bands_of(src, scratch) as bands, _staging(scratch) as folder:
        if spec.prepare is not None:  # image-wide parameters, on the client, before any tile
            # a plain .lp: read band by band as the tasks read it (the client never holds the whole stack)
            whole = cast(FitInput, BandedInput(bands)) if isinstance(bands, LpBands) else src.whole()
            fit_opts = dict(spec.prepare(whole, tile_pixels=tp, progress=plan.prepare_progress, **fit_opts))
            del whole
        state = stage_state(fit_opts, folder)
        del fit_opts  # the client keeps the files of the large prepared arrays, not the arrays
        # the state as a task's result, not scattered data: Dask keeps one replica of scattered data (its
        # memory manager drops the others), and a worker lost with it loses it for good; a result is recomputed
        shared = client.submit(_value, state, key=f"cbm-state-{kind}-{token}", pure=False)
        del state
        groups = task_groups(plan.windows, w, plan.tiled, TASK_TILES * tp)
        if staged is None:  # the arrays' files go with the staged state; their maps outlive the folder
            (folder / "model").mkdir()
        fitted = _run_tasks(client, groups, plan, (h, w), folder / "model" if staged is None else Path(staged),
                            lambda i, files: client.submit(
                                _fit_tiles, bands, kind, groups[i], as_image, shared, files,
                                key=f"cbm-tile-{kind}-{token}-{i}", retries=TASK_RETRIES, pure=False))
    return fitted, groups


def _run_tasks(client: Any, groups: list[Any], plan: Any, hw: tuple[int, int], folder: Path,
               submit: Callable[[int, dict[str, ArrayFile] | None], Any]) -> Any:
    """Run the tasks of ``groups`` (``submit(i, files)`` submits group i) and join their bands into the model.

    The model's arrays are laid out by its kind's tiles, so the first tasks (one per worker thread) return
    their bands' models; from the first that arrives the client creates the arrays' files in ``folder`` and
    writes its rows there, then submits the other tasks, which write their rows themselves and return only
    each band's meta. A band that does not match the files (another dtype) comes back whole and is joined at
    the end, as :class:`cbm.fit.Stitcher` joins tiles. The client never holds the model's arrays: the result's
    are memory maps of the files."""
    from distributed import as_completed

    from cbm.fit import Stitcher

    if not plan.tiled:
        [part] = client.gather([submit(0, None)])
        plan.tile_progress(1, 1)
        return part[0]
    starts = np.cumsum([0] + [len(g) for g in groups]).tolist()
    crops = plan.crops
    joined = Stitcher(crops, hw)
    lead = min(len(groups), max(1, sum(client.nthreads().values())))
    first = {}
    futures = []
    for i in range(lead):
        futures.append(submit(i, None))
        first[futures[-1].key] = i
    # each task's result is taken as it completes and its future dropped: workers keep nothing finished
    results = as_completed(futures, with_results=True)
    del futures
    files: dict[str, ArrayFile] | None = None
    held: list[tuple[int, Any]] = []
    done = 0
    for fut, part in results:
        if isinstance(part, BaseException):  # a cancelled task: its exception, not raised by as_completed
            raise part
        g = first.pop(fut.key)
        for j, band in enumerate(part):
            i = starts[g] + j
            if files is None:
                files = create_arrays(folder, joined.layout(band))
                for k in range(lead, len(groups)):
                    f = submit(k, files)
                    first[f.key] = k
                    results.add(f)
                    del f
            if isinstance(band, Written):
                joined.note(i, band.meta)
                continue
            row = plan.windows[i][2]
            if not write_rows(files, band, row, crops[i]):
                held.append((i, band))  # joined below, once every task has written its rows
            joined.note(i, band.meta(), band.arrays())
        done += len(part)
        del fut, part
        plan.tile_progress(done, len(plan.windows))
    assert files is not None
    joined.arrays = {k: np.load(f.path, mmap_mode="r+" if held else "r") for k, f in files.items()}
    for i, band in held:
        joined.add(i, band)
    return joined.result()
