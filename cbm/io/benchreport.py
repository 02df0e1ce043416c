"""Files of ``cbm bench``: CSV tables and the charts (Pareto front of accuracy against fit time and against model
size; held-out error against each stability condition with the breakdown points marked). matplotlib (Agg)."""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cbm.benchmark import SWEEPS, breakdown, pareto_front

_SKIP = ("abs_err",)


def write_csv(rows: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Rows (dicts, union of keys in first-seen order) as CSV."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols and k not in _SKIP]
    with open(p, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    return p


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ok(v: Any) -> bool:
    return isinstance(v, int | float) and math.isfinite(float(v)) and float(v) > 0


def pareto_png(summary: Sequence[dict[str, Any]], path: str | os.PathLike[str], title: str = "",
               dpi: int = 90) -> Path:
    """Two panels: geometric-mean held-out RMSE (8-bit) against fit time / PTM and against coefficients per
    pixel; one point per method, the Pareto front (lower-left is better) drawn as a step line."""
    plt = _plt()
    pts = [s for s in summary if _ok(s.get("rmse")) and _ok(s.get("fit_vs_ptm")) and _ok(s.get("n_coefficients"))]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, key, xlabel in ((axes[0], "fit_vs_ptm", "fit time / PTM's (median over scenes)"),
                            (axes[1], "n_coefficients", "coefficients per pixel (mean)")):
        xs = [float(s[key]) for s in pts]
        ys = [255 * float(s["rmse"]) for s in pts]
        front = pareto_front(xs, ys)
        order = sorted(range(len(pts)), key=lambda i: ys[i])
        for rank, i in enumerate(order):
            on = i in front
            ax.scatter(xs[i], ys[i], s=36 if on else 22, c="C3" if on else "C0", zorder=3)
            # neighbours in error alternate above/below their point, so close labels do not overprint
            ax.annotate(pts[i]["kind"], (xs[i], ys[i]), fontsize=7, xytext=(4, 3 if rank % 2 else -9),
                        textcoords="offset points")
        if front:
            fx = [xs[i] for i in front]
            fy = [ys[i] for i in front]
            ax.step(fx, fy, where="post", c="C3", lw=1.2, alpha=0.7, label="Pareto front")
            ax.legend(fontsize=7, loc="upper right")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("held-out RMSE, 8-bit (geometric mean)")
        ax.grid(True, which="both", alpha=0.25)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(plt, fig, path, dpi)


def _save(plt: Any, fig: Any, path: str | os.PathLike[str], dpi: int) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and free it."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p


def _sweep_axes(ax: Any, name: str, rows: Sequence[dict[str, Any]], kinds: Sequence[str], *,
                factor: float = 2.0, label: str | None = None,
                losses: dict[str, dict[str, Any] | None] | None = None) -> None:
    """One sweep's panel: a line per method, X at its breakdown point (:func:`cbm.benchmark.breakdown` at
    ``factor``), and an open circle where a method in ``losses`` first loses (that row)."""
    sw = SWEEPS.get(name)
    conds = list(dict.fromkeys(r["condition"] for r in rows))
    pos = {c: i for i, c in enumerate(conds)}
    for j, k in enumerate(kinds):
        rs = [r for r in rows if r["kind"] == k]
        xs = [pos[r["condition"]] for r in rs if r.get("rmse") is not None]
        ys = [255 * r["rmse"] for r in rs if r.get("rmse") is not None]
        # the default often is one of the others: dashed, so that both show
        ax.plot(xs, ys, marker="o", ms=3, lw=1.2, label=k, c=f"C{j}", ls="--" if k == "default" else "-")
        b = breakdown(rows, k, factor)
        if b is not None:
            yb = 255 * b["rmse"] if b.get("rmse") is not None else (max(ys) if ys else 1.0)
            ax.scatter([pos[b["condition"]]], [yb], marker="X", s=70, c=f"C{j}", edgecolors="k", zorder=4)
        lost = (losses or {}).get(k)
        if lost is not None and lost.get("rmse") is not None:
            ax.scatter([pos[lost["condition"]]], [255 * lost["rmse"]], marker="o", s=110, facecolors="none",
                       edgecolors=f"C{j}", linewidths=1.5, zorder=5)
    ax.set_xticks(range(len(conds)), [c.replace("(", "").replace(")", "").replace(", ", "-") for c in conds],
                  fontsize=6, rotation=30)
    ax.set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter

    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.set_title(f"{name}: {label if label is not None else (sw.label if sw else '')}", fontsize=8)
    ax.set_ylabel("held-out RMSE (8-bit)", fontsize=7)
    ax.tick_params(axis="y", labelsize=6)
    ax.grid(True, which="both", alpha=0.25)


def sweep_png(name: str, rows: Sequence[dict[str, Any]], kinds: Sequence[str], path: str | os.PathLike[str],
              dpi: int = 90) -> Path:
    """Held-out error per method against one condition; X marks each method's breakdown point."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    _sweep_axes(ax, name, rows, kinds)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(plt, fig, path, dpi)


def stability_grid_png(sweeps: dict[str, list[dict[str, Any]]], kinds: Sequence[str],
                       path: str | os.PathLike[str], dpi: int = 80, factor: float = 2.0) -> Path:
    """All sweeps in one figure (for the README); X marks breakdowns at ``factor`` x the benign error."""
    plt = _plt()
    n = len(sweeps)
    cols = 4 if n > 4 else max(n, 1)
    nrows = max(1, math.ceil(n / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 3.0 * nrows), squeeze=False)
    for ax, (name, rows) in zip(axes.ravel(), sweeps.items(), strict=False):
        _sweep_axes(ax, name, rows, kinds, factor=factor)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(kinds), fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return _save(plt, fig, path, dpi)


def scenes_stability_png(per_scene: dict[str, dict[str, list[dict[str, Any]]]], kinds: Sequence[str],
                         path: str | os.PathLike[str], *, factor: float, labels: dict[str, str],
                         losses: dict[str, dict[str, dict[str, dict[str, Any] | None]]] | None = None,
                         dpi: int = 70) -> Path:
    """A grid: one row per scene, one panel per sweep (``labels``: sweep name -> axis label); X marks each
    method's breakdown at ``factor`` x its benign error, an open circle where it first loses
    (``losses[scene][sweep][kind]``: that row, e.g. the first condition it is worse than the best classic)."""
    plt = _plt()
    names = list(dict.fromkeys(n for sw in per_scene.values() for n in sw))
    fig, axes = plt.subplots(len(per_scene), len(names), figsize=(3.3 * len(names), 2.6 * len(per_scene)),
                             squeeze=False)
    for i, (scene, sweeps) in enumerate(per_scene.items()):
        for j, name in enumerate(names):
            ax = axes[i, j]
            if name not in sweeps:
                ax.axis("off")
                continue
            _sweep_axes(ax, name, sweeps[name], kinds, factor=factor, label=labels.get(name, ""),
                        losses=((losses or {}).get(scene) or {}).get(name))
            ax.set_title(f"{scene} / {ax.get_title()}", fontsize=7)
    handles, hl = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, hl, loc="lower center", ncol=len(kinds), fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return _save(plt, fig, path, dpi)
