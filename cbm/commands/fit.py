"""`cbm fit INPUT --model KIND --out MODEL`: fit a relighting model to a session or an .lp of images."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

if TYPE_CHECKING:
    from cbm.data import FitInput
    from cbm.model import Model


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit a model (validated by default; ptm, hsh3, rbf, cbm...) to a capture")
    p.add_argument("input", help="a session folder, an .lp of images or of pattern folders, or the output "
                   "folder of `cbm separate`")
    p.add_argument("--model", default="validated",
                   help="model kind (see `cbm fit --list`); default validated: each region gets the candidate "
                        "(cbm, ptm, hsh3, rbf) that best predicts held-out lights")
    p.add_argument("--out", help="model folder to write")
    p.add_argument("--black-level", type=float, default=None, help="projector black level b (0..1)")
    p.add_argument("--components", choices=("total", "separate"), default="total",
                   help="baselines on separated input: fit direct+global (default) or each apart")
    p.add_argument("--space", choices=("encoded", "linear"), default=None,
                   help="baselines (ptm, hsh, rbf): fit the stored encoded values (default for 8-bit sRGB "
                        "inputs, as RTIBuilder/Relight do) or linear values")
    add_target_argument(p)
    p.add_argument("--scheduler", metavar="local:N|ADDRESS",
                   help="fit the tiles on Dask: local:N starts a LocalCluster of N workers, ADDRESS is a running "
                        "scheduler (tcp://host:8786); needs cbm-rig[dask]. Default: this process")
    p.add_argument("--list", action="store_true", help="list the model kinds and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


TARGETS = ("dome", "captured")  # cbm.models.validated.TARGETS (not imported here: the CLI starts without numpy)


def add_target_argument(p: argparse.ArgumentParser) -> None:
    """``--target dome|captured``: where the validated fit scores its candidates (``cbm fit``, ``rig capture
    --fit``, ``rig replay --fit``); read it with :func:`target_option`."""
    p.add_argument("--target", choices=TARGETS, default=None,
                   help="validated fit: score each candidate at a new light anywhere on the dome (dome, the "
                        "default: interactive relighting) or one light spacing from the captured ones (captured: "
                        "the K-fold error, for new lights like held-out captured ones)")


def target_option(model: str, target: str | None) -> dict[str, Any]:
    """The fit option of ``--target`` (``{}`` when not given); a one-line :class:`InputError` when ``model``
    is not the validated fit, which alone scores candidates."""
    from cbm.errors import InputError

    if target is None:
        return {}
    if model != "validated":
        raise InputError(f"--target applies to the validated fit (the default --model), not {model!r}")
    return {"target": target}


def plain_kind(model: str, separated: bool) -> str:
    """The kind ``--model`` fits: ``cbm`` on plain (not separated) images is ``cbm-rti-res``, the physics with
    a global term fitted jointly with the base, completed per pixel by a kernel residual chosen against rbf's
    own interpolant (docs/decisions/real-captures.md); ``cbm-rti`` (the physics alone) stays selectable by
    name. `cbm fit` and `cbm batch` both map it here."""
    from cbm.models.validated import PLAIN_CBM  # the default's plain-image CBM candidates, this one first

    return PLAIN_CBM[0] if model == "cbm" and not separated else model


def run(args: argparse.Namespace) -> int:
    from cbm import models
    from cbm.errors import InputError

    if args.list:
        for name in models.names():
            print(f"{name:20s} {models.get(name).description}")
        return 0
    if not args.out:
        raise InputError("--out MODEL is required")
    models.get(args.model)  # unknown kinds fail before reading the input
    from cbm.fit import fit_model
    from cbm.io.inputs import read_input
    from cbm.io.modelfile import save_model

    space = {} if args.space is None else {"space": args.space}
    if space and models.get(args.model).input != "image":
        raise InputError(f"--space applies to the single-stack baselines (ptm, hsh, rbf), not {args.model!r}")
    opts = {**space, **target_option(args.model, args.target)}
    streamed = None
    if not args.scheduler and not opts and args.components == "total":
        from cbm.stream import fit_streamed  # ptm/hsh on 8-bit sRGB files: no image stack (issue 17)

        streamed = fit_streamed(args.input, args.model)
    if streamed is not None:
        light_dirs, names, separated = streamed.light_dirs, streamed.names, False
    elif args.scheduler:
        from cbm.distributed import open_source

        src = open_source(args.input, args.black_level)
        light_dirs, names, separated = src.light_dirs, src.names, src.separated
    else:
        from cbm.distributed import banded_input

        # a large plain .lp of TIFF/EXR files is read band by band as the tiles are fitted, not held whole
        banded = banded_input(args.input, plain_kind(args.model, False)) if args.components == "total" else None
        inp = read_input(args.input, args.black_level) if banded is None else cast("FitInput", banded)
        if banded is not None:
            logging.getLogger("cbm").info("reading %s band by band (a %.1f GB stack, not held whole)", args.input,
                                          len(inp.light_dirs) * math.prod(inp.shape) * 4 / 1e9)
        light_dirs, names, separated = inp.light_dirs, inp.names, inp.separated
    from cbm.lightcheck import light_set_warnings

    warnings = light_set_warnings(light_dirs, names)
    for w in warnings:
        print(f"cbm: warning: {w}", file=sys.stderr)
    kind = plain_kind(args.model, separated)
    if kind != args.model:
        print(f"cbm: input is not separated (plain images): fitting {kind}", file=sys.stderr)

    # the model folder's arrays are written in its staging folder as the tiles complete (by this process, or
    # by the workers with --scheduler), so the fit never holds the model as well as the input
    staged: Path | None = None

    def fit_it(**kw: Any) -> Model:
        nonlocal staged
        from cbm.io.modelfile import staging_folder

        if not args.scheduler:
            staged = staging_folder(args.out)
            return fit_model(inp, kind, components=args.components, staged=staged, **opts, **kw)
        from cbm.distributed import connect, fit_distributed

        with connect(args.scheduler) as client:
            staged = staging_folder(args.out)
            return fit_distributed(src, kind, client, components=args.components, **opts,
                                   scratch=Path(args.out).resolve().parent, staged=staged, **kw)

    try:
        if streamed is not None:
            model = streamed
        elif args.no_progress or not sys.stderr.isatty():
            model = fit_it()
        else:
            from rich.progress import Progress

            with Progress(transient=True) as bar:
                task = bar.add_task(f"fitting {kind}", total=None)
                model = fit_it(progress=lambda done, total: bar.update(task, completed=done, total=total))
        model.info["source"] = str(args.input)
        model.info["warnings"] = warnings
        path = save_model(model, args.out, staged=staged)
    finally:
        if staged is not None:  # renamed into place once saved; a fit or save that failed leaves none
            import shutil

            shutil.rmtree(staged, ignore_errors=True)
    fb = model.diagnostics.get("fallback_pixels")
    logging.getLogger("cbm").info("fitted %s in %.2fs%s", model.kind, model.info["fit_seconds"],
                                  f"; fallbacks {fb}" if fb else "")
    if model.kind == "validated":
        from cbm.models.validated import summary_line

        print(summary_line(model), file=sys.stderr)
    print(path)
    return 0
