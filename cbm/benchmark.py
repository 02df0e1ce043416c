"""Speed against accuracy, and where each method breaks: the library behind ``cbm bench``.

Arrays in, rows (dicts) out: no files, no printing, no simulator import. Scenes come through a
:class:`SceneSource` the caller hands in (``cbm.commands.bench`` adapts ``cbm.synth``), so this module stays
inside the ``cbm`` package boundary and is usable from an installed package.

**Speed vs accuracy** (:func:`run_method`): fit on the dataset's lights, render its held-out lights, compare with
the truth (the evaluation core, :func:`cbm.heldout.run`: RMSE, p99 of |error|, SSIM, sharpness ratio; simulated
datasets take their lights from a named protocol, ``dome30+8random`` unless told otherwise); fit time and render
throughput are the *medians* of ``repeats`` runs; model size is the coefficients per pixel the model reports
and the bytes its model folder takes (``size_on_disk``, supplied by the caller, which may write files).
:func:`summarize` aggregates per method over datasets: geometric-mean RMSE, and times as *ratios to PTM*
measured on the same dataset in the same process (absolute seconds vary between machines).

**Stability** (:data:`SWEEPS`, :func:`run_sweep`): one condition varied at a time on a simulated scene with ground
truth, from benign to harsh. Every run records what the product did there: warnings raised, fallback counts from
the model's diagnostics, NaN/inf in renders, exceptions (a failure of the product, never expected).
:func:`breakdown` marks the first condition where a method's held-out RMSE exceeds ``factor`` x its error at the
benign end (and an absolute floor of 1/255), or where it failed.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cbm.data import FitInput, make_fit_input
from cbm.heldout import DEFAULT_PROTOCOL, Case, SceneLike, holdout_indices, light_split, run, scene_case
from cbm.model import Model
from cbm.scenes import SCENES

DEFAULT_SCENES = SCENES
SWEEP_METHODS = ("ptm", "hsh3", "rbf", "cbm", "auto")
FLOOR = 1.0 / 255.0
RENDER_PIXELS = 1 << 20


class SceneSource(Protocol):
    """Where simulated scenes and captures come from (``cbm.synth`` behind ``cbm.commands.bench``)."""

    def scene(self, name: str, size: int, seed: int, **overrides: Any) -> SceneLike: ...

    def separated(self, scene: SceneLike, light_dirs: np.ndarray, *, black_level: float, defocus_px: float,
                  seed: int) -> tuple[FitInput, dict[str, Any]]:
        """Separated components of simulated pattern captures, and what the separation reported
        (``separation_warnings``: its warning codes, ``separation_invalid``: fraction of invalid samples)."""
        ...


# a benchmark dataset is a held-out case of the evaluation core
Dataset = Case


def sim_dataset(source: SceneSource, scene: str, size: int, seed: int = 0, *,
                protocol: str = DEFAULT_PROTOCOL, overrides: dict[str, Any] | None = None,
                separation: dict[str, float] | None = None, name: str | None = None) -> Dataset:
    """A simulated dataset under light ``protocol`` (:mod:`cbm.heldout`; default 30 fit lights over 15-85 deg,
    8 held out): true components at the fit lights, or separated captures when ``separation`` gives
    ``black_level``/``defocus_px``; truth direct + global at the held-out lights."""
    s = source.scene(scene, size, seed, **(overrides or {}))
    split = light_split(protocol, seed)
    if separation is None:
        return scene_case(s, split, name=name or scene)
    inp, info = source.separated(s, split.fit, black_level=float(separation.get("black_level", 0.02)),
                                 defocus_px=float(separation.get("defocus_px", 0.6)), seed=seed)
    return scene_case(s, split, name=name or scene, fit=inp, info=info)


def holdout_split(inp: FitInput, name: str, every: int = 5) -> Dataset:
    """A captured dataset (an ``.lp``): every ``every``-th light (at least one) held out as the truth
    (:func:`cbm.heldout.holdout_indices`). sRGB inputs are compared in linear units, the units models fit in."""
    keep, held = holdout_indices(inp.n_lights, every)
    h = inp.lights(held)
    return Dataset(name, inp.lights(keep), np.asarray(h.light_dirs), h.total(), None,
                   info={"held_out": int(len(held)), "source": "lp", "protocol": f"every{every}"})


# ---- one method on one dataset -------------------------------------------------------------------------
def _flat_counts(d: dict[str, Any], prefix: str = "") -> dict[str, int]:
    """Nonzero integer/bool diagnostics as ``path: count`` (the 'full' level and plain settings left out)."""
    out: dict[str, int] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_counts(v, key + "."))
        elif isinstance(v, bool):
            if v:
                out[key] = 1
        elif (isinstance(v, int) and v and k not in ("full", "shadow_pixels", "specular_pixels")
              and not prefix.endswith("global_choice.")):
            out[key] = int(v)
    return out


def run_method(kind: str, ds: Dataset, *, repeats: int = 3,
               size_on_disk: Callable[[Model], int] | None = None, **opts: Any) -> dict[str, Any]:
    """Fit ``kind`` on ``ds`` ``repeats`` times (median fit time), render the held-out lights (median
    throughput) and compare (:func:`cbm.heldout.run`). Never raises for a model failure: it is recorded in
    ``error``."""
    row: dict[str, Any] = {"dataset": ds.name, "kind": kind, **ds.info}
    render_s: list[float] = []
    done = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            done = run(ds, kind, repeats=repeats, **opts)
            h, w, _ = done.model.shape
            # throughput on at least RENDER_PIXELS pixels (the held-out lights, repeated): short renders time
            # only the call overhead
            reps = int(np.ceil(RENDER_PIXELS / max(1, h * w * len(ds.held_dirs))))
            many = np.tile(ds.held_dirs, (max(1, reps), 1))
            for _ in range(max(1, repeats)):
                t0 = time.perf_counter()
                done.model.render(many, encoded=False)
                render_s.append(time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001 - a failing model is a result of the study, not a crash
            row["error"] = f"{type(exc).__name__}: {exc}"
    row["warnings"] = len(caught)
    row["warning_text"] = "; ".join(sorted({str(w.message).splitlines()[0][:80] for w in caught}))[:300]
    if done is None or not render_s:
        row.update(rmse=None, nonfinite=False)
        return row
    m, pred, res = done.model, done.pred, done.metrics
    row["nonfinite"] = bool(not np.isfinite(pred).all())
    h, w, _ = m.shape
    meta = m.meta
    row.update(
        rmse=res["rmse"], p99=res["p99"], ssim=res["ssim"], sharpness=res["sharpness"],
        shadow_rmse=res.get("shadow_rmse"),
        fit_s=done.fit_s, render_mpix_s=len(many) * h * w / max(float(np.median(render_s)), 1e-9) / 1e6,
        n_coefficients=float(meta.get("mean_coefficients", meta.get("n_coefficients", 0))),
        bytes_per_pixel=float(sum(np.asarray(a).nbytes for a in m.fitted.arrays().values())) / (h * w),
        pixels=h * w, lights=ds.fit.n_lights,
    )
    if size_on_disk is not None:
        row["disk_bytes"] = int(size_on_disk(m))
    row["fallbacks"] = ";".join(f"{k}={v}" for k, v in _flat_counts(m.diagnostics).items())
    if m.kind == "validated":
        from cbm.models.validated import summary_line

        row["choice"] = summary_line(m)
    return row


def run_methods(kinds: Sequence[str], datasets: Sequence[Dataset], *, repeats: int = 3,
                size_on_disk: Callable[[Model], int] | None = None,
                progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Every method on every dataset; the PTM fit time of the same dataset gives ``fit_vs_ptm``."""
    rows: list[dict[str, Any]] = []
    for ds in datasets:
        block = []
        for k in kinds:
            r = run_method(k, ds, repeats=repeats, size_on_disk=size_on_disk)
            block.append(r)
            if progress is not None:
                progress(r)
        ptm = next((r for r in block if r["kind"] == "ptm" and r.get("fit_s")), None)
        for r in block:
            if ptm is not None and r.get("fit_s") is not None:
                r["fit_vs_ptm"] = r["fit_s"] / max(ptm["fit_s"], 1e-9)
                r["render_vs_ptm"] = r["render_mpix_s"] / max(ptm["render_mpix_s"], 1e-9)
        rows += block
    return rows


def _gmean(xs: list[float]) -> float:
    a = np.asarray([x for x in xs if x is not None and x > 0], np.float64)
    return float(np.exp(np.log(a).mean())) if a.size else float("nan")


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per method: geometric-mean RMSE and p99 over datasets, mean SSIM and sharpness, median fit
    and render ratios to PTM, mean coefficients and bytes per pixel, RMSE relative to PTM (geometric mean)."""
    out = []
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    ptm = {r["dataset"]: r["rmse"] for r in rows if r["kind"] == "ptm" and r.get("rmse")}
    for k in kinds:
        rs = [r for r in rows if r["kind"] == k and r.get("rmse") is not None]
        if not rs:
            out.append({"kind": k, "datasets": 0, "failed": sum(1 for r in rows if r["kind"] == k)})
            continue
        sharp = [r["sharpness"] for r in rs if r.get("sharpness") is not None]
        out.append({
            "kind": k, "datasets": len(rs),
            "rmse": _gmean([r["rmse"] for r in rs]),
            "rmse_vs_ptm": _gmean([r["rmse"] / ptm[r["dataset"]] for r in rs if r["dataset"] in ptm]),
            "p99": _gmean([r["p99"] for r in rs]),
            "ssim": float(np.mean([r["ssim"] for r in rs])),
            "sharpness": float(np.mean(sharp)) if sharp else float("nan"),
            "fit_s": float(np.median([r["fit_s"] for r in rs])),
            "fit_vs_ptm": float(np.median([r.get("fit_vs_ptm", np.nan) for r in rs])),
            "render_mpix_s": float(np.median([r["render_mpix_s"] for r in rs])),
            "render_vs_ptm": float(np.median([r.get("render_vs_ptm", np.nan) for r in rs])),
            "n_coefficients": float(np.mean([r["n_coefficients"] for r in rs])),
            "bytes_per_pixel": float(np.mean([r["bytes_per_pixel"] for r in rs])),
            "disk_bytes": float(np.mean([r.get("disk_bytes", np.nan) for r in rs])),
            "failed": sum(1 for r in rows if r["kind"] == k and r.get("rmse") is None),
        })
    return out


def pareto_front(x: Sequence[float], y: Sequence[float]) -> list[int]:
    """Indices of the points no other point beats in both (lower is better), sorted by x."""
    pts = [(float(a), float(b), i) for i, (a, b) in enumerate(zip(x, y, strict=True))
           if np.isfinite(a) and np.isfinite(b)]
    pts.sort()
    front, best = [], np.inf
    for _, b, i in pts:
        if b < best:
            front.append(i)
            best = b
    return front


# ---- stability sweeps ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Sweep:
    """One condition, varied from benign to harsh. ``build(source, value, size, seed) -> Dataset``."""

    name: str
    label: str
    values: tuple[Any, ...]
    build: Callable[[SceneSource, Any, int, int], Dataset]
    quick: tuple[Any, ...] = ()
    log_x: bool = False

    def x(self, value: Any) -> float:
        """Numeric x of a condition for charts."""
        return float(value[1] - value[0]) if isinstance(value, tuple) else float(value)


def _lights_n(src: SceneSource, n: Any, size: int, seed: int) -> Dataset:
    return sim_dataset(src, "stone", size, seed, protocol=f"dome{int(n)}+8random", name=f"lights={n}")


def _band(src: SceneSource, band: Any, size: int, seed: int) -> Dataset:
    lo, hi = band
    return sim_dataset(src, "stone", size, seed, protocol=f"dome30+8random@{lo:g}-{hi:g}",
                       name=f"elevation={lo}-{hi}")


def _noise(src: SceneSource, sigma: Any, size: int, seed: int) -> Dataset:
    ds = sim_dataset(src, "stone", size, seed, name=f"noise={sigma}")
    rng = np.random.default_rng(seed + 7)
    f = ds.fit
    assert f.global_ is not None
    s = float(sigma) / np.sqrt(2.0)  # split between the two components: the total image gets sigma
    d = f.direct + rng.normal(0, s, f.direct.shape).astype(np.float32)
    g = f.global_ + rng.normal(0, s, f.global_.shape).astype(np.float32)
    return Dataset(ds.name, make_fit_input(f.light_dirs, d, g), ds.held_dirs, ds.truth, ds.shadow)


def saturate(inp: FitInput, gain: float, level: float = 0.998) -> tuple[FitInput, float]:
    """Expose ``gain`` x brighter and clip at full scale like a camera: clipped samples are marked invalid
    (what ``cbm.io.inputs`` does for integer files). Returns the input and the clipped fraction of samples."""
    assert inp.global_ is not None
    d, g = inp.direct * np.float32(gain), inp.global_ * np.float32(gain)
    tot = d + g
    clipped = np.asarray((tot >= level).any(axis=-1))
    f = np.minimum(1.0, 1.0 / np.maximum(tot, 1e-12)).astype(np.float32)
    out = make_fit_input(inp.light_dirs, d * f, g * f, ~clipped)
    return out, float(clipped.mean())


def _saturation(src: SceneSource, gain: Any, size: int, seed: int) -> Dataset:
    ds = sim_dataset(src, "glossy", size, seed, name=f"gain={gain}")
    inp, frac = saturate(ds.fit, float(gain))
    # renders are divided by the gain: the truth is the unclipped radiance the model should recover
    return Dataset(ds.name, inp, ds.held_dirs, ds.truth, ds.shadow, scale=float(gain),
                   info={"saturated_fraction": frac})


def _relief(src: SceneSource, relief: Any, size: int, seed: int) -> Dataset:
    return sim_dataset(src, "stone", size, seed, overrides={"relief": float(relief)}, name=f"relief={relief}")


def _roughness(src: SceneSource, rough: Any, size: int, seed: int) -> Dataset:
    return sim_dataset(src, "glossy", size, seed, overrides={"roughness": float(rough)}, name=f"roughness={rough}")


def _black(src: SceneSource, b: Any, size: int, seed: int) -> Dataset:
    return sim_dataset(src, "stone", size, seed, separation={"black_level": float(b), "defocus_px": 0.6},
                       name=f"black_level={b}")


def _blur(src: SceneSource, px: Any, size: int, seed: int) -> Dataset:
    return sim_dataset(src, "stone", size, seed, separation={"black_level": 0.02, "defocus_px": float(px)},
                       name=f"defocus={px}")


SWEEPS: dict[str, Sweep] = {s.name: s for s in (
    Sweep("lights", "number of fit lights (fewer = harsher)", (60, 45, 30, 18, 12, 9, 6), _lights_n, (30, 6)),
    Sweep("elevation", "elevation band width, deg (0 = one ring at 45)",
          ((15.0, 85.0), (30.0, 85.0), (45.0, 85.0), (60.0, 85.0), (30.0, 45.0), (45.0, 45.0)), _band,
          ((15.0, 85.0), (45.0, 45.0))),
    Sweep("noise", "noise sigma, full scale 1", (0.0, 0.002, 0.005, 0.01, 0.02, 0.05), _noise, (0.0, 0.02)),
    Sweep("saturation", "exposure gain (clipped samples masked)", (1.0, 1.5, 2.0, 3.0, 4.0, 6.0), _saturation,
          (1.0, 4.0)),
    Sweep("relief", "height-field relief (shadow density)", (0.25, 0.5, 1.0, 1.5, 2.0, 3.0), _relief,
          (0.25, 2.0)),
    Sweep("roughness", "specular roughness alpha (smaller = sharper)", (0.4, 0.2, 0.1, 0.06, 0.04, 0.025),
          _roughness, (0.2, 0.04), log_x=True),
    Sweep("black_level", "projector black level (separation)", (0.0, 0.02, 0.05, 0.1, 0.2, 0.35), _black,
          (0.02, 0.2)),
    Sweep("blur", "projector defocus sigma, px (separation)", (0.3, 0.6, 1.0, 2.0, 3.0, 5.0), _blur, (0.6, 3.0)),
)}


def run_sweep(sweep: Sweep, source: SceneSource, kinds: Sequence[str], size: int, seed: int = 0, *,
              quick: bool = False, progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Rows (one per condition and method) of held-out error and what the product did there."""
    rows = []
    for v in (sweep.quick or sweep.values[:2]) if quick else sweep.values:
        ds = sweep.build(source, v, size, seed)
        for k in kinds:
            r = run_method(k, ds, repeats=1)
            r.update(sweep=sweep.name, condition=str(v), x=sweep.x(v))
            rows.append(r)
            if progress is not None:
                progress(r)
    return rows


def breakdown(rows: Sequence[dict[str, Any]], kind: str, factor: float = 2.0) -> dict[str, Any] | None:
    """First condition (benign to harsh) where ``kind`` fails or its RMSE > ``factor`` x its benign-end RMSE
    and > 1/255; None when it holds over the whole sweep."""
    rs = [r for r in rows if r["kind"] == kind]
    if not rs:
        return None
    ref = next((r["rmse"] for r in rs if r.get("rmse") is not None), None)
    for r in rs:
        bad = r.get("rmse") is None or r.get("nonfinite") or (
            ref is not None and r["rmse"] > max(factor * ref, FLOOR))
        if bad:
            return r
    return None


# ---- text ----------------------------------------------------------------------------------------------
def _f(x: Any, fmt: str, scale: float = 1.0) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return format(float(x) * scale, fmt)


def format_table(summary: Sequence[dict[str, Any]], *, title: str = "") -> str:
    """The per-method table (errors in 8-bit units, x255)."""
    hdr = (f"{'method':18s} {'RMSE':>6s} {'xPTM':>5s} {'p99':>6s} {'SSIM':>6s} {'sharp':>5s} {'coef/px':>7s} "
           f"{'B/px':>6s} {'fit s':>7s} {'fit xPTM':>8s} {'Mpx/s':>7s} {'fail':>4s}")
    lines = [title] if title else []
    lines.append(hdr)
    for s in summary:
        lines.append(
            f"{s['kind']:18s} {_f(s.get('rmse'), '6.2f', 255):>6s} {_f(s.get('rmse_vs_ptm'), '5.2f'):>5s} "
            f"{_f(s.get('p99'), '6.2f', 255):>6s} {_f(s.get('ssim'), '6.4f'):>6s} "
            f"{_f(s.get('sharpness'), '5.2f'):>5s} {_f(s.get('n_coefficients'), '7.2f'):>7s} "
            f"{_f(s.get('bytes_per_pixel'), '6.1f'):>6s} {_f(s.get('fit_s'), '7.3f'):>7s} "
            f"{_f(s.get('fit_vs_ptm'), '8.1f'):>8s} {_f(s.get('render_mpix_s'), '7.1f'):>7s} "
            f"{s.get('failed', 0):4d}")
    return "\n".join(lines)


def format_breakdowns(sweep_rows: dict[str, list[dict[str, Any]]], kinds: Sequence[str]) -> str:
    """One line per sweep: each method's breakdown condition and what the product recorded there."""
    lines = []
    for name, rows in sweep_rows.items():
        parts = []
        for k in kinds:
            b = breakdown(rows, k)
            if b is None:
                parts.append(f"{k}: holds")
            else:
                what = (b.get("error") or b.get("fallbacks") or b.get("separation_warnings")
                        or b.get("warning_text") or "")
                parts.append(f"{k}: {b['condition']}" + (f" [{what[:60]}]" if what else ""))
        nan = sum(1 for r in rows if r.get("nonfinite"))
        err = sum(1 for r in rows if r.get("error"))
        lines.append(f"{name:12s} " + " | ".join(parts) + f"   (NaN renders {nan}, exceptions {err})")
    return "\n".join(lines)
