"""`cbm render MODEL --light X Y Z --out FILE` or `cbm render MODEL --lp LIGHTS.lp --out DIR`."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render a model under new light directions")
    p.add_argument("model", help="model folder written by `cbm fit`")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--light", nargs=3, type=float, action="append", metavar=("X", "Y", "Z"),
                   help="light direction (repeat for several lights, summed into one image)")
    g.add_argument("--lp", help=".lp of light directions: one image per entry, named after its file name")
    p.add_argument("--intensity", type=float, action="append", help="per --light intensity (default 1)")
    p.add_argument("--out", required=True, help="image file (--light) or folder (--lp)")
    p.add_argument("--format", choices=("png", "exr", "tif", "jpg"), default=None,
                   help="image format for --lp (default png; --light takes it from --out's extension)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from cbm.errors import InputError
    from cbm.io.images import write_image
    from cbm.io.loaders import load_any
    from cbm.render import render_for_file, render_many_for_file

    model = load_any(args.model)
    if args.light:
        lights = np.asarray(args.light, np.float64)
        k = None
        if args.intensity:
            if len(args.intensity) != len(lights):
                raise InputError(f"--intensity given {len(args.intensity)} times for {len(lights)} --light")
            bad = [v for v in args.intensity if not (np.isfinite(v) and v >= 0)]
            if bad:
                raise InputError(f"--intensity: expected a finite intensity >= 0, got {bad[0]}")
            k = np.asarray(args.intensity, np.float32)
        _warn_below_horizon(lights)
        out = Path(args.out)
        fmt = args.format or out.suffix.lstrip(".").lower() or "png"
        img = render_for_file(model, lights, fmt, k, combine=len(lights) > 1 or k is not None)[0]
        write_image(out, img)
        print(out)
        return 0
    from cbm.io.lp import read_lp

    lp = read_lp(args.lp, intensities=False)
    _warn_below_horizon(lp.directions, lp.names)
    fmt = args.format or "png"
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    for name, img in zip(lp.names, render_many_for_file(model, lp.directions, fmt), strict=True):
        write_image(folder / f"{Path(name.replace(chr(92), '/')).stem}.{fmt}", img)
    print(folder)
    return 0



def _warn_below_horizon(lights, names=()) -> None:  # type: ignore[no-untyped-def]
    import sys

    from cbm.lightcheck import horizon_warning

    w = horizon_warning(lights, names)
    if w:
        print(f"cbm: warning: {w}", file=sys.stderr)
