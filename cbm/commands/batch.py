"""`cbm batch INPUTS... --out DIR [--model M] [--scheduler ...]`: one model folder per input, a summary CSV.

Each input (a session folder, an ``.lp``, a ``cbm separate`` output) is fitted into ``DIR/<input name>.cbm``
(the name of a file without its suffix). A failed input is reported in the summary and the others go on. A
rerun skips the inputs whose model folders are complete (model folders are written atomically: a fit killed
midway leaves no folder under the final name) and were fitted with the same model and held-out choice, so a
killed batch resumes where it stopped. ``DIR/summary.csv`` (input, model, heldout_rmse, fit_seconds, status)
is rewritten after each input.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

if TYPE_CHECKING:
    from cbm.data import FitInput

SUMMARY = "summary.csv"
COLUMNS = ("input", "model", "heldout_rmse", "fit_seconds", "status")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="fit many inputs, one model folder each, with a summary CSV (resumable)")
    p.add_argument("inputs", nargs="+", help="session folders, .lp files or `cbm separate` output folders")
    p.add_argument("--out", required=True, help="folder for the model folders (<input name>.cbm) and summary.csv")
    p.add_argument("--model", default="validated", help="model kind for every input (default validated)")
    p.add_argument("--scheduler", metavar="local:N|ADDRESS",
                   help="fit each input's tiles on Dask (see `cbm fit --scheduler`); default: this process")
    p.add_argument("--heldout", type=int, default=0, metavar="K",
                   help="hold out every K-th light from the fit and report the RMSE of its renders (linear)")
    p.add_argument("--black-level", type=float, default=None, help="projector black level b (0..1)")
    p.set_defaults(handler=run)


def model_name(path: str) -> str:
    """``DIR/<input name>.cbm``'s name for an input: a file's name without its suffix, a folder's name."""
    p = Path(path.rstrip("/\\") or path)
    return f"{p.stem if p.is_file() else p.name}.cbm"


def complete(folder: Path, model: str, heldout: int) -> dict[str, Any] | None:
    """The info of the model folder when it is complete and was fitted by a batch with these choices."""
    from cbm.errors import CbmError
    from cbm.io.modelfile import load_model

    if not folder.is_dir():
        return None
    try:
        m = load_model(folder)
    except (CbmError, OSError, ValueError):
        return None
    b = m.info.get("batch", {})
    return dict(m.info) if b.get("model") == model and int(b.get("heldout", 0)) == heldout else None


def run(args: argparse.Namespace) -> int:
    from cbm import models
    from cbm.errors import InputError

    models.get(args.model)  # an unknown kind fails before any fit
    if args.heldout < 0 or args.heldout == 1:
        raise InputError(f"--heldout: expected 0 (none) or K >= 2 (every K-th light), got {args.heldout}")
    out = Path(args.out)
    names = [model_name(p) for p in args.inputs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"inputs would share the model folder name(s) {', '.join(dup)} in {out}")
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        client = None
        if args.scheduler:
            from cbm.distributed import connect

            client = stack.enter_context(connect(args.scheduler))
        for path, name in zip(args.inputs, names, strict=True):
            rows.append(_one(path, out / name, args, client))
            _write_summary(out / SUMMARY, rows)
            print(f"{path}: {rows[-1]['status']}", file=sys.stderr)
    failed = [r for r in rows if str(r["status"]).startswith("failed")]
    print(out / SUMMARY)
    return 1 if failed else 0


def _one(path: str, target: Path, args: argparse.Namespace, client: Any) -> dict[str, Any]:
    """Fit one input (or skip it when its model is complete); never raises for a failure of this input."""
    from cbm.errors import CbmError

    row: dict[str, Any] = {"input": path, "model": args.model, "heldout_rmse": "", "fit_seconds": "", "status": ""}
    info = complete(target, args.model, args.heldout)
    if info is not None:
        row.update(model=info["batch"]["kind"], heldout_rmse=info["batch"].get("heldout_rmse", ""),
                   fit_seconds=info.get("fit_seconds", ""), status="skipped (complete)")
        return row
    t0 = time.perf_counter()
    try:
        from cbm.io.modelfile import save_model, staging_folder

        staged = None if client is None else staging_folder(target)  # the workers write the arrays there
        try:
            kind, rmse, model = _fit(path, args, client, staged)
            model.info["source"] = str(path)
            held = "" if rmse is None else f"{rmse:.6g}"
            model.info["batch"] = {"model": args.model, "kind": kind, "heldout": args.heldout,
                                   "heldout_rmse": held}
            save_model(model, target, staged=staged)
        finally:
            if staged is not None:  # gone once saved; a fit that failed leaves nothing
                shutil.rmtree(staged, ignore_errors=True)
        row.update(model=kind, heldout_rmse=held,
                   fit_seconds=model.info["fit_seconds"], status="fitted")
    except KeyboardInterrupt:
        raise
    except (CbmError, OSError) as exc:
        row.update(fit_seconds=round(time.perf_counter() - t0, 4), status=f"failed: {_line(exc)}")
    except Exception as exc:  # a bug met on one input: reported, and the others still get their fits
        row.update(fit_seconds=round(time.perf_counter() - t0, 4),
                   status=f"failed: internal error: {type(exc).__name__}: {_line(exc)}")
    return row


def _line(exc: BaseException) -> str:
    s = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return s.replace("\n", " ")


def _fit(path: str, args: argparse.Namespace, client: Any, staged: Path | None = None
         ) -> tuple[str, float | None, Any]:
    """(kind fitted, held-out RMSE or None, Model)."""
    import numpy as np

    from cbm.commands.fit import plain_kind
    from cbm.evaluate import rmse

    if client is not None:
        from cbm.distributed import fit_distributed, open_source

        src = open_source(path, args.black_level)
        n, separated = len(src.light_dirs), src.separated
    else:
        from cbm.distributed import banded_input
        from cbm.io.inputs import read_input

        # as `cbm fit`: a large plain .lp of TIFF/EXR files read band by band (held-out lights need it whole)
        banded = None if args.heldout else banded_input(path, plain_kind(args.model, False))
        inp = read_input(path, args.black_level) if banded is None else cast("FitInput", banded)
        n, separated = inp.n_lights, inp.separated
    kind = plain_kind(args.model, separated)  # as `cbm fit` does
    held = list(range(args.heldout - 1, n, args.heldout)) if args.heldout else []
    keep = [i for i in range(n) if i not in held]
    if held and len(keep) < 3:
        from cbm.errors import InputError

        raise InputError(f"{path}: {n} lights leave too few to fit after holding out every {args.heldout}th")
    if client is not None:
        fsrc = src.select(keep) if held else src
        model = fit_distributed(fsrc, kind, client, scratch=Path(args.out).resolve(), staged=staged)
        truth_inp = src.select(held).whole() if held else None
    else:
        from cbm.fit import fit_model

        model = fit_model(inp.lights(keep) if held else inp, kind, components="total")
        truth_inp = inp.lights(held) if held else None
    if truth_inp is None:
        return kind, None, model
    truth = truth_inp.total()
    pred = model.render(np.asarray(truth_inp.light_dirs), encoded=False)
    return kind, rmse(pred, truth), model


def _write_summary(path: Path, rows: list[dict[str, Any]]) -> None:
    """The summary CSV, replaced whole (a temporary beside it, renamed)."""
    import os

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)
