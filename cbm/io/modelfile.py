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
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cbm import models as registry
from cbm.errors import InputError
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


def save_model(model: Model, path: str | os.PathLike[str]) -> Path:
    """Write ``model`` as a model folder at ``path`` (replacing an existing model folder there)."""
    target = Path(path)
    if target.exists() and not (target / HEADER).is_file():
        raise InputError(f"{target}: exists and is not a model folder (no {HEADER}); refusing to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    meta = model.fitted.meta()
    arrays = model.fitted.arrays()
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    make_public(tmp, directory=True)
    try:
        entries: dict[str, dict[str, Any]] = {}
        used: set[str] = {HEADER}
        for name, arr in arrays.items():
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


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed, checked ``model.json`` of a model folder."""
    p = Path(path)
    hp = p / HEADER
    if not hp.is_file():
        raise InputError(f"{p}: not a model folder (no {HEADER})")
    header = read_json_object(hp)
    if header.get("format") != FORMAT:
        raise InputError(f"{hp}: format is not {FORMAT!r}")
    if not isinstance(header.get("version"), int) or header["version"] > VERSION:
        raise InputError(f"{hp}: version {header.get('version')!r} is newer than this reader ({VERSION})")
    for key in ("kind", "shape", "encoding", "light_dirs", "meta", "arrays"):
        if key not in header:
            raise InputError(f"{hp}: missing field {key!r}")
    return header


def load_arrays(path: str | os.PathLike[str], header: dict[str, Any],
                mmap: bool = True) -> dict[str, np.ndarray]:
    """The arrays of a model folder (read-only memory maps when ``mmap``), checked against the header."""
    p = Path(path)
    out: dict[str, np.ndarray] = {}
    for name, e in header["arrays"].items():
        fp = p / str(e["file"])
        if not fp.is_file():
            raise InputError(f"{fp}: array file of {name!r} missing")
        try:
            a = np.load(fp, mmap_mode="r" if mmap else None, allow_pickle=False)
        except ValueError as exc:
            raise InputError(f"{fp}: not a readable .npy ({exc})") from None
        if list(a.shape) != list(e["shape"]) or a.dtype.str != e["dtype"]:
            raise InputError(f"{fp}: {a.dtype.str} {list(a.shape)} but header says {e['dtype']} {e['shape']}")
        out[name] = a
    return out


def load_model(path: str | os.PathLike[str], mmap: bool = True) -> Model:
    """Load a model folder written by :func:`save_model`."""
    header = read_header(path)
    arrays = load_arrays(path, header, mmap)
    meta = header["meta"]
    fitted = registry.load(meta, arrays)
    shape = tuple(int(x) for x in header["shape"])
    if len(shape) != 3:
        raise InputError(f"{path}/{HEADER}: shape must be [H, W, C], got {header['shape']}")
    return Model(fitted, np.asarray(header["light_dirs"], np.float64).reshape(-1, 3),
                 (shape[0], shape[1], shape[2]), str(header["encoding"]),
                 tuple(str(n) for n in header.get("names", [])), dict(header.get("info", {})))
