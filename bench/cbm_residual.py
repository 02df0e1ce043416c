"""CBM + residual component against the classic models on RealRTI (docs/decisions/cbm-residual.md).

    .venv/bin/python bench/cbm_residual.py [--items 2,5] [--scale 0.5]
        [--models hsh3,rbf,cbm-rti,cbm-rti-res,cbm-rti-res/response=stored,cbm-rti-res/reference=full]

The split, the scores and the data are those of ``bench/real.py`` (development items 2, 4, 5, 6, 8, 10 only;
light i held out when i % 6 == 3; PSNR of the pooled RMSE of the 8-bit sRGB renders). A model name may carry
fit options after ``/``, ``KEY=VALUE`` separated by ``/`` (``cbm-rti-res/response=stored/space=linear``);
``@linear`` as in ``bench/real.py``. Prints a table (PSNR dB, and the difference to the best of our classic
models and of relight-cli's) and writes bench/out/cbm_residual.csv.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench import real
from cbm.errors import InputError
from cbm.io.benchreport import write_csv

CLASSIC = ("ptm", "hsh3", "rbf")
# the last one: cbm-rti-res before rbf's interpolant became its reference (the physics as fitted was)
DEFAULT_MODELS = ("hsh3", "rbf", "cbm-rti", "cbm-rti@linear", "cbm-rti-res", "cbm-rti-res/response=stored",
                  "cbm-rti-res/alternatives=all/reference=full")


def parse(name: str) -> tuple[str, dict[str, Any]]:
    """``"cbm-rti-res/response=stored"`` -> ``("cbm-rti-res", {"response": "stored"})``; numbers parsed."""
    head, *pairs = name.split("/")
    opts: dict[str, Any] = {}
    for p in pairs:
        k, sep, v = p.partition("=")
        if not sep or not k:
            raise InputError(f"--models: {name!r}: options after '/' are KEY=VALUE")
        try:
            opts[k] = int(v)
        except ValueError:
            try:
                opts[k] = float(v)
            except ValueError:
                opts[k] = v
    return head, opts


def fit_score(cap: real.Capture, name: str, sel: np.ndarray) -> dict[str, Any]:
    """Fit one model name on the selected lights and score it at the others (bench/real.py's scores)."""
    from cbm.fit import fit_model

    head, opts = parse(name)
    base, _, as_lin = head.partition("@")
    kind, space = real.parse_model(base)
    t0 = time.process_time()
    w0 = time.perf_counter()
    model = fit_model(real.fit_input(cap, sel, as_linear=bool(as_lin)), kind, **space, **opts)
    cpu, wall = time.process_time() - t0, time.perf_counter() - w0
    res, _ = real.score(cap, model, ~sel)
    diag = model.meta.get("diagnostics", {})
    share = diag.get("residual_pixels")
    used = None
    if isinstance(share, dict) and share:
        used = 1.0 - share.get("none", 0) / max(1, sum(share.values()))
    return {"model": name, "psnr": res["psnr"], "ssim": res["ssim"], "rmse8": res["rmse8"],
            "rmse8_dark": res.get("rmse8_dark"), "rmse8_mid": res.get("rmse8_mid"),
            "rmse8_bright": res.get("rmse8_bright"), "fit_cpu_s": round(cpu, 2), "fit_wall_s": round(wall, 2),
            "residual_share": used, "loo_rmse": diag.get("loo_rmse")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", help="dataset cache (default $CBM_DATA or ~/.cache/cbm-rig/datasets)")
    ap.add_argument("--items", help="comma-separated development items (default: all six)")
    ap.add_argument("--models", default=",".join(DEFAULT_MODELS))
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--out", default=str(real.OUT))
    a = ap.parse_args(argv)
    try:
        items = [f"item{x}" if x.isdigit() else x for x in a.items.split(",")] if a.items else None
        caps = real.find_captures(real.data_root(a.data), items, False, print)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    caps = [c for c in caps if c[0].dataset == "RealRTI"]
    if not caps:
        print("cbm_residual: no RealRTI development item in the dataset cache; nothing to do")
        return 0
    names = [m for m in a.models.split(",") if m]
    rows: list[dict[str, Any]] = []
    for cap, every, offset in caps:
        cap = real.downscale(cap, a.scale)
        sel = ~cap.held_out(every, offset)
        got = []
        for name in names:
            try:
                r = fit_score(cap, name, sel)
            except InputError as exc:
                print(f"error: {cap.item} {name}: {exc}", file=sys.stderr)
                return 2
            r = {"item": cap.item, **r}
            got.append(r)
            print(f"  {cap.item:7s} {name:36s} {r['psnr']:6.2f} dB  cpu {r['fit_cpu_s']:7.1f} s"
                  + ("" if r["residual_share"] is None else f"  residual on {100 * r['residual_share']:.0f}%"),
                  flush=True)
        best = max((r["psnr"] for r in got if r["model"] in CLASSIC), default=float("nan"))
        ref = max(real.RELIGHT.get(real.realrti_item_number(cap.item) or -1, (float("nan"),)))
        for r in got:
            r["vs_best_classic"] = r["psnr"] - best
            r["vs_relight_best"] = r["psnr"] - ref
        rows += got
    print(f"\n| item | {' | '.join(names)} |")
    print("|---|" + "---|" * len(names))
    for item in dict.fromkeys(r["item"] for r in rows):
        cells = {r["model"]: r for r in rows if r["item"] == item}
        print(f"| {item} | " + " | ".join(f"{cells[n]['psnr']:.2f} ({cells[n]['vs_best_classic']:+.2f})"
                                          if n in cells else "" for n in names) + " |")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "cbm_residual.csv")
    print(f"(dB; in brackets: minus the best of {', '.join(c for c in CLASSIC if c in names)}) -> "
          f"{out / 'cbm_residual.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
