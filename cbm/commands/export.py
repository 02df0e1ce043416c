"""`cbm export MODEL --format ptm|rti|relight|viewer --out X`: a model in the RTI world's formats, or as a
WebGL2 viewer folder over a tile pyramid (`--with OTHER` shows a second model beside it, e.g. PTM next to CBM;
`--truth CAPTURE` adds the held-out error layer)."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("export", help="write a model as .ptm, HSH .rti, a Relight/OpenLIME folder or a viewer")
    p.add_argument("model", help="model folder (cbm fit), .ptm or .rti")
    p.add_argument("--format", required=True, choices=("ptm", "rti", "relight", "viewer"))
    p.add_argument("--out", required=True, help="output file (.ptm, .rti) or folder (relight, viewer)")
    p.add_argument("--with", dest="other", help="viewer: a second model shown beside MODEL")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="viewer: bits per stored plane")
    p.add_argument("--truth", help="viewer: the capture (session, .lp or separated folder) MODEL was fitted "
                                   "on; its lights the fit did not use give the held-out error layer")
    p.add_argument("--encoding", choices=("srgb", "linear"), default="srgb",
                   help="values stored: srgb (default; what RTIViewer/Relight display as is) or linear "
                        "(exact transcoding of a PTM/HSH model)")
    p.add_argument("--ptm-format", choices=("rgb", "lrgb"), default="rgb", help="PTM_FORMAT_RGB or _LRGB")
    p.add_argument("--hsh-order", type=int, choices=(2, 3), default=3, help=".rti HSH order")
    p.add_argument("--basis", choices=("ptm", "hsh"), default=None,
                   help="relight basis (default: hsh for HSH models, else ptm)")
    p.add_argument("--colorspace", choices=("rgb", "lrgb"), default="rgb", help="relight colorspace (ptm)")
    p.add_argument("--quality", type=int, default=95, help="relight JPEG quality")
    p.add_argument("--input-encoding", choices=("srgb", "linear"), default=None,
                   help="encoding of MODEL when it is a .ptm/.rti (default srgb)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cbm.io.loaders import DecodedModel, load_any
    from cbm.transcode import refit_lights

    model = load_any(args.model, encoding=args.input_encoding)
    if args.format == "viewer":
        print(_export_viewer(args, model))
        return 0
    lights = refit_lights(model.light_dirs)
    fitted, encoding = model.fitted, args.encoding
    if isinstance(fitted, DecodedModel) and encoding == "srgb":
        fitted, encoding = fitted.inner, "linear"  # the file's values are sRGB already: transcode them as is
    out = Path(args.out)
    if args.format == "ptm":
        from cbm.io.ptm import ptm_from_model, write_ptm

        write_ptm(out, ptm_from_model(fitted, fmt=args.ptm_format, encoding=encoding,
                                      light_dirs=lights))
    elif args.format == "rti":
        from cbm.io.rti import rti_from_model, write_rti

        write_rti(out, rti_from_model(fitted, order=args.hsh_order, encoding=encoding,
                                      light_dirs=lights))
    else:
        from cbm.io.relight import write_relight

        basis = args.basis or ("hsh" if model.kind.startswith("hsh") else "ptm")
        write_relight(out, fitted, basis=basis, colorspace=args.colorspace, encoding=encoding,
                      quality=args.quality, light_dirs=lights,
                      fit_lights=model.light_dirs if len(model.light_dirs) else None)
    print(out)
    return 0


def _export_viewer(args: argparse.Namespace, model: object) -> object:
    from pathlib import Path

    from cbm.io.loaders import load_any
    from cbm.io.viewer import heldout_error, undrawn_terms, write_viewer

    models = [(Path(args.model).name, model)]
    if args.other:
        models.insert(0, (Path(args.other).name, load_any(args.other, encoding=args.input_encoding)))
    for name, m in models:
        for what in undrawn_terms(m):
            print(f"cbm: warning: viewer: {name}: not drawn: {what}; `cbm render` is exact", file=sys.stderr)
    heldout = {}
    if args.truth:
        from cbm.io.inputs import read_input

        truth = read_input(args.truth)
        heldout = {i: heldout_error(m, truth) for i, (_, m) in enumerate(models)}
    return write_viewer(args.out, models, title=f"cbm viewer: {Path(args.model).name}", bits=args.bits,
                        heldout=heldout)
