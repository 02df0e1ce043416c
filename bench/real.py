"""Relighting models on real captures that this project did not make, at held-out lights.

    .venv/bin/python bench/real.py [--data DIR] [--items 2,4] [--models ptm,hsh3,ptm:linear,default]
                                   [--scale 0.5] [--no-maps]

Datasets are read from a cache folder that git never commits: ``--data``, else ``$CBM_DATA``, else
``~/.cache/cbm-rig/datasets`` (README "Real captures" says how to fill it). Absent datasets are skipped with
one line each; with none present the script prints one line and exits 0, so CI stays green without them.

- ``RealRTI/itemN/`` (github Univr-RTI/RealRTI: ``dirs.lp`` + 8-bit sRGB JPEGs): development items 2, 4, 5,
  6, 8, 10 only. The other items are reserved for independent evaluation: they are refused unless
  ``--reserved`` is given (never used for tuning). Split: light i (0-based, ``dirs.lp`` order) is held out
  when ``i % 6 == 3``. A listed image that is missing from the folder is reported in one line and left out.
  Score: PSNR (of the RMSE over every held-out pixel, channel and light, 8-bit: how relight-cli's numbers
  were measured; ``psnr_per_image`` is the mean of each image's PSNR) and SSIM of the 8-bit sRGB renders
  against the held-out JPEGs. relight-cli's PTM/HSH/RBF numbers on the same split (issue 15) are reference
  columns, and ``ptm``/``hsh3`` are printed as differences to relight-cli's PTM and HSH.
- ``DiLiGenT/<object>PNG/`` (``filenames.txt`` or ``*.png``, ``light_directions.txt``,
  ``light_intensities.txt``, ``mask.png``; linear 16-bit): every 8th light held out (``i % 8 == 7``);
  RMSE (x255) inside the mask, of images divided by their light's intensity.

Models: names from ``cbm.models`` (``ptm``, ``hsh3``, ``rbf``, ``cbm-rti``, ``auto``...); ``KIND:linear``
or ``KIND:encoded`` for a baseline fitted in that space (``cbm.fitspace``; default: encoded for sRGB
inputs); ``KIND+relight`` for a PTM/HSH whose coefficients then go through relight-cli's lossy plane
storage and whose renders are truncated to 8 bits as relight-cli's are (a diagnostic of the reference
numbers: it reproduces relight-cli's to 0.01 dB, docs/decisions/real-captures.md); ``KIND@linear`` for a
model fitted to the 8-bit values taken as linear (no sRGB decoding: ``--response`` shows when a capture's
files hold linear values);
``default``: whatever ``cbm fit`` without ``--model`` does, run through the CLI itself on an .lp of the fit
images. Decoded captures are cached as .npy beside the dataset (``.npy-cache/``).

``--response`` adds the response study (:func:`response_study`, bench/out/real_response.csv).

Writes bench/out/real.csv and, per item, bench/out/real_<dataset>_<item>.png (mean |error| over the held-out
lights per model, the study in docs/decisions/real-captures.md).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbm.colour import luminance_or_mean
from cbm.data import FitInput, make_fit_input
from cbm.errors import InputError
from cbm.evaluate import psnr, ssim
from cbm.io.benchreport import write_csv

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
DEV_ITEMS = (2, 4, 5, 6, 8, 10)
# relight-cli (cnr-isti-vclab/relight, -I srgb; -b ptm -p 18, -b hsh -p 27, -b rbf -p 9) on the RealRTI split
# above, PSNR dB, as measured in issue 15
RELIGHT = {2: (29.32, 36.89, 27.40), 4: (18.43, 19.92, 22.96), 5: (30.46, 32.88, 27.13),
           6: (31.90, 39.95, 27.48), 8: (25.91, 31.35, 24.86), 10: (16.95, 19.08, 19.65)}
DEFAULT_MODELS = ("ptm", "ptm-lrgb", "hsh2", "hsh3", "rbf", "ptm:linear", "hsh3:linear", "rbf:linear", "cbm-rti",
                  "cbm-rti-res", "auto", "cbm-logistic", "cbm-paper-class", "cbm-paper-interp", "default")
SATURATION = 0.998  # as cbm.io.inputs: saturated integer samples are marked invalid
REALRTI_EVERY, REALRTI_HELD = 6, 3
DILIGENT_EVERY, DILIGENT_HELD = 8, 7


def data_root(arg: str | None) -> Path:
    """The dataset cache: ``--data``, ``$CBM_DATA`` or ``~/.cache/cbm-rig/datasets``."""
    if arg:
        return Path(arg).expanduser()
    env = os.environ.get("CBM_DATA")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "cbm-rig" / "datasets"


@dataclass(frozen=True)
class Capture:
    """One real capture: images as stored, in ``dirs.lp``/file order, with what is needed to score it.

    images : (N, H, W, C) uint8 (sRGB) or uint16 (linear); light_dirs : (N, 3); index : (N,) the position of
    each image in the light file (the split is defined on it, so a missing image does not shift it);
    intensities : (N, 3) or None; mask : (H, W) bool or None (pixels scored).
    """

    dataset: str
    item: str
    images: np.ndarray
    light_dirs: np.ndarray
    names: tuple[str, ...]
    index: np.ndarray
    encoding: str
    paths: tuple[Path, ...]
    intensities: np.ndarray | None = None
    mask: np.ndarray | None = None

    def held_out(self, every: int, offset: int) -> np.ndarray:
        """Boolean (N,): held-out lights (``index % every == offset``)."""
        return (self.index % every) == offset


def _cached_stack(paths: list[Path], cache: Path) -> np.ndarray:
    """The images as stored (uint8/uint16), decoded once and kept as .npy (rebuilt when a file is newer)."""
    from cbm.io.images import read_image

    newest = max(p.stat().st_mtime for p in paths)
    if cache.is_file() and cache.stat().st_mtime >= newest:
        a = np.load(cache, allow_pickle=False)
        if a.shape[0] == len(paths):
            return a
    stack = np.stack([read_image(p) for p in paths])
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp.npy")
    np.save(tmp, stack, allow_pickle=False)
    os.replace(tmp, cache)
    return stack


def realrti_item_number(name: str) -> int | None:
    """3 for "item3", else None."""
    return int(name[4:]) if name.startswith("item") and name[4:].isdigit() else None


def read_realrti_item(folder: Path, *, reserved: bool = False,
                      log: Callable[[str], None] = print) -> Capture:
    """A RealRTI item folder (``dirs.lp`` + JPEGs). Refuses the reserved items unless ``reserved``; a listed
    image missing from the folder is logged in one line and left out (the others keep their index)."""
    from cbm.io.lp import read_lp

    num = realrti_item_number(folder.name)
    if num is not None and num not in DEV_ITEMS and not reserved:
        raise InputError(f"{folder}: RealRTI item{num} is reserved for independent evaluation "
                         f"(development items: {', '.join(map(str, DEV_ITEMS))}); not read")
    lp = read_lp(folder / "dirs.lp", intensities=False)
    keep = [i for i, p in enumerate(lp.paths) if p.is_file()]
    for i, p in enumerate(lp.paths):
        if not p.is_file():
            log(f"{folder.name}: {lp.names[i]} is listed in dirs.lp (light {i}) but missing; left out")
    if len(keep) < 2:
        raise InputError(f"{folder}: fewer than 2 of the images listed in dirs.lp exist")
    paths = [lp.paths[i] for i in keep]
    stack = _cached_stack(paths, folder.parent / ".npy-cache" / f"{folder.name}.npy")
    return Capture("RealRTI", folder.name, stack, lp.directions[keep], tuple(lp.names[i] for i in keep),
                   np.array(keep), "srgb" if stack.dtype == np.uint8 else "linear", tuple(paths))


def _rows(path: Path) -> list[list[float]]:
    return [[float(t) for t in line.replace(",", " ").split()] for line in path.read_text().splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def read_diligent_object(folder: Path) -> Capture:
    """A DiLiGenT object folder: 16-bit linear PNGs, light_directions.txt, light_intensities.txt, mask.png."""
    from cbm.io.images import read_image
    from cbm.io.lp import read_intensities

    names_file = folder / "filenames.txt"
    if names_file.is_file():
        names = [s.strip() for s in names_file.read_text().splitlines() if s.strip()]
    else:
        names = sorted(p.name for p in folder.glob("*.png") if p.name != "mask.png" and "normal" not in p.name.lower())
    dirs = np.array(_rows(folder / "light_directions.txt"), np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 3 or len(dirs) != len(names):
        raise InputError(f"{folder}/light_directions.txt: expected {len(names)} rows of 'x y z', "
                         f"got shape {dirs.shape}")
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    inten = read_intensities(folder / "light_intensities.txt", len(names))
    paths = [folder / n for n in names]
    stack = _cached_stack(paths, folder.parent / ".npy-cache" / f"{folder.name}.npy")
    m = read_image(folder / "mask.png")
    mask = np.asarray((m.reshape(m.shape[0], m.shape[1], -1) > 0).any(axis=-1), bool)
    return Capture("DiLiGenT", folder.name, stack, dirs, tuple(names), np.arange(len(names)), "linear",
                   tuple(paths), inten, mask)


def fit_input(cap: Capture, sel: np.ndarray, *, as_linear: bool = False) -> FitInput:
    """The FitInput ``cbm fit`` would read from an .lp of the selected images (see cbm.io.inputs): linear
    float32, saturated samples invalid, divided by the light intensities when there are any.

    as_linear : take 8-bit values as linear (no sRGB decoding; the FitInput says "linear"), for captures whose
    JPEGs hold radiometrically linear values (see :func:`response_study`).
    """
    from cbm.io.images import srgb_to_linear, to_float
    from cbm.io.lp import apply_intensities

    raw = cap.images[sel]
    f = to_float(raw)
    valid = np.asarray(~(f >= SATURATION).any(axis=-1), bool)
    decode = cap.encoding == "srgb" and not as_linear
    lin = srgb_to_linear(f) if decode else f
    inten = None if cap.intensities is None else cap.intensities[sel]
    return make_fit_input(cap.light_dirs[sel], apply_intensities(lin, inten), None, valid,
                          "srgb" if decode else "linear", [cap.names[i] for i in np.flatnonzero(sel)])


def downscale(cap: Capture, scale: float) -> Capture:
    """A box-filtered smaller copy (for quick runs while developing)."""
    if scale >= 1.0:
        return cap
    k = max(1, int(round(1.0 / scale)))
    n, h, w, c = cap.images.shape
    hh, ww = h // k, w // k
    img = cap.images[:, :hh * k, :ww * k].astype(np.float64).reshape(n, hh, k, ww, k, c).mean(axis=(2, 4))
    mask = None if cap.mask is None else cap.mask[:hh * k:k, :ww * k:k]
    small = np.round(img).astype(cap.images.dtype)
    return Capture(cap.dataset, cap.item, small, cap.light_dirs, cap.names, cap.index, cap.encoding, (),
                   cap.intensities, mask)


def parse_model(name: str) -> tuple[str, dict[str, Any]]:
    """"ptm:linear" -> ("ptm", {"space": "linear"}); "hsh3" -> ("hsh3", {}); a "+relight" suffix (stored as
    relight-cli stores it, :func:`relight_storage`; PTM and HSH only) is not part of the kind."""
    name, _, stored = name.partition("+")
    if stored and (stored != "relight" or not name.startswith(("ptm", "hsh"))):
        raise InputError(f"--models: {name}+{stored}: only ptm/hsh models take the '+relight' suffix")
    kind, _, space = name.partition("@")[0].partition(":")
    if space and space not in ("linear", "encoded"):
        raise InputError(f"--models: {name!r}: the space after ':' must be 'linear' or 'encoded'")
    return kind, ({"space": space} if space else {})


RELIGHT_QUANTILE = 0.995  # relight-cli's rangeQuantile: each plane's byte range spans this central quantile


def relight_storage(model: Any, quality: int = 95) -> Any:
    """The same PTM/HSH after relight-cli's storage of its coefficient planes: each plane (term x channel)
    clamped to its central 99.5% quantile range over the pixels, quantized to 8 bits (truncated), written as JPEG
    (quality 95, YCbCr 4:4:4, three planes per image) and read back. A diagnostic: how much of relight-cli's
    score is the file, not the fit."""
    from dataclasses import replace

    from cbm.io.images import read_image
    from cbm.io.relight import write_jpeg

    fitted = model.fitted
    coef = np.asarray(fitted.coef, np.float64)  # (H, W, K, C)
    h, w, k, c = coef.shape
    planes = coef.reshape(h, w, k * c)
    lo = np.quantile(planes.reshape(-1, k * c), (1 - RELIGHT_QUANTILE) / 2, axis=0)
    hi = np.quantile(planes.reshape(-1, k * c), (1 + RELIGHT_QUANTILE) / 2, axis=0)
    hi = np.maximum(hi, lo + 1e-6)
    # floor, not round: relight-cli's Material::Plane::quantize casts with (int) (bench/relight_cli.py)
    q = np.floor((np.clip(planes, lo, hi) - lo) / (hi - lo) * 255).astype(np.uint8)
    back = np.empty_like(planes)
    with tempfile.TemporaryDirectory() as td:
        for j in range(0, k * c, 3):
            tile = np.zeros((h, w, 3), np.uint8)
            tile[:, :, : min(3, k * c - j)] = q[:, :, j:j + 3]
            path = Path(td) / f"plane_{j // 3}.jpg"
            write_jpeg(path, tile, quality)
            got = read_image(path)[:, :, : min(3, k * c - j)].astype(np.float64)
            back[:, :, j:j + 3] = got / 255 * (hi[j:j + 3] - lo[j:j + 3]) + lo[j:j + 3]
    stored = replace(fitted, coef=back.reshape(h, w, k, c).astype(np.float32))
    return replace(model, fitted=stored)


def _fit_default(cap: Capture, sel: np.ndarray) -> Any:
    """`cbm fit` without --model, through the CLI on an .lp of the fit images (it follows the CLI's default)."""
    from cbm.cli import main as cbm_main
    from cbm.io.lp import write_lp
    from cbm.io.modelfile import load_model

    if not cap.paths:
        raise InputError("default: runs on the files as stored (the CLI reads them); not with --scale")
    idx = np.flatnonzero(sel)
    with tempfile.TemporaryDirectory() as td:
        lp = Path(td) / "fit.lp"
        write_lp(lp, [str(cap.paths[i].resolve()) for i in idx], cap.light_dirs[idx])
        if cap.intensities is not None:
            np.savetxt(Path(td) / "light_intensities.txt", cap.intensities[idx])
        out = Path(td) / "model"
        with contextlib.redirect_stdout(io.StringIO()):  # the CLI prints the model path
            rc = cbm_main(["fit", str(lp), "--out", str(out), "--no-progress"])
        if rc != 0:
            raise InputError(f"default: cbm fit exited {rc}")
        return load_model(out, mmap=False)


def fit_one(name: str, cap: Capture, sel: np.ndarray) -> tuple[Any, float, float]:
    """(Model, fit seconds, fit CPU seconds of this process, every thread) for a model name of ``--models``."""
    from cbm.fit import fit_model

    t0, c0 = time.perf_counter(), time.process_time()
    base, _, stored = name.partition("+")
    base, _, inp_as = base.partition("@")
    if inp_as not in ("", "linear"):
        raise InputError(f"--models: {name!r}: the input after '@' can only be 'linear'")
    if base == "default":
        if inp_as:
            raise InputError("--models: 'default' runs the CLI on the files as stored; no '@linear'")
        model = _fit_default(cap, sel)
    else:
        kind, opts = parse_model(base)
        model = fit_model(fit_input(cap, sel, as_linear=bool(inp_as)), kind, **opts)
    if stored == "relight":
        model = relight_storage(model)
    return model, time.perf_counter() - t0, time.process_time() - c0


def choice_words(model: Any) -> str:
    """A validated model's shares of the image (and the CBM variant's response); '' for other models."""
    f = getattr(model, "fitted", None)
    won = getattr(f, "won", None)
    if won is None:
        return ""
    resp = {"stored-as-linear": " (CBM: stored as linear)", "srgb-decoded": " (CBM: sRGB-decoded)"}.get(
        str(getattr(f, "params", {}).get("response")), "")
    return ", ".join(f"{k} {100 * v:.0f}%" for k, v in won().items()) + resp


def stored_truth(cap: Capture, held: np.ndarray) -> np.ndarray:
    """Held-out images in the units scored: 8-bit sRGB values / 255, or linear / intensity."""
    from cbm.io.images import to_float

    f = to_float(cap.images[held]).astype(np.float32)
    if cap.intensities is not None:
        f = f / cap.intensities[held][:, None, None, :].astype(np.float32)
    return f


LEVELS = (("dark", 0.0, 0.15), ("mid", 0.15, 0.75), ("bright", 0.75, 1.01))  # stored luma of the truth


def error_by_level(pred: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """RMSE x255 over the held-out samples whose true stored luma is dark (shadows), mid or bright
    (highlights), and the share of all squared error that falls in each class: where a model loses."""
    luma = luminance_or_mean(truth)
    d2 = ((pred - truth) ** 2).mean(axis=-1)
    total = float(d2.sum()) or 1.0
    out: dict[str, float | None] = {}
    for name, lo, hi in LEVELS:
        m = (luma >= lo) & (luma < hi)
        out[f"rmse8_{name}"] = float(np.sqrt(d2[m].mean()) * 255) if m.any() else None
        out[f"share_{name}"] = float(d2[m].sum() / total)
    return out


def score(cap: Capture, model: Any, held: np.ndarray, *, truncate: bool = False
          ) -> tuple[dict[str, Any], np.ndarray]:
    """Metrics of one model's held-out renders, and its mean |error| map (H, W). ``truncate``: 8-bit renders
    truncated instead of rounded, as relight-cli's ``Rti::render`` writes them (the ``+relight`` models)."""
    truth = stored_truth(cap, held)
    out: dict[str, Any]
    pred = np.asarray(model.render(cap.light_dirs[held]), np.float32)
    if cap.encoding == "srgb":  # what an 8-bit render file holds (cbm.render.to_file_array)
        levels = np.clip(pred, 0.0, 1.0) * 255.0
        pred = ((np.floor(levels) if truncate else np.round(levels)) / 255.0).astype(np.float32)
        per = [psnr(float(np.sqrt(np.mean((p - t) ** 2)))) for p, t in zip(pred, truth, strict=True)]
        r = float(np.sqrt(np.mean((pred - truth) ** 2)))
        out = {"psnr": psnr(r), "ssim": ssim(pred, truth), "rmse8": r * 255, "psnr_per_image": float(np.mean(per))}
        out.update(error_by_level(pred, truth))
    else:
        m = np.ones(truth.shape[1:3], bool) if cap.mask is None else cap.mask
        d2 = ((pred - truth) ** 2)[:, m]
        out = {"rmse8": float(np.sqrt(d2.mean()) * 255), "ssim": ssim(pred * m[..., None], truth * m[..., None])}
    err = np.abs(pred - truth).mean(axis=(0, 3))
    return out, err


def run_capture(cap: Capture, names: list[str], every: int, offset: int,
                log: Callable[[str], None] = print) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """Every model on one capture: CSV rows and error maps."""
    held = cap.held_out(every, offset)
    sel = ~held
    rows: list[dict[str, Any]] = []
    maps: dict[str, np.ndarray] = {}
    for name in names:
        try:
            model, fit_s, fit_cpu = fit_one(name, cap, sel)
        except InputError as exc:
            log(f"{cap.item} {name}: {exc}")
            continue
        res, err = score(cap, model, held, truncate=name.endswith("+relight"))
        maps[name] = err
        row: dict[str, Any] = {"dataset": cap.dataset, "item": cap.item, "model": name, "kind": model.kind,
                               "space": model.meta.get("params", {}).get("space", ""),
                               "encoding": cap.encoding, "fit_lights": int(sel.sum()),
                               "held_lights": int(held.sum()), "size": "x".join(map(str, cap.images.shape[1:3])),
                               "fit_s": round(fit_s, 3), "fit_cpu_s": round(fit_cpu, 3),
                               "choice": choice_words(model), **res}
        num = realrti_item_number(cap.item)
        if cap.dataset == "RealRTI" and num in RELIGHT:
            ref = RELIGHT[num]
            row.update(relight_ptm=ref[0], relight_hsh=ref[1], relight_rbf=ref[2], relight_best=max(ref))
            row["delta_best"] = res["psnr"] - max(ref)
            if name.partition(":")[0].partition("+")[0] == "ptm":
                row["delta_relight"] = res["psnr"] - ref[0]
            elif name.partition(":")[0].partition("+")[0] == "hsh3":
                row["delta_relight"] = res["psnr"] - ref[1]
        rows.append(row)
        log(f"  {cap.item:8s} {name:14s} " + (f"PSNR {res['psnr']:6.2f} dB  SSIM {res['ssim']:.4f}"
                                               if "psnr" in res else f"RMSE {res['rmse8']:7.3f}")
            + f"  ({fit_s:.1f} s, {fit_cpu:.1f} CPU s)" + (f"  {row['choice']}" if row["choice"] else ""))
    return rows, maps


def write_maps(cap: Capture, maps: dict[str, np.ndarray], path: Path) -> Path:
    """One panel per model: mean |error| over the held-out lights (8-bit units), common colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(maps)
    cols = min(4, len(names))
    nrows = -(-len(names) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.2 * cols, 3.2 * nrows), squeeze=False)
    top = max(float(np.percentile(m, 99)) for m in maps.values()) * 255 or 1.0
    for ax, name in zip(axes.ravel(), names, strict=False):
        im = ax.imshow(maps[name] * 255, cmap="magma", vmin=0, vmax=top)
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="mean |error| (8-bit)")
    fig.suptitle(f"{cap.dataset} {cap.item}: held-out error")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def table(rows: list[dict[str, Any]], names: list[str]) -> str:
    """The printed summary: one line per item, PSNR (RealRTI) or RMSE x255 (DiLiGenT) per model."""
    lines = []
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        sub = [r for r in rows if r["dataset"] == ds]
        metric = "psnr" if ds == "RealRTI" else "rmse8"
        shown = [n for n in names if any(r["model"] == n for r in sub)]
        ref = ["rl-PTM", "rl-HSH", "rl-RBF", "ptm-rlPTM", "hsh3-rlHSH"] if ds == "RealRTI" else []
        lines.append(f"{ds} ({'PSNR dB, 8-bit sRGB' if metric == 'psnr' else 'RMSE x255 in the mask, linear'})")
        wd = max([12, *(len(n) + 1 for n in shown + ref)])
        lines.append(f"{'item':8s}" + "".join(f"{n:>{wd}s}" for n in shown + ref))
        items = list(dict.fromkeys(r["item"] for r in sub))
        for item in items:
            by = {r["model"]: r for r in sub if r["item"] == item}
            cells = [f"{by[n][metric]:{wd}.2f}" if n in by else " " * wd for n in shown]
            num = realrti_item_number(item)
            if ds == "RealRTI" and num in RELIGHT:
                cells += [f"{v:{wd}.2f}" for v in RELIGHT[num]]
                for n in ("ptm", "hsh3"):
                    cells.append(f"{by[n]['delta_relight']:+{wd}.2f}" if n in by else " " * wd)
            lines.append(f"{item:8s}" + "".join(cells))
        if len(items) > 1:
            mean = [np.mean([r[metric] for r in sub if r["model"] == n]) for n in shown]
            cells = [f"{v:{wd}.2f}" for v in mean]
            if ds == "RealRTI" and all(realrti_item_number(i) in RELIGHT for i in items):
                refs = np.array([RELIGHT[realrti_item_number(i) or 0] for i in items])
                cells += [f"{v:{wd}.2f}" for v in refs.mean(axis=0)]
            lines.append(f"{'mean':8s}" + "".join(cells))
        lines.append("")
    return "\n".join(lines)


def find_captures(root: Path, items: list[str] | None, reserved: bool,
                  log: Callable[[str], None]) -> list[tuple[Capture, int, int]]:
    """The captures present under ``root``, each with its split (every, offset)."""
    out: list[tuple[Capture, int, int]] = []
    rti = root / "RealRTI"
    if rti.is_dir():
        wanted = items or [f"item{i}" for i in DEV_ITEMS]
        for name in wanted:
            folder = rti / name
            num = realrti_item_number(name)
            if num is not None and num not in DEV_ITEMS and not reserved:
                raise InputError(f"--items: RealRTI {name} is reserved for independent evaluation "
                                 f"(development items: {', '.join(map(str, DEV_ITEMS))})")
            if not (folder / "dirs.lp").is_file():
                log(f"RealRTI {name}: not in {rti}; skipped")
                continue
            out.append((read_realrti_item(folder, reserved=reserved, log=log), REALRTI_EVERY, REALRTI_HELD))
    dil = root / "DiLiGenT"
    if dil.is_dir():
        for folder in sorted(p for p in dil.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if folder.name.lower().startswith(("cat", "ball")):
                continue  # the DiLiGenT set: objects other than cat and ball
            if items and folder.name not in items:
                continue
            if (folder / "light_directions.txt").is_file():
                out.append((read_diligent_object(folder), DILIGENT_EVERY, DILIGENT_HELD))
    return out


RESPONSES: tuple[float | str, ...] = (1.0, 1.6, "srgb", 2.2, 3.0)


def response_study(cap: Capture, every: int, offset: int, lit: float = 0.06) -> dict[str, float]:
    """Which response makes a capture's stored values behave like radiance: for each candidate (stored value
    ``v`` -> ``v ** g``, or the sRGB decoding), a Lambertian term plus a constant (``b . l + c`` per pixel and
    channel, fitted on the lit samples, stored value > ``lit``) is fitted at the fit lights and scored (PSNR,
    8-bit stored values) at the held-out ones. The physics of CBM assumes the decoded values are radiance;
    where g = 1 wins by dB, the files hold (nearly) linear values and sRGB decoding bends the cosine law."""
    from cbm.io.images import linear_to_srgb, srgb_to_linear, to_float

    held = cap.held_out(every, offset)
    v = to_float(cap.images).astype(np.float32)
    lf, lh = cap.light_dirs[~held], cap.light_dirs[held]
    a, ah = np.c_[lf, np.ones(len(lf))], np.c_[lh, np.ones(len(lh))]
    w = (v[~held].reshape(len(lf), -1) > lit).astype(np.float64)
    ata = np.einsum("nk,np,nl->pkl", a, w, a) + 1e-6 * np.eye(4)
    out: dict[str, float] = {}
    for g in RESPONSES:
        x = srgb_to_linear(v[~held]) if g == "srgb" else np.power(v[~held], float(g))
        atb = np.einsum("nk,np,np->pk", a, w, x.reshape(len(lf), -1))
        c = np.linalg.solve(ata, atb[..., None])[..., 0]
        pred = np.clip(ah @ c.T, 0.0, 1.0).reshape(v[held].shape)
        back = linear_to_srgb(pred) if g == "srgb" else np.power(pred, 1.0 / float(g))
        r = float(np.sqrt(np.mean((np.round(back * 255) / 255 - v[held]) ** 2)))
        out[f"lambert_g{g}"] = psnr(r)
    return out


def measure_relight(cap: Capture, every: int, offset: int) -> None:
    """Replace the item's reference numbers (``RELIGHT``) by relight-cli's, measured now on the same split."""
    if str(ROOT) not in sys.path:  # run as a script: bench/ is on the path, the repository root is not
        sys.path.insert(0, str(ROOT))
    from bench import relight_cli

    num = realrti_item_number(cap.item)
    if num is None or not cap.paths:
        raise InputError(f"--relight-cli: {cap.item}: runs on the files as stored (not with --scale)")
    ref = [relight_cli.heldout(cap, b, every, offset)["psnr"] for b in ("ptm", "hsh", "rbf")]
    RELIGHT[num] = (ref[0], ref[1], ref[2])
    print(f"  {cap.item:8s} relight-cli (measured now): PTM {ref[0]:.2f}  HSH {ref[1]:.2f}  RBF {ref[2]:.2f} dB")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", help="dataset cache (default $CBM_DATA or ~/.cache/cbm-rig/datasets)")
    ap.add_argument("--items", help="comma-separated items/objects (default: every development item)")
    ap.add_argument("--models", default=",".join(DEFAULT_MODELS), help="comma-separated model names")
    ap.add_argument("--scale", type=float, default=1.0, help="downscale factor for quick runs (0 < s <= 1)")
    ap.add_argument("--reserved", action="store_true", help=argparse.SUPPRESS)  # independent evaluation only
    ap.add_argument("--no-maps", action="store_true", help="do not write the error-map PNGs")
    ap.add_argument("--response", action="store_true",
                    help="also the response study (Lambertian fit per response curve; bench/out/real_response.csv)")
    ap.add_argument("--out", default=str(OUT), help="output folder (default bench/out)")
    ap.add_argument("--relight-cli", action="store_true",
                    help="measure relight-cli's PTM/HSH/RBF on the same split in this run (bench/relight_cli.py) "
                         "and use them as the reference columns instead of issue 15's quoted numbers")
    args = ap.parse_args(argv)
    try:
        if not 0 < args.scale <= 1:
            raise InputError(f"--scale: expected 0 < s <= 1, got {args.scale}")
        names = [n.strip() for n in args.models.split(",") if n.strip()]
        from cbm import models

        for n in names:
            if n.partition("+")[0] != "default":
                models.get(parse_model(n)[0])
        root = data_root(args.data)
        items = [s.strip() for s in args.items.split(",")] if args.items else None
        if not root.is_dir():
            print(f"bench/real.py: no dataset cache at {root} (see README 'Real captures'); skipped")
            return 0
        caps = find_captures(root, items, args.reserved, print)
    except InputError as exc:
        print(f"bench/real.py: {exc}", file=sys.stderr)
        return 2
    if not caps:
        print(f"bench/real.py: no RealRTI or DiLiGenT captures under {root} (see README 'Real captures'); skipped")
        return 0
    rows: list[dict[str, Any]] = []
    studies: list[dict[str, Any]] = []
    out = Path(args.out)
    for cap, every, offset in caps:
        cap = downscale(cap, args.scale)
        print(f"{cap.dataset} {cap.item}: {len(cap.index)} images {cap.images.shape[2]}x{cap.images.shape[1]}, "
              f"{int(cap.held_out(every, offset).sum())} held out")
        if args.relight_cli and cap.dataset == "RealRTI":
            try:
                measure_relight(cap, every, offset)
            except (InputError, RuntimeError) as exc:  # RuntimeError: relight_cli.RelightError (no binary...)
                print(f"  {cap.item:8s} relight-cli: {exc}; issue 15's numbers kept")
        if args.response and cap.encoding == "srgb":
            study = response_study(cap, every, offset)
            studies.append({"dataset": cap.dataset, "item": cap.item, **study})
            print(f"  {cap.item:8s} response: " + "  ".join(f"{k[8:]} {v:.2f}" for k, v in study.items()))
        r, maps = run_capture(cap, names, every, offset) if names else ([], {})
        rows += r
        if maps and not args.no_maps:
            write_maps(cap, maps, out / f"real_{cap.dataset}_{cap.item}.png")
    if studies:
        print(write_csv(studies, out / "real_response.csv"))
    if rows:
        print()
        print(table(rows, names))
        print(write_csv(rows, out / "real.csv"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
