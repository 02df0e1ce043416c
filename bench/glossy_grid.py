"""Held-out RMSE and sharpness ratio of one model over a grid of cases: scenes x sizes x seeds x light sets x
inputs (true or separated components). The glossy-highlight study in docs/decisions/cbm-models.md uses it.

    .venv/bin/python bench/glossy_grid.py [--model cbm] [--scenes glossy] [--sizes 96,128,160] [--seeds 0,1,2]
                                          [--lights rings,dome] [--inputs true,sep] [--compare OLD.csv]

Light sets: ``rings`` = bench/cbm_study.py's 30 fit lights and 10 between them; ``dome`` = bench/models.py's
30 Fibonacci lights and 10 random held-out ones. Prints one row per case and, per scene, the mean RMSE and
how many cases have a sharpness ratio within 0.85-1.15 (issue 4's band). ``--compare`` reads an earlier run's
CSV (e.g. this script copied into an older checkout's bench/ and run there) and prints the ratios of RMSE per
case. Writes bench/out/glossy_grid.csv (``--out``).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

import cbm_study  # noqa: E402
import models as bench_models  # noqa: E402

from cbm.data import make_fit_input  # noqa: E402
from cbm.evaluate import compare  # noqa: E402
from cbm.fit import fit_model  # noqa: E402
from cbm.io.benchreport import write_csv  # noqa: E402

OUT = ROOT / "bench" / "out"
BAND = (0.85, 1.15)


def light_sets(name: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    if name == "rings":
        return cbm_study.fit_lights(), cbm_study.test_lights()
    return bench_models.dome(30), bench_models.heldout(10, seed)


def run_case(model: str, scene: str, size: int, seed: int, lights: str, inp: str) -> dict[str, Any]:
    from cbm.synth.capture import separated_captures
    from cbm.synth.scene import make_scene

    s = make_scene(scene, size=(size, size), seed=seed)
    lf, lh = light_sets(lights, seed)
    truth = np.stack([s.direct(x) + s.global_(x) for x in lh]).astype(np.float32)
    shadow = np.stack([s.visibility(x) < 0.5 for x in lh])
    if inp == "true":
        fi = make_fit_input(lf, np.stack([s.direct(x) for x in lf]), np.stack([s.global_(x) for x in lf]))
    else:
        c = separated_captures(s, lf, seed=seed)
        fi = make_fit_input(lf, c.direct, c.global_, c.valid, reasons=c.reasons)
    t0 = time.perf_counter()
    m = fit_model(fi, model)
    fit_s = time.perf_counter() - t0
    r = compare(m.render(lh, encoded=False), truth, shadow)
    return {"scene": scene, "size": size, "seed": seed, "lights": lights, "input": inp, "model": model,
            "rmse": 255 * float(r["rmse"]), "sharpness": float(r["sharpness"]), "fit_s": fit_s}


def _list(kind: type, text: str) -> list[Any]:
    try:
        out = [kind(x) for x in text.split(",") if x.strip()]
    except ValueError:
        out = []
    if not out:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="cbm")
    ap.add_argument("--scenes", type=lambda t: _list(str, t), default=["glossy"])
    ap.add_argument("--sizes", type=lambda t: _list(int, t), default=[96, 128, 160])
    ap.add_argument("--seeds", type=lambda t: _list(int, t), default=[0, 1, 2])
    ap.add_argument("--lights", type=lambda t: _list(str, t), default=["rings", "dome"])
    ap.add_argument("--inputs", type=lambda t: _list(str, t), default=["true", "sep"])
    ap.add_argument("--compare", type=Path, default=None, metavar="OLD.csv")
    ap.add_argument("--out", type=Path, default=OUT / "glossy_grid.csv")
    args = ap.parse_args(argv)
    from cbm import models
    from cbm.errors import InputError
    from cbm.synth.scene import SCENES

    try:
        models.get(args.model)
    except InputError as exc:
        ap.error(f"--model: {exc}")
    for name, got, known in (("--scenes", args.scenes, set(SCENES)), ("--lights", args.lights, {"rings", "dome"}),
                             ("--inputs", args.inputs, {"true", "sep"})):
        bad = [x for x in got if x not in known]
        if bad:
            ap.error(f"{name}: unknown {bad}; expected some of {sorted(known)}")
    if min(args.sizes) < 16:
        ap.error(f"--sizes: expected sizes >= 16, got {args.sizes}")
    old: dict[tuple[str, ...], float] = {}
    if args.compare is not None:
        if not args.compare.is_file():
            ap.error(f"--compare: {args.compare}: no such file")
        with open(args.compare, newline="") as f:
            for r in csv.DictReader(f):
                old[(r["scene"], r["size"], r["seed"], r["lights"], r["input"])] = float(r["rmse"])
    rows = []
    for sc in args.scenes:
        for size in args.sizes:
            for seed in args.seeds:
                for ls in args.lights:
                    for inp in args.inputs:
                        r = run_case(args.model, sc, size, seed, ls, inp)
                        key = (sc, str(size), str(seed), ls, inp)
                        vs = f"  x old {r['rmse'] / old[key]:.3f}" if key in old else ""
                        print(f"  {sc:7s} {size:4d} seed {seed} {ls:5s} {inp:4s} rmse {r['rmse']:7.3f} "
                              f"sharpness {r['sharpness']:5.2f}{vs}", flush=True)
                        rows.append(r)
    write_csv(rows, args.out)
    print(f"\n{args.model}: per scene, mean held-out RMSE (8-bit) and cases with sharpness in {BAND[0]}-{BAND[1]}")
    for sc in args.scenes:
        rs = [r for r in rows if r["scene"] == sc]
        sh = [r["sharpness"] for r in rs]
        inb = sum(BAND[0] <= x <= BAND[1] for x in sh)
        line = (f"  {sc:7s} cases {len(rs):3d}  rmse {np.mean([r['rmse'] for r in rs]):7.3f}  "
                f"sharpness {min(sh):.2f}-{max(sh):.2f}, in band {inb}/{len(rs)}")
        ratios = [r["rmse"] / old[k] for r in rs
                  if (k := (sc, str(r["size"]), str(r["seed"]), r["lights"], r["input"])) in old]
        if ratios:
            lower = sum(x < 1 for x in ratios)
            line += f"  vs old: mean rmse ratio {np.mean(ratios):.3f}, lower in {lower}/{len(ratios)}"
        print(line)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
