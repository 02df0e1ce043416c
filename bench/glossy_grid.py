"""Held-out RMSE and sharpness ratio of one model over a grid of cases: scenes x sizes x seeds x light sets x
inputs (true or separated components). The glossy-highlight study in docs/decisions/cbm-models.md uses it.

    .venv/bin/python -m bench.glossy_grid [--model cbm] [--scenes glossy] [--sizes 96,128,160] [--seeds 0,1,2]
                                          [--lights rings,dome30+8random] [--inputs true,sep] [--compare OLD.csv]

Light sets: protocols of ``cbm.heldout`` (``rings``: 30 fit lights on rings and 10 between them;
``dome30+8random``: ``cbm bench``'s 30 Fibonacci lights and 8 random held-out ones). Prints one row per case
and, per scene, the mean RMSE and how many cases have a sharpness ratio within 0.85-1.15 (issue 4's band).
``--compare`` reads an earlier run's CSV (e.g. this script copied into an older checkout's bench/ and run
there) and prints the ratios of RMSE per case. Writes bench/out/glossy_grid.csv (``--out``).
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.models import separated_input
from cbm import heldout, models
from cbm.errors import InputError
from cbm.heldout import light_split
from cbm.io.benchreport import write_csv
from cbm.synth.scene import SCENES, make_scene

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
BAND = (0.85, 1.15)


def run_case(model: str, scene: str, size: int, seed: int, lights: str, inp: str) -> dict[str, Any]:
    """One case: ``model`` on ``scene`` under light protocol ``lights``, fitted on the true (``true``) or
    separated (``sep``) components, through the evaluation core."""
    s = make_scene(scene, size=(size, size), seed=seed)
    split = light_split(lights, seed)
    case = heldout.scene_case(s, split, name=scene)
    if inp != "true":
        case = replace(case, fit=separated_input(s, split.fit, seed))
    done = heldout.run(case, model)
    r = done.metrics
    return {"scene": scene, "size": size, "seed": seed, "lights": lights, "input": inp, "model": model,
            "rmse": 255 * float(r["rmse"]), "sharpness": float(r["sharpness"]), "fit_s": done.fit_s}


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
    ap.add_argument("--lights", type=lambda t: _list(str, t), default=["rings", "dome30+8random"])
    ap.add_argument("--inputs", type=lambda t: _list(str, t), default=["true", "sep"])
    ap.add_argument("--compare", type=Path, default=None, metavar="OLD.csv")
    ap.add_argument("--out", type=Path, default=OUT / "glossy_grid.csv")
    args = ap.parse_args(argv)
    try:
        models.get(args.model)
    except InputError as exc:
        ap.error(f"--model: {exc}")
    for lights in args.lights:
        try:
            heldout.protocol(lights)
        except InputError as exc:
            ap.error(f"--lights: {exc}")
    for name, got, known in (("--scenes", args.scenes, set(SCENES)),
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
