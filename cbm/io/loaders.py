"""One entry point for every model source: `load_any(path) -> Model`.

- a model folder (``model.json``, `cbm.io.modelfile`),
- a ``.ptm`` (PTM_1.2 RGB/LRGB, uncompressed), or an ``.rti`` (HSH), from RTIBuilder, PTMfitter, Relight or
  ``cbm export``.

A .ptm/.rti holds no colour-encoding field. Files from the RTI tools are fitted to 8-bit sRGB JPEGs, and the
viewers display the polynomial's value as it is, so by default (``encoding="srgb"``) the file's values are
taken as sRGB-encoded: the loaded model renders them decoded to linear (like every other model), and the
returned `Model` has ``encoding="srgb"`` so that ``Model.render()`` gives back exactly what RTIViewer shows.
``encoding="linear"`` takes the values as linear (files written by ``cbm export --encoding linear``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError
from cbm.model import Model
from cbm.models import FittedModel, apply_intensities, check_light_dirs


class DecodedModel:
    """A model whose renders are sRGB-encoded values (a .ptm/.rti from the RTI tools), rendered linear.

    ``render`` = sRGB decoding of the wrapped model's render clipped to [0, 1] (the viewers clamp too).
    """

    def __init__(self, inner: FittedModel):
        self.inner = inner
        self.kind = str(inner.kind)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        from cbm.io.images import srgb_to_linear

        enc = np.clip(self.inner.render(check_light_dirs(light_dirs)), 0.0, 1.0)
        return apply_intensities(srgb_to_linear(enc), intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        return self.inner.arrays()

    def meta(self) -> dict[str, Any]:
        m = dict(self.inner.meta())
        m["params"] = {**dict(m.get("params", {})), "file_encoding": "srgb"}
        return m


def sniff(path: str | os.PathLike[str]) -> str:
    """'model', 'ptm', 'rti' or 'relight' for a path, from its content (extension as a fallback)."""
    p = Path(path)
    if p.is_dir():
        if (p / "model.json").is_file():
            return "model"
        if (p / "info.json").is_file():
            return "relight"
        raise InputError(f"{p}: a folder that is neither a model (model.json) nor a Relight export (info.json)")
    if not p.is_file():
        raise InputError(f"{p}: no such file or folder")
    if p.name == "model.json":
        return "model"
    with open(p, "rb") as f:
        head = f.read(8)
    if head.startswith(b"PTM_"):
        return "ptm"
    if head.startswith(b"#HSH"):
        return "rti"
    ext = p.suffix.lower()
    if ext in (".ptm", ".rti"):
        return ext[1:]
    raise InputError(f"{p}: not a model folder, .ptm or HSH .rti file (starts with {head!r})")


def load_any(path: str | os.PathLike[str], *, encoding: str | None = None) -> Model:
    """Load a model folder, a .ptm or an .rti as a `Model` (``.fitted`` is the `FittedModel`).

    encoding : for .ptm/.rti only: "srgb" (default; what RTI tools write) or "linear".
    """
    kind = sniff(path)
    p = Path(path)
    if kind == "model":
        from cbm.io.modelfile import load_model

        return load_model(p.parent if p.name == "model.json" else p)
    if kind == "relight":
        raise InputError(f"{p}: Relight folders are written by `cbm export --format relight`, not read back")
    enc = "srgb" if encoding is None else encoding
    if enc not in ("srgb", "linear"):
        raise InputError(f"encoding must be 'srgb' or 'linear', got {enc!r}")
    fitted: FittedModel
    if kind == "ptm":
        from cbm.io.ptm import model_from_ptm, read_ptm

        fitted = model_from_ptm(read_ptm(p), str(p))
    else:
        from cbm.io.rti import model_from_rti, read_rti

        fitted = model_from_rti(read_rti(p), str(p))
    coef = fitted.arrays()["coef"]
    shape = (int(coef.shape[0]), int(coef.shape[1]), 3)
    if enc == "srgb":
        fitted = DecodedModel(fitted)
    info = {"source": str(p), "format": kind, "file_encoding": enc}
    return Model(fitted, np.zeros((0, 3)), shape, enc, (), info)
