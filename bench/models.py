"""Benchmark every registered relighting model on the simulator's scenes at held-out lights.

    .venv/bin/python -m bench.models [--size 128] [--cost-size 384] [--scenes stone,cloth] [--separated]
                                     [--models ptm,hsh3] [--memory] [--tiling 256,512]
                                     [--candidates cbm-res,ptm,hsh3,rbf]

For each scene, under the light protocol ``dome{--lights}+{--held}random`` of ``cbm.heldout`` (default
``dome30+8random``, as ``cbm bench``: 30 Fibonacci lights over 15-85 deg, 8 random held-out ones over 20-75 deg):
fit, render the held-out lights, compare with the simulator's truth direct + global. Inputs:
``true`` = the simulator's ground-truth components ("perfect separation"); with ``--separated`` also
``sep`` = components recovered by ``cbm.separation.separate`` from simulated checkerboard frames.
Every model in ``cbm.models.names()`` runs, so CBM variants appear as they are registered.

Measured: held-out RMSE (x255: 8-bit units), |error| p50/p75/p99 and boxplot outliers (Fig. 9 of the paper),
SSIM, RMSE inside true cast shadows (visibility < 0.5), sharpness ratio, coefficients per pixel, fit time,
render throughput, and the fitting cost ratio: fit seconds / seconds to read the inputs once from disk
(N full images for single-stack baselines, 2N component images for component models; 16-bit PNG), at
``--cost-size``; and what the validated default costs against the ``cbm`` fit alone (budget 2x), in wall
and in process CPU seconds (``time.process_time``: less sensitive to a shared machine's load).
``--candidates`` gives the validated fit another candidate list; its first (CBM) candidate is then the
one it is costed against (e.g. ``cbm-res,ptm,hsh3,rbf`` with ``--models cbm-res,validated``).

Writes bench/out/models.csv, bench/out/models_cost.csv and bench/out/models_boxplot.png (``--tiling``:
bench/out/models_tiling.csv).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

import cbm.study  # noqa: F401  (registers the paper's variants: every registered model runs)
from cbm import heldout, models
from cbm.data import FitInput, make_fit_input
from cbm.errors import InputError
from cbm.evaluate import rmse
from cbm.fit import fit_model
from cbm.heldout import Case, LightSplit, light_split
from cbm.io.benchreport import write_csv
from cbm.scenes import SHADOW_RICH
from cbm.synth.capture import separated_captures
from cbm.synth.scene import SCENES, Scene, make_scene

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def protocol_name(lights: int, held: int) -> str:
    """The light protocol of ``--lights``/``--held`` (cbm.heldout): ``dome{lights}+{held}random``."""
    return f"dome{lights}+{held}random"


def scene_case(name: str, size: int, seed: int, split: LightSplit) -> tuple[Scene, Case]:
    """The scene and its held-out case (true components at the fit lights) under ``split``."""
    s = make_scene(name, size=(size, size), seed=seed)
    return s, heldout.scene_case(s, split, name=name)


def separated_input(scene: Scene, lf: np.ndarray, seed: int) -> FitInput:
    """Components separated from simulated checkerboard captures at the lights ``lf``."""
    c = separated_captures(scene, lf, seed=seed)
    return make_fit_input(lf, c.direct, c.global_, c.valid, reasons=c.reasons)


# options of the validated fit (``--candidates``)
VALIDATED_OPTS: dict[str, Any] = {}


def fit_opts(kind: str) -> dict[str, Any]:
    """The options the bench fits ``kind`` with."""
    return dict(VALIDATED_OPTS) if kind == "validated" else {}


def cbm_reference() -> str:
    """The CBM fit the validated default is costed against: its first candidate."""
    return str(VALIDATED_OPTS.get("candidates", ["cbm"])[0])


def run_one(kind: str, case: Case) -> dict[str, Any]:
    """One model on one case (cbm.heldout.run), with its render throughput and |error| values."""
    done = heldout.run(case, kind, **fit_opts(kind))
    m = done.model
    t0 = time.perf_counter()
    m.render(case.held_dirs, encoded=False)  # the loop's render warmed it
    t_render = time.perf_counter() - t0
    res = dict(done.metrics)
    h, w, _ = m.shape
    res.update(kind=kind, fit_s=done.fit_s, render_mpix_s=len(case.held_dirs) * h * w / max(t_render, 1e-9) / 1e6,
               n_coefficients=int(m.meta.get("n_coefficients", 0)),
               abs_err=np.abs(done.pred - case.truth).ravel())
    fb = m.diagnostics.get("fallback_pixels")
    res["fallbacks"] = "" if not fb else ";".join(f"{k}={v}" for k, v in fb.items() if k != "full")
    if kind == "validated":  # which model each region chose
        from cbm.models.validated import summary_line

        res["choice"] = summary_line(m)
    return res


def read_seconds(stack: np.ndarray, tmp: Path, tag: str, repeat: int = 3) -> float:
    """Seconds to read the stack back from 16-bit PNG files (best of `repeat`)."""
    from cbm.io.images import read_image, to_float, write_image

    paths = []
    for i, img in enumerate(stack):
        p = tmp / f"{tag}_{i:03d}.png"
        write_image(p, np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16), fsync=False)
        paths.append(p)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for p in paths:
            to_float(read_image(p))
        best = min(best, time.perf_counter() - t0)
    return float(best)


def cost(kinds: list[str], size: int, n: int, seed: int, memory: bool = False,
         scene: str = "stone") -> list[dict[str, Any]]:
    _, case = scene_case(scene, size, seed, light_split(protocol_name(n, 2), seed))
    inp = case.fit
    rows = []
    with tempfile.TemporaryDirectory() as td:
        t_full = read_seconds(inp.total(), Path(td), "full")
        assert inp.global_ is not None
        t_comp = read_seconds(inp.direct, Path(td), "d") + read_seconds(inp.global_, Path(td), "g")
    for kind in kinds:
        spec = models.get(kind)
        fit_s, cpu_s = _timed_fit(inp, kind)
        if fit_s < 5.0 or kind in (cbm_reference(), "validated"):  # noisy (the ratio of these two is budgeted)
            again = _timed_fit(inp, kind)
            fit_s, cpu_s = min(fit_s, again[0]), min(cpu_s, again[1])  # best of two
        read_s = t_full if spec.input == "image" else t_comp
        row = {"scene": scene, "kind": kind, "size": size, "lights": n, "fit_s": fit_s, "cpu_s": cpu_s,
               "read_s": read_s,
               "reads": "N full images" if spec.input == "image" else "2N components", "ratio": fit_s / read_s}
        if memory:  # a separate, traced run: tracemalloc slows allocation down
            import tracemalloc

            tracemalloc.start()
            m = fit_model(inp, kind, **fit_opts(kind))
            row["peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
            tracemalloc.stop()
            row["model_mb"] = sum(np.asarray(a).nbytes for a in m.fitted.arrays().values()) / 1e6
            row["input_mb"] = 2 * inp.direct.nbytes / 1e6
        rows.append(row)
    return rows


def validated_ratio(rows: list[dict[str, Any]]) -> None:
    """The validated default's fit seconds over its CBM candidate's fit alone on the same scene (``vs_cbm``,
    wall, and ``vs_cbm_cpu``, process CPU seconds, on the validated row; ``cbm_kind`` names it): its budget
    is 2x."""
    for r in rows:
        ref = next((x for x in rows if x["scene"] == r["scene"] and x["kind"] == cbm_reference()), None)
        if r["kind"] == "validated" and ref is not None:
            r.update(vs_cbm=r["fit_s"] / ref["fit_s"], vs_cbm_cpu=r["cpu_s"] / max(ref["cpu_s"], 1e-9),
                     cbm_kind=cbm_reference())


def tiling(kinds: list[str], sizes: list[int], n: int, seed: int, tile_pixels: int) -> list[dict[str, Any]]:
    """Tiled (``tile_pixels``) against whole-image fits (one tile) of the same input: held-out RMSE, fit
    seconds and traced peak memory, at several sizes (memory of a tiled fit should grow with the per-pixel
    state, not with the input)."""
    import tracemalloc

    from cbm.fit import fit

    split = light_split(protocol_name(n, 8), seed)
    rows = []
    for size in sizes:
        _, case = scene_case("stone", size, seed, split)
        inp = case.fit
        assert inp.global_ is not None
        for kind in kinds:
            if not models.get(kind).tileable:
                continue
            row: dict[str, Any] = {"kind": kind, "size": size, "lights": n,
                                   "input_mb": (inp.direct.nbytes + inp.global_.nbytes) / 1e6}
            for tag, tp in (("tiled", tile_pixels), ("whole", 1 << 40)):
                t0 = time.perf_counter()
                m = fit(inp, kind, tile_pixels=tp)
                row[f"{tag}_s"] = time.perf_counter() - t0
                row[f"{tag}_rmse"] = 255 * heldout.score(m.render(case.held_dirs), case)["rmse"]
                del m
                tracemalloc.start()
                fit(inp, kind, tile_pixels=tp)
                row[f"{tag}_peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
                tracemalloc.stop()
            rows.append(row)
            print(f"  {kind:14s} {size:5d}px  input {row['input_mb']:6.0f} MB  "
                  f"tiled: rmse {row['tiled_rmse']:.3f} peak {row['tiled_peak_mb']:6.0f} MB {row['tiled_s']:6.2f}s  "
                  f"whole: rmse {row['whole_rmse']:.3f} peak {row['whole_peak_mb']:6.0f} MB {row['whole_s']:6.2f}s",
                  flush=True)
        del case, inp
    return rows


def _timed_fit(inp: FitInput, kind: str) -> tuple[float, float]:
    """(wall, process CPU) seconds of one fit."""
    t0, c0 = time.perf_counter(), time.process_time()
    fit_model(inp, kind, **fit_opts(kind))
    return time.perf_counter() - t0, time.process_time() - c0


def global_table(scenes: list[str], size: int, seed: int, split: LightSplit) -> None:
    """Table 1 of the paper: held-out RMSE (8-bit) of the global component alone, per global model."""
    try:
        from cbm.global_ import fit_global
    except ImportError:
        return
    kinds = ("gaussian", "biquadratic", "paraboloid")
    rows = []
    for sc in scenes:
        s = make_scene(sc, size=(size, size), seed=seed)
        g = np.stack([s.global_(x) for x in split.fit]).astype(np.float32)
        gt = np.stack([s.global_(x) for x in split.held]).astype(np.float32)
        rmses = []
        for k in kinds:
            m = fit_global(k, g, split.fit)
            rmses.append(float(rmse(m.render(split.held), gt) or 0.0) * 255)
        rows.append((sc, rmses))
    print("\nGlobal component alone, held-out RMSE (8-bit), cf. the paper's Table 1:")
    print(f"  {'scene':8s} " + " ".join(f"{k:>11s}" for k in kinds))
    for sc, r in rows:
        print(f"  {sc:8s} " + " ".join(f"{v:11.2f}" for v in r))
    with open(OUT / "models_global.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["scene", *kinds])
        for sc, r in rows:
            wr.writerow([sc, *r])


def boxplot(results: list[dict[str, Any]], scenes: list[str], kinds: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(scenes), 1, figsize=(max(8, 0.9 * len(kinds)), 3.2 * len(scenes)),
                             squeeze=False)
    rng = np.random.default_rng(0)
    for ax, sc in zip(axes[:, 0], scenes, strict=True):
        data, labels = [], []
        for k in kinds:
            r = next((x for x in results if x["scene"] == sc and x["kind"] == k and x["input"] == "true"), None)
            if r is None:
                continue
            e = r["abs_err"]
            e = e[rng.choice(e.size, min(e.size, 100_000), replace=False)] * 255
            data.append(e)
            labels.append(f"{k}\n{100 * r['outlier_fraction']:.1f}% out")
        ax.boxplot(data, whis=1.5, showmeans=True, flierprops={"marker": ".", "markersize": 1,
                                                               "markeredgecolor": "red", "alpha": 0.2})
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7, rotation=25, ha="right")
        ax.set_ylabel("|error| (8-bit)")
        ax.set_title(f"{sc}: held-out absolute error (true components)")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sizes(text: str) -> list[int]:
    """``--tiling``: comma-separated image sizes, each at least 8 px."""
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 8:
        raise argparse.ArgumentTypeError(f"expected comma-separated sizes >= 8 (e.g. 256,512), got {text!r}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--cost-size", type=int, default=384)
    ap.add_argument("--cost-scenes", type=lambda t: [x for x in t.split(",") if x], default=["stone"],
                    help="scenes the fitting cost is measured on (glossy: a highlight at every pixel)")
    ap.add_argument("--lights", type=int, default=30)
    ap.add_argument("--held", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--models", default="", help="comma list (default: every registered model)")
    ap.add_argument("--separated", action="store_true", help="also fit on separated simulated captures")
    ap.add_argument("--no-cost", action="store_true")
    ap.add_argument("--memory", action="store_true", help="also trace peak memory of each fit (slower)")
    ap.add_argument("--tiling", type=_sizes, default=[], metavar="SIZES",
                    help="only compare tiled and whole-image fits at these sizes (e.g. 256,512), stone")
    ap.add_argument("--tile-pixels", type=int, default=1 << 16)
    ap.add_argument("--candidates", default="",
                    help="comma list of the validated fit's candidates, CBM variant first (default: its own)")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    kinds = [k for k in args.models.split(",") if k] or models.names()
    try:
        for k in kinds:
            models.get(k)
    except InputError as exc:
        ap.error(f"--models: {exc}")
    VALIDATED_OPTS.clear()
    if args.candidates:
        VALIDATED_OPTS["candidates"] = [c for c in args.candidates.split(",") if c]
        try:
            for k in VALIDATED_OPTS["candidates"]:
                models.get(k)
        except InputError as exc:
            ap.error(f"--candidates: {exc}")
    bad = [sc for sc in args.cost_scenes if sc not in SCENES]
    if bad or not args.cost_scenes:
        ap.error(f"--cost-scenes: expected a comma list from {','.join(SCENES)}, got {bad or 'nothing'}")
    if models.failed_modules():
        print(f"warning: model modules failed to import: {models.failed_modules()}")
    if args.tiling:
        print(f"Tiled ({args.tile_pixels} px) vs whole-image fits, stone, {args.lights} lights, 8 held out:")
        write_csv(tiling(kinds, args.tiling, args.lights, args.seed, args.tile_pixels), OUT / "models_tiling.csv")
        print(f"wrote {OUT / 'models_tiling.csv'}")
        return 0
    scenes = [s for s in args.scenes.split(",") if s]
    split = light_split(protocol_name(args.lights, args.held), args.seed)
    results: list[dict[str, Any]] = []
    for sc in scenes:
        scene, case = scene_case(sc, args.size, args.seed, split)
        cases = {"true": case}
        if args.separated:
            cases["sep"] = replace(case, fit=separated_input(scene, split.fit, args.seed))
        for tag, c in cases.items():
            for k in kinds:
                r = run_one(k, c)
                r.update(scene=sc, input=tag)
                results.append(r)
                print(f"  {sc:7s} {tag:4s} {k:18s} rmse {255 * r['rmse']:6.2f}  fit {r['fit_s']:6.2f}s"
                      + (f"  {r['choice']}" if "choice" in r else ""), flush=True)

    cols = ["scene", "input", "kind", "rmse", "psnr", "p50", "p75", "p99", "outliers", "outlier_fraction",
            "ssim", "shadow_rmse", "shadow_fraction", "sharpness", "n_coefficients", "fit_s", "render_mpix_s",
            "fallbacks", "choice"]
    with open(OUT / "models.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(cols)
        for r in results:
            wr.writerow([r.get(c) for c in cols])
    boxplot(results, scenes, kinds, OUT / "models_boxplot.png")

    def f8(x: float | None) -> str:
        return "   n/a" if x is None else f"{255 * x:6.2f}"

    print(f"\nHeld-out lights ({args.held}), fit on {args.lights}, {args.size}x{args.size}; errors in 8-bit units")
    hdr = (f"{'scene':7s} {'in':4s} {'model':18s} {'RMSE':>6s} {'p50':>6s} {'p75':>6s} {'p99':>6s} "
           f"{'out%':>5s} {'SSIM':>6s} {'shadow':>6s} {'sharp':>5s} {'coef':>5s} {'fit s':>6s} {'Mpx/s':>6s}")
    print(hdr)
    for r in results:
        sh = r["sharpness"]
        print(f"{r['scene']:7s} {r['input']:4s} {r['kind']:18s} {f8(r['rmse'])} {f8(r['p50'])} {f8(r['p75'])} "
              f"{f8(r['p99'])} {100 * r['outlier_fraction']:5.2f} {r['ssim']:6.4f} {f8(r['shadow_rmse'])} "
              f"{'  n/a' if sh is None else f'{sh:5.2f}'} {r['n_coefficients']:5d} {r['fit_s']:6.2f} "
              f"{r['render_mpix_s']:6.1f}")
    rich = [s for s in scenes if s in SHADOW_RICH]
    if rich and {"ptm", "hsh3"} <= set(kinds):
        print("\nGeometric-mean RMSE over shadow-rich scenes, relative to the better of PTM and HSH3 per scene:")
        for tag in sorted({r["input"] for r in results}):
            def get(sc: str, k: str, tag: str = tag) -> float:
                return next(x["rmse"] for x in results if x["scene"] == sc and x["kind"] == k and x["input"] == tag)
            ref = {sc: min(get(sc, "ptm"), get(sc, "hsh3")) for sc in rich}
            for k in kinds:
                rel = [get(sc, k) / ref[sc] for sc in rich]
                print(f"  {tag:4s} {k:18s} {float(np.exp(np.mean(np.log(rel)))):5.3f}   "
                      + " ".join(f"{sc}={v:.2f}" for sc, v in zip(rich, rel, strict=True)))
    global_table(scenes, args.size, args.seed, split)
    if not args.no_cost:
        rows = [r for sc in args.cost_scenes for r in cost(kinds, args.cost_size, args.lights, args.seed,
                                                             args.memory, sc)]
        validated_ratio(rows)
        write_csv(rows, OUT / "models_cost.csv")
        print(f"\nFitting cost at {args.cost_size}x{args.cost_size}, {args.lights} lights, "
              "vs reading the inputs once (16-bit PNG):")
        for r in rows:
            mem = (f"  peak {r['peak_mb']:6.0f} MB (input {r['input_mb']:.0f}, model {r['model_mb']:.0f})"
                   if "peak_mb" in r else "")
            print(f"  {r['scene']:7s} {r['kind']:18s} fit {r['fit_s']:7.3f}s (cpu {r['cpu_s']:7.3f}s)  "
                  f"read {r['read_s']:6.3f}s "
                  f"({r['reads']})  ratio {r['ratio']:5.2f}{mem}")
        for r in rows:
            if "vs_cbm" in r:
                print(f"  {r['scene']:7s} validated costs {r['vs_cbm']:.2f} x the {r['cbm_kind']} fit on the same "
                      f"input, {r['vs_cbm_cpu']:.2f} x in CPU seconds (budget: 2x)")
    print(f"\nwrote {OUT / 'models.csv'}, {OUT / 'models_boxplot.png'}"
          + ("" if args.no_cost else f", {OUT / 'models_cost.csv'}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
