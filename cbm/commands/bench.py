"""`cbm bench [--out DIR] [--scenes ...] [--lp DATASET.lp ...] [--protocol NAME] [--quick]`: every registered
method on the simulator's scenes under a named light protocol of `cbm.heldout` (default dome30+8random), and on
.lp captures with lights held out: speed against accuracy, a Pareto chart, and the stability sweeps. The work
is in `cbm.benchmark` (on the evaluation core, `cbm.heldout`); files are written by `cbm.io.benchreport`."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark every method: accuracy vs fit time and size, stability sweeps")
    p.add_argument("--out", default="bench/out", help="folder for CSV and PNG files (default bench/out)")
    p.add_argument("--scenes", nargs="*", default=None,
                   help="simulated scenes (default: stone cloth sponge glossy matte; none with --lp only)")
    p.add_argument("--lp", nargs="+", action="extend", default=[], metavar="DATASET.lp",
                   help=".lp captures to include; every 5th light is held out as the truth")
    p.add_argument("--models", default="", help="comma list of methods (default: every registered one)")
    p.add_argument("--size", type=int, default=96, help="simulated image size for the speed/accuracy runs")
    p.add_argument("--sweep-size", type=int, default=64, help="image size for the stability sweeps")
    p.add_argument("--repeats", type=int, default=3, help="timing repeats (medians are reported)")
    p.add_argument("--sweeps", default="", help="comma list of stability sweeps (default: all)")
    p.add_argument("--sweep-models", default="", help="comma list of methods in the sweeps")
    p.add_argument("--no-stability", action="store_true", help="skip the stability sweeps")
    p.add_argument("--only-stability", action="store_true", help="only the stability sweeps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--protocol", default="dome30+8random",
                   help="light protocol of the simulated speed/accuracy datasets (cbm.heldout: dome30+8random, "
                        "rings, random-dome or domeN+Mrandom; default dome30+8random; the stability sweeps vary "
                        "the lights themselves)")
    p.add_argument("--quick", action="store_true", help="smoke run: one small scene, short sweeps")
    p.set_defaults(handler=run)


class SimSource:
    """`cbm.benchmark.SceneSource` over the simulator's physics, `cbm.synth` (imported lazily)."""

    def scene(self, name: str, size: int, seed: int, **overrides: Any) -> Any:
        from cbm.synth.scene import make_scene

        return make_scene(name, size=(size, size), seed=seed, **overrides)

    def separated(self, scene: Any, light_dirs: np.ndarray, *, black_level: float, defocus_px: float,
                  seed: int) -> Any:
        from cbm.data import make_fit_input
        from cbm.synth.capture import SimOptics, separated_captures

        c = separated_captures(scene, light_dirs, seed=seed, known_lit_fraction=False,
                               optics=SimOptics(black_level=black_level, defocus_px=defocus_px))
        info = {"separation_warnings": ",".join(c.warning_codes), "separation_invalid": float(1.0 - c.valid.mean())}
        return make_fit_input(light_dirs, c.direct, c.global_, c.valid), info


def _disk_bytes(model: Any) -> int:
    from cbm.io.modelfile import save_model

    with tempfile.TemporaryDirectory() as td:
        p = save_model(model, Path(td) / "m")
        return sum(f.stat().st_size for f in p.iterdir())


def _progress(r: dict[str, Any]) -> None:
    rm = r.get("rmse")
    tag = r.get("condition", "")
    msg = "FAILED " + str(r.get("error")) if rm is None else f"rmse {255 * rm:6.2f}  fit {r['fit_s']:6.2f}s"
    print(f"  {r.get('sweep', 'bench'):11s} {r['dataset']:22s} {tag:14s} {r['kind']:18s} {msg}", file=sys.stderr,
          flush=True)


def run(args: argparse.Namespace) -> int:
    import cbm.study  # noqa: F401  (registers the study's variants: cbm bench offers the paper's too)
    from cbm import benchmark as bm
    from cbm import models
    from cbm.errors import InputError
    from cbm.heldout import protocol
    from cbm.io import benchreport as rep
    from cbm.io.inputs import read_lp_input

    out = Path(args.out)
    names = models.names()
    kinds = [k for k in args.models.split(",") if k] or names
    for k in kinds:
        models.get(k)
    if models.failed_modules():
        print(f"warning: model modules failed to import: {models.failed_modules()}", file=sys.stderr)
    size, sweep_size, repeats = args.size, args.sweep_size, args.repeats
    scenes = list(bm.DEFAULT_SCENES) if args.scenes is None and not args.lp else []
    for s in args.scenes or []:
        scenes += [x for x in s.split(",") if x]
    from cbm.synth.mitsuba3 import SCENES as MITSUBA
    from cbm.synth.scene import SCENES

    known = (*SCENES, *(f"mitsuba:{m}" for m in MITSUBA))  # mitsuba:NAME renders with Mitsuba 3 (optional extra)
    unknown = [s for s in scenes if s not in known]
    if unknown:
        raise InputError(f"--scenes: unknown scene {unknown[0]!r}; expected some of {', '.join(known)}")
    if args.quick:
        size, sweep_size, repeats = min(size, 24), min(sweep_size, 24), 1
        scenes = scenes[:1] or ([] if args.lp else ["stone"])
    src = SimSource()
    sweeps = [s for s in args.sweeps.split(",") if s] or list(bm.SWEEPS)
    for s in sweeps:
        if s not in bm.SWEEPS:
            raise InputError(f"--sweeps: unknown sweep {s!r}; known: {', '.join(bm.SWEEPS)}")
    sweep_kinds = [k for k in args.sweep_models.split(",") if k] or [k for k in bm.SWEEP_METHODS if k in names]
    if not args.only_stability:
        protocol(args.protocol)  # an unknown name is a one-line error before any work
        datasets = [bm.sim_dataset(src, s, size, args.seed, protocol=args.protocol) for s in scenes]
        for lp in args.lp:
            datasets.append(bm.holdout_split(read_lp_input(lp), Path(lp).stem))
        if not datasets:
            raise InputError("nothing to benchmark: give --scenes or --lp")
        rows = bm.run_methods(kinds, datasets, repeats=repeats, size_on_disk=_disk_bytes, progress=_progress)
        summary = bm.summarize(rows)
        rep.write_csv(rows, out / "bench.csv")
        rep.write_csv(summary, out / "bench_summary.csv")
        title = (f"{len(datasets)} datasets ({', '.join(d.name for d in datasets)}), {size}x{size} sim, "
                 f"light protocol {args.protocol}; timing medians of {repeats}")
        rep.pareto_png(summary, out / "pareto.png", title)
        print(bm.format_table(summary, title=f"Held-out accuracy vs cost; {title}; errors x255"))
        print(_size_line(summary))
    if not args.no_stability:
        sweep_rows: dict[str, list[dict[str, Any]]] = {}
        for s in sweeps:
            rs = bm.run_sweep(bm.SWEEPS[s], src, sweep_kinds, sweep_size, args.seed, quick=args.quick,
                              progress=_progress)
            sweep_rows[s] = rs
            rep.write_csv(rs, out / f"stability_{s}.csv")
            rep.sweep_png(s, rs, sweep_kinds, out / f"stability_{s}.png")
        rep.write_csv([r for rs in sweep_rows.values() for r in rs], out / "stability.csv")
        rep.stability_grid_png(sweep_rows, sweep_kinds, out / "stability.png")
        print(f"\nBreakdown points (first condition with RMSE > 2x the benign end and > 1/255), {sweep_size}x"
              f"{sweep_size}:")
        print(bm.format_breakdowns(sweep_rows, sweep_kinds))
    print(f"\nwrote {out}/")
    return 0


def _size_line(summary: list[dict[str, Any]]) -> str:
    by = {s["kind"]: s for s in summary if s.get("n_coefficients")}
    if "auto" not in by:
        return ""
    a = by["auto"]
    full = [s for k, s in by.items() if k.startswith("cbm") and k != "auto" and "interp" not in k]
    best = min(full, key=lambda s: s["rmse"]) if full else None
    line = (f"auto: {a['n_coefficients']:.1f} coefficients/pixel ({a['bytes_per_pixel']:.1f} B/px) vs PTM RGB 18 "
            f"(72 B/px), the paper's 19")
    if best is not None:
        line += (f", best full CBM {best['kind']} {best['n_coefficients']:.0f} "
                 f"({100 * a['n_coefficients'] / best['n_coefficients']:.0f}%); RMSE auto/{best['kind']} "
                 f"{a['rmse'] / best['rmse']:.3f}")
    return line
