"""The model file: a folder holding ``model.json`` (a versioned header) and one raw ``.npy`` per array, so a
model loads in milliseconds by memory-mapping its coefficient arrays (``np.load(mmap_mode="r")``).

Layout (format ``cbm-model``, version 1; see docs/decisions/model-file.md)::

    MODEL/
      model.json        {"format": "cbm-model", "version": 1, "kind": ..., "shape": [H, W, C],
                         "encoding": "linear"|"srgb", "light_dirs": [[x, y, z], ...], "names": [...],
                         "components": [...], "n_coefficients": ..., "meta": {...}, "info": {...},
                         "arrays": {NAME: {"file": "NAME.npy", "dtype": "float32", "shape": [...]}}}
      coef.npy ...      C-order little-endian .npy (NumPy format 1.0), one per array

Writes are atomic: the folder is built under a temporary name beside the target and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import tokenize
import warnings
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from cbm import models as registry
from cbm.errors import InputError, as_environment_failure
from cbm.io.atomic import make_public
from cbm.io.jsondoc import read_json_object
from cbm.model import Model

FORMAT = "cbm-model"
VERSION = 1
HEADER = "model.json"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def _file_name(name: str, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "array"
    fn, i = f"{base}.npy", 1
    while fn.lower() in used:
        fn, i = f"{base}_{i}.npy", i + 1
    used.add(fn.lower())
    return fn


def open_arrays(folder: Path, layout: dict[str, tuple[Any, tuple[int, ...]]]) -> dict[str, np.memmap]:
    """A model's arrays as new ``.npy`` files of their full size in staging ``folder`` (sparse until written),
    memory-mapped for writing and named as :func:`save_model` names them: name -> (dtype, shape) in
    ``layout``. Arrays of a model that are these maps, whole, are kept in place when it is saved there."""
    used = {HEADER}
    out = {}
    for name, (dt, shape) in layout.items():
        out[name] = np.lib.format.open_memmap(folder / _file_name(name, used), mode="w+",
                                              dtype=np.dtype(dt).newbyteorder("<"), shape=tuple(shape))
    return out


def save_model(model: Model, path: str | os.PathLike[str], *, staged: Path | None = None) -> Path:
    """Write ``model`` as a model folder at ``path`` (replacing an existing model folder there).

    ``staged``: a folder from :func:`staging_folder` for ``path`` whose ``.npy`` files already hold some of
    the model's arrays (a Dask fit's workers wrote their rows there): an array that is such a file, memory-
    mapped whole, is kept in place rather than copied; the header is written last and the folder renamed
    into place, so until then nothing at ``path`` looks like a model. The folder is gone afterwards either way.

    Raises `EnvironmentFailure` naming ``path`` when the disk is full or the folder is not writable (the
    temporary folder is removed; an existing model at ``path`` stays as it was)."""
    try:
        return _save_model(model, path, staged)
    except OSError as exc:
        raise as_environment_failure(path, exc) from exc


def _checked_target(path: str | os.PathLike[str]) -> Path:
    target = Path(path)
    if target.exists() and not (target / HEADER).is_file():
        raise InputError(f"{target}: exists and is not a model folder (no {HEADER}); refusing to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    return target


def staging_folder(path: str | os.PathLike[str]) -> Path:
    """A new, empty temporary folder beside model folder ``path`` (a hidden name), where a model's arrays can
    be written before :func:`save_model` (``staged=``) commits it at ``path``; the caller removes it if the
    model is never saved."""
    try:
        return _new_staging(_checked_target(path))
    except OSError as exc:
        raise as_environment_failure(path, exc) from exc


def _host() -> str:
    import socket

    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname().split(".")[0]) or "host"


def _new_staging(target: Path) -> Path:
    """A staging folder named after its writer (``.NAME.HOST-PID.XXXXXX``), once the stale ones of ``target``
    are removed (:func:`remove_stale_staging`)."""
    remove_stale_staging(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.{_host()}-{os.getpid()}.", dir=target.parent))
    make_public(tmp, directory=True)
    return tmp


def remove_stale_staging(target: Path) -> list[Path]:
    """Remove the staging folders beside model folder ``target`` whose writer, a process of this host, is gone
    (a fit killed by SIGKILL or the OOM killer has no chance to remove its own: at 24 MP a `cbm` model's
    arrays are 10 GB). Folders of other hosts (a cluster's client elsewhere on shared storage) and of
    running processes are kept. Returns those removed."""
    prefix, host = f".{target.name}.", _host()
    gone: list[Path] = []
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return gone
    for p in entries:
        if not p.name.startswith(prefix) or not p.is_dir():
            continue
        writer, _, rand = p.name[len(prefix):].rpartition(".")
        who, _, pid = writer.rpartition("-")
        if who != host or not pid.isdigit() or not rand or _alive(int(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True)
        gone.append(p)
    return gone


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, another user's
        return True
    return True


def _in_place(arr: Any, folder: Path) -> str | None:
    """The file name of ``arr`` in ``folder`` when it is a whole C-order little-endian ``.npy`` there,
    memory-mapped (a view of the whole map, e.g. through ``np.asarray``, counts)."""
    m = arr
    while m is not None and not isinstance(m, np.memmap):
        m = getattr(m, "base", None)
    if (m is None or m.filename is None or not isinstance(arr, np.ndarray) or not arr.flags.c_contiguous
            or arr.shape != m.shape or arr.dtype != m.dtype or arr.dtype.byteorder == ">"
            or arr.__array_interface__["data"][0] != m.__array_interface__["data"][0]):
        return None
    fp = Path(m.filename)
    if fp.parent.resolve() != folder.resolve() or fp.suffix != ".npy":
        return None
    with open(fp, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        offset = f.tell()
    if tuple(shape) != arr.shape or dtype != arr.dtype or fortran or m.offset != offset:
        return None
    m.flush()  # rows the client wrote through the map are in the file before the header is
    return fp.name


def _save_model(model: Model, path: str | os.PathLike[str], staged: Path | None = None) -> Path:
    target = _checked_target(path)
    meta = model.fitted.meta()
    arrays = model.fitted.arrays()
    tmp = _new_staging(target) if staged is None else Path(staged)
    try:
        entries: dict[str, dict[str, Any]] = {}
        used: set[str] = {HEADER} | {q.name.lower() for q in tmp.iterdir()}  # a staged file is never overwritten
        kept = {name: fn for name, arr in arrays.items() if (fn := _in_place(arr, tmp)) is not None}
        for name, arr in arrays.items():
            if name in kept:
                entries[name] = {"file": kept[name], "dtype": arr.dtype.str, "shape": list(arr.shape)}
                continue
            a = np.ascontiguousarray(arr)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            fn = _file_name(name, used)
            np.save(tmp / fn, a, allow_pickle=False)
            entries[name] = {"file": fn, "dtype": a.dtype.str, "shape": list(a.shape)}
        header = {
            "format": FORMAT,
            "version": VERSION,
            "kind": model.kind,
            "shape": list(model.shape),
            "encoding": model.encoding,
            "light_dirs": np.asarray(model.light_dirs, np.float64).tolist(),
            "names": list(model.names),
            "components": meta.get("components", []),
            "n_coefficients": meta.get("n_coefficients"),
            "meta": meta,
            "info": model.info,
            "arrays": entries,
        }
        with open(tmp / HEADER, "w", encoding="utf-8") as f:
            json.dump(header, f, indent=1, default=_json_default, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        for q in tmp.iterdir():  # staged files the model did not keep as they were
            if q.name != HEADER and q.name not in {e["file"] for e in entries.values()}:
                q.unlink()
        old = None
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


MAX_HEADER_BYTES = 64 * 1024 * 1024  # light_dirs of 100 000 lights and generous meta; a bigger one is not ours


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed, checked ``model.json`` of a model folder: every field the loader uses is checked here,
    before any array is opened (shape, arrays' files, dtypes and shapes)."""
    p = Path(path)
    hp = p / HEADER
    if not hp.is_file():
        raise InputError(f"{p}: not a model folder (no {HEADER})")
    header = read_json_object(hp, max_bytes=MAX_HEADER_BYTES)
    if header.get("format") != FORMAT:
        raise InputError(f"{hp}: format is not {FORMAT!r}")
    if not isinstance(header.get("version"), int) or header["version"] > VERSION:
        raise InputError(f"{hp}: version {header.get('version')!r} is newer than this reader ({VERSION})")
    for key in ("kind", "shape", "encoding", "light_dirs", "meta", "arrays"):
        if key not in header:
            raise InputError(f"{hp}: missing field {key!r}")
    shape = header["shape"]
    if (not isinstance(shape, list) or len(shape) != 3 or not all(_count(v) for v in shape)
            or not all(v > 0 for v in shape) or not 1 <= shape[2] <= 4):
        raise InputError(f"{hp}: shape: expected [H, W, C] with H, W > 0 and C in 1..4, got {_short(shape)}")
    if not isinstance(header["meta"], dict):
        raise InputError(f"{hp}: meta: expected an object, got {_short(header['meta'])}")
    arrays = header["arrays"]
    if not isinstance(arrays, dict) or not arrays:
        raise InputError(f"{hp}: arrays: expected an object naming at least one array, got {_short(arrays)}")
    for name, e in arrays.items():
        _check_entry(hp, name, e)
    shared = header["meta"].get("shared_arrays", [])
    per_pixel = [e["shape"][:2] for n, e in arrays.items() if not (isinstance(shared, list) and n in shared)]
    if shape[:2] not in per_pixel:
        raise InputError(f"{hp}: shape: {shape[0]}x{shape[1]} pixels, but no array has that size "
                         f"(arrays: {_short({n: e['shape'] for n, e in arrays.items()})})")
    return header


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _check_entry(hp: Path, name: str, e: Any) -> None:
    where = f"{hp}: arrays.{name}"
    if not isinstance(e, dict) or not {"file", "dtype", "shape"} <= set(e):
        raise InputError(f"{where}: expected {{file, dtype, shape}}, got {_short(e)}")
    f = e["file"]
    win = PureWindowsPath(str(f))
    if (not isinstance(f, str) or not f or f.startswith("/") or win.drive or win.is_absolute()
            or "\\" in f or ".." in PurePosixPath(f).parts or "\0" in f):
        raise InputError(f"{where}.file: expected a relative file name inside the model folder, got {_short(f)}")
    shape = e["shape"]
    if not isinstance(shape, list) or len(shape) > 8 or not all(_count(v) for v in shape):
        raise InputError(f"{where}.shape: expected a list of sizes, got {_short(shape)}")
    try:
        dt = np.dtype(str(e["dtype"])) if isinstance(e["dtype"], str) else None
    except TypeError:
        dt = None
    if dt is None or dt.kind not in "biuf" or dt.hasobject or dt.fields is not None or dt.subdtype is not None:
        raise InputError(f"{where}.dtype: expected a numeric dtype such as '<f4', got {_short(e['dtype'])}")


def _array_file(folder: Path, hp: Path, name: str, e: dict[str, Any]) -> Path:
    """The array's file, confined to the model folder (a symlink that leads out of it is refused)."""
    fp = folder / str(e["file"])
    root = folder.resolve()
    try:
        real = fp.resolve(strict=True)
    except (OSError, RuntimeError):  # missing, or a symlink loop
        raise InputError(f"{fp}: array file of {name!r} missing") from None
    if not real.is_relative_to(root):
        raise InputError(f"{hp}: arrays.{name}.file: {e['file']!r} leads outside the model folder (to {real})")
    if not real.is_file():
        raise InputError(f"{fp}: array file of {name!r} is not a regular file")
    return fp


def _check_npy(fp: Path, name: str, e: dict[str, Any]) -> None:
    """The .npy's own header against model.json and against the file's size, before numpy allocates or
    maps anything: a header claiming 100000 x 100000 pixels in a small file is refused here."""
    want_dtype, want_shape = np.dtype(e["dtype"]), tuple(int(v) for v in e["shape"])
    try:
        with open(fp, "rb") as f, warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy's "created on Python 2" header repair: not a file of ours
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            offset = f.tell()
    except (ValueError, OSError, SyntaxError, EOFError, TypeError, KeyError, RecursionError, UserWarning,
            tokenize.TokenError) as exc:  # numpy parses the header with tokenize and ast.literal_eval
        raise InputError(f"{fp}: not a readable .npy ({type(exc).__name__}: "
                         f"{(str(exc).splitlines() or [''])[0][:120]})") from None
    if tuple(shape) != want_shape or dtype != want_dtype or dtype.str != e["dtype"]:
        raise InputError(f"{fp}: {dtype.str} {list(shape)} but header says {e['dtype']} {e['shape']}")
    if fortran and len(shape) > 1:
        raise InputError(f"{fp}: Fortran-order array; the model file stores C order")
    need = int(np.prod(want_shape, dtype=np.int64)) * want_dtype.itemsize
    have = fp.stat().st_size - offset
    if have != need:
        raise InputError(f"{fp}: {have} bytes of data for {e['dtype']} {e['shape']} ({need} bytes): "
                         "truncated or not this array")


def load_arrays(path: str | os.PathLike[str], header: dict[str, Any],
                mmap: bool = True) -> dict[str, np.ndarray]:
    """The arrays of a model folder (read-only memory maps when ``mmap``), checked against the header
    (:func:`read_header`'s checks, then each file's place, .npy header and size) before any is loaded."""
    p = Path(path)
    hp = p / HEADER
    files = {}
    for name, e in header["arrays"].items():
        _check_entry(hp, name, e)
        fp = _array_file(p, hp, name, e)
        _check_npy(fp, name, e)
        files[name] = fp
    out: dict[str, np.ndarray] = {}
    for name, fp in files.items():
        try:
            out[name] = np.load(fp, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise InputError(f"{fp}: not a readable .npy ({str(exc).splitlines()[0][:120]})") from None
    return out


def load_model(path: str | os.PathLike[str], mmap: bool = True) -> Model:
    """Load a model folder written by :func:`save_model`."""
    header = read_header(path)
    hp = Path(path) / HEADER
    dirs = header["light_dirs"]
    if not isinstance(dirs, list) or not all(
            isinstance(d, list) and len(d) == 3 and all(_finite(v) for v in d) for d in dirs):
        raise InputError(f"{hp}: light_dirs: expected a list of [x, y, z], got {_short(dirs)}")
    names = header.get("names", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(f"{hp}: names: expected a list of strings, got {_short(names)}")
    if header["encoding"] not in ("linear", "srgb"):
        raise InputError(f"{hp}: encoding: expected 'linear' or 'srgb', got {_short(header['encoding'])}")
    info = header.get("info", {})
    if not isinstance(info, dict):
        raise InputError(f"{hp}: info: expected an object, got {_short(info)}")
    arrays = load_arrays(path, header, mmap)
    meta = header["meta"]
    try:
        fitted = registry.load(meta, arrays)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        # the model's own loader met a meta or an array it does not expect: the file's fault, not a bug
        raise InputError(f"{hp}: meta: not a valid {_short(meta.get('kind'))} model "
                         f"({type(exc).__name__}: {str(exc).splitlines()[0][:100] if str(exc) else ''})") from None
    shape = tuple(int(x) for x in header["shape"])
    return Model(fitted, np.asarray(dirs, np.float64).reshape(-1, 3),
                 (shape[0], shape[1], shape[2]), str(header["encoding"]), tuple(names), dict(info))


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
