"""`cbm eval MODEL --lp HELDOUT.lp [--json]`: render held-out lights and compare with their images."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="held-out evaluation of a model against captured images")
    p.add_argument("model", help="model folder written by `cbm fit`")
    p.add_argument("--lp", required=True, help=".lp of held-out images (not used in the fit)")
    p.add_argument("--linear", action="store_true",
                   help="compare linear values (default: the input's encoding, e.g. sRGB for JPEG sets)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import json

    from cbm.errors import InputError
    from cbm.evaluate import compare
    from cbm.io.inputs import read_lp_input
    from cbm.io.loaders import load_any
    from cbm.model import linear_to_srgb

    model = load_any(args.model)
    held = read_lp_input(args.lp)
    if held.global_ is not None:
        truth = held.total()
    else:
        truth = held.direct
    if truth.shape[1:] != tuple(model.shape):
        raise InputError(f"{args.lp}: images are {truth.shape[1:]}, the model is {tuple(model.shape)}")
    encoded = not args.linear and model.encoding == "srgb"
    pred = model.render(held.light_dirs, encoded=encoded)
    if encoded:
        truth = linear_to_srgb(truth)
    res = compare(pred, truth)
    res["kind"] = model.kind
    res["lights"] = len(held.light_dirs)
    res["units"] = "srgb" if encoded else "linear"
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        s = res
        print(f"{model.kind}: {s['lights']} held-out lights ({s['units']}, full scale 1)")
        print(f"  RMSE {s['rmse']:.5f} ({255 * s['rmse']:.2f}/255)  PSNR {s['psnr']:.2f} dB  "
              f"SSIM {s['ssim']:.4f}")
        print(f"  |err| p50 {s['p50']:.5f}  p75 {s['p75']:.5f}  p99 {s['p99']:.5f}  outliers {s['outliers']}")
        sh = s["sharpness"]
        print(f"  sharpness {'n/a' if sh is None else f'{sh:.3f}'}")
    return 0
