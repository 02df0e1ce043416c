"""relight-cli (cnr-isti-vclab/relight, C++) beside us: its fits timed and its held-out renders scored.

    .venv/bin/python -m bench.relight_cli [--items 2,5] [--bases ptm,hsh,rbf] [--data DIR] [--out bench/out]

The binary is found through ``$RELIGHT_CLI``, else ``~/.cache/cbm-rig/tools/relight-build/relight-cli/relight-cli``
(built from the upstream sources outside this repository; README "Real captures" says how). Without it every
entry point says so in one line and the script exits 0.

- :func:`fit` runs ``relight-cli -I srgb -b BASIS -p PLANES <folder with an .lp and its images> <out>`` and
  returns its CPU seconds (the child's user + system time, all its threads) and wall seconds;
- :func:`render` renders a fitted RTI folder at a light (``-L x:y:z -D out.png``) and reads the PNG back;
- :func:`heldout` is issue 15's protocol on a RealRTI item (light i held out when ``i % 6 == 3``; fit on the
  others, render each held-out light, PSNR of the RMSE over every held-out pixel, channel and light, 8-bit).

The main program scores the development items (2, 4, 5, 6, 8, 10) per basis and prints the table next to the
numbers issue 15 quoted (bench/out/relight_cli.csv); ``--speed-item N`` instead times ``cbm fit`` (the whole
CLI) against relight-cli's PTM and RBF on every image of item N (issue 17's real set; bench/out/
relight_cli_speed_itemN.csv). bench/real.py (``--relight-cli``) and bench/speed.py
(the ``relight-cli ptm`` rows) call the functions here.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
CACHE_BINARY = Path.home() / ".cache" / "cbm-rig" / "tools" / "relight-build" / "relight-cli" / "relight-cli"
# issue 15's invocation: -I srgb; PTM -p 18, HSH -p 27, RBF -p 9
PLANES = {"ptm": 18, "hsh": 27, "rbf": 9}


class RelightError(RuntimeError):
    """relight-cli failed (its exit code and last output line in the message)."""


def find_binary() -> Path | None:
    """The relight-cli executable: ``$RELIGHT_CLI`` (only it, when set), else the tools cache, else ``PATH``;
    None when none has it."""
    env = os.environ.get("RELIGHT_CLI")
    if env:
        cand = Path(env).expanduser()
        return cand if cand.is_file() and os.access(cand, os.X_OK) else None
    if CACHE_BINARY.is_file() and os.access(CACHE_BINARY, os.X_OK):
        return CACHE_BINARY
    found = shutil.which("relight-cli")
    return Path(found) if found else None


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


@dataclass(frozen=True)
class Run:
    """One relight-cli run: CPU seconds (all threads of the child) and wall seconds."""

    cpu_s: float
    wall_s: float


def _run(args: list[str], timeout: float) -> Run:
    exe = find_binary()
    if exe is None:
        raise RelightError("relight-cli not found (set $RELIGHT_CLI or build it into the tools cache)")
    c0, w0 = _children_cpu(), time.perf_counter()
    r = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout, check=False)
    run = Run(_children_cpu() - c0, time.perf_counter() - w0)
    if r.returncode != 0:
        tail = (r.stderr.strip() or r.stdout.strip()).splitlines()
        raise RelightError(f"relight-cli {' '.join(args)}: exit {r.returncode}: {tail[-1] if tail else 'no output'}")
    return run


def fit(folder: str | os.PathLike[str], out: str | os.PathLike[str], basis: str = "ptm",
        planes: int | None = None, *, timeout: float = 1800.0, extra: tuple[str, ...] = ()) -> Run:
    """Fit ``basis`` (ptm, hsh, rbf, ...) with relight-cli on a folder holding one .lp and its images.

    Parameters
    ----------
    folder : input folder (relight-cli reads the .lp in it).
    out : output folder (info.json + plane_K.jpg), created by relight-cli.
    basis, planes : ``-b`` and ``-p`` (default: issue 15's planes for the basis).
    extra : more arguments, before the folders.
    """
    p = PLANES.get(basis, 9) if planes is None else planes
    return _run(["-I", "srgb", "-b", basis, "-p", str(p), *extra, str(folder), str(out)], timeout)


def render(rti: str | os.PathLike[str], light: np.ndarray, out_png: str | os.PathLike[str],
           timeout: float = 600.0) -> np.ndarray:
    """relight-cli's render of a fitted RTI folder at one light (x, y, z): (H, W, 3) uint8 as it wrote it."""
    from cbm.io.images import read_image

    lx, ly, lz = (float(v) for v in np.asarray(light, np.float64).reshape(3))
    _run([f"-L{lx:.7f}:{ly:.7f}:{lz:.7f}", "-D", str(out_png), str(rti)], timeout)
    img = read_image(out_png)
    return np.ascontiguousarray(img[..., :3])


def fit_folder(workdir: Path, paths: list[Path], dirs: np.ndarray) -> Path:
    """A relight-cli input folder in ``workdir``: links to ``paths`` and an .lp of them with ``dirs``."""
    from cbm.io.lp import write_lp

    workdir.mkdir(parents=True, exist_ok=True)
    names = []
    for p in paths:
        link = workdir / p.name
        if not link.exists():
            link.symlink_to(p.resolve())
        names.append(p.name)
    write_lp(workdir / "fit.lp", names, dirs)
    return workdir


def planes_render(rti: Path, light_dirs: np.ndarray) -> np.ndarray:
    """A fitted PTM/HSH folder's planes (RGB) rendered in float at (M, 3) lights, 0-255 units, unclamped: what
    relight-cli's ``-L`` computes before it truncates to integers (``Rti::render`` casts with ``(int)``)."""
    from cbm.io.relight import PTM_TO_RELIGHT, read_relight_planes
    from cbm.models.hsh import hsh_basis
    from cbm.models.ptm import ptm_basis

    info, planes = read_relight_planes(rti)
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    if info.get("colorspace") != "rgb" or info.get("type") not in ("ptm", "hsh"):
        raise RelightError(f"{rti}: planes_render reads RGB ptm/hsh folders, not {info.get('type')}")
    if info["type"] == "ptm":
        b = ptm_basis(l)[:, list(PTM_TO_RELIGHT)]  # .ptm term order -> Relight's (1, u, v, u^2, uv, v^2)
    else:
        b = hsh_basis(l, 3)
    h, w, p = planes.shape
    return np.einsum("mk,hwkc->mhwc", b, planes.reshape(h, w, p // 3, 3)) * 255.0


def heldout(cap: Any, basis: str, every: int = 6, offset: int = 3, *, keep: Path | None = None
            ) -> dict[str, Any]:
    """Issue 15's held-out score of relight-cli's ``basis`` on a capture of bench/real.py (``Capture``).

    Returns psnr (of the pooled RMSE, 8-bit, of relight-cli's own renders), psnr_round (PTM/HSH: the same
    planes rendered in float and rounded to the nearest level, as ours are, instead of truncated), rmse8,
    fit_cpu_s, fit_wall_s, the renders (M, H, W, 3) uint8 and the fitted folder (under ``keep`` if given,
    else a temporary one that is removed).
    """
    from cbm.evaluate import psnr

    held = cap.held_out(every, offset)
    sel = np.flatnonzero(~held)
    with tempfile.TemporaryDirectory() as td:
        base = keep if keep is not None else Path(td)
        src = fit_folder(base / f"{cap.item}-input", [cap.paths[i] for i in sel], cap.light_dirs[sel])
        rti = base / f"{cap.item}-{basis}"
        run = fit(src, rti, basis)
        renders = np.stack([render(rti, cap.light_dirs[i], Path(td) / f"r{i}.png")
                            for i in np.flatnonzero(held)])
        rounded = (np.clip(np.round(planes_render(rti, cap.light_dirs[held])), 0, 255)
                   if basis in ("ptm", "hsh") else None)
    truth = cap.images[held][..., :3].astype(np.float64)
    r = float(np.sqrt(np.mean((renders.astype(np.float64) - truth) ** 2)))
    r_round = None if rounded is None else float(np.sqrt(np.mean((rounded - truth) ** 2)))
    return {"psnr": psnr(r / 255.0), "psnr_round": None if r_round is None else psnr(r_round / 255.0),
            "rmse8": r, "fit_cpu_s": run.cpu_s, "fit_wall_s": run.wall_s, "renders": renders,
            "rti": rti if keep is not None else None}


def speed_rows(fmt: str, lp_path: Path, repeats: int) -> list[dict[str, Any]]:
    """bench/speed.py's relight-cli rows: its PTM (``-b ptm -p 18``, all cores) on the capture's folder, best of
    ``repeats`` (CPU seconds of all its threads, and wall seconds); no rows (and one line) without the binary."""
    if find_binary() is None:
        print("relight-cli not found ($RELIGHT_CLI or the tools cache): no relight-cli rows")
        return []
    best: Run | None = None
    for _ in range(max(1, repeats)):
        with tempfile.TemporaryDirectory() as td:
            r = fit(lp_path.parent, Path(td) / "rti", "ptm")
        best = r if best is None else Run(min(best.cpu_s, r.cpu_s), min(best.wall_s, r.wall_s))
    assert best is not None
    return [{"format": fmt, "what": "relight-cli ptm", "cpu_s": best.cpu_s, "wall_s": best.wall_s}]


def speed_ratios(rows: list[dict[str, Any]]) -> list[str]:
    """Lines for bench/speed.py: each "KIND: read + fit" row of a format over relight-cli's PTM row of the same
    format (CPU and wall, measured in the same run)."""
    out = []
    for ref in (r for r in rows if r["what"] == "relight-cli ptm"):
        for r in rows:
            if r["format"] == ref["format"] and r["what"].endswith(": read + fit"):
                out.append(f"{r['format']} | {r['what']} / relight-cli ptm | CPU {r['cpu_s'] / ref['cpu_s']:.2f}x"
                           f" | wall {r['wall_s'] / ref['wall_s']:.2f}x")
    return out


def real_speed(folder: Path, models: list[str], repeats: int = 1) -> list[dict[str, Any]]:
    """Issue 17's real-set timing: ``cbm fit dirs.lp --model M`` (the whole CLI in a child process: imports,
    read, fit, write) against relight-cli's PTM and RBF on every image of one capture folder, in one run.
    Rows: what, cpu_s, wall_s (best of ``repeats``), and x_relight_ptm (CPU and wall ratios)."""
    def best(fn: Any) -> Run:
        runs = [fn() for _ in range(max(1, repeats))]
        return Run(min(r.cpu_s for r in runs), min(r.wall_s for r in runs))

    def ours(model: str) -> Run:
        with tempfile.TemporaryDirectory() as td:
            args = [sys.executable, "-m", "cbm", "fit", str(folder / "dirs.lp"), "--out", str(Path(td) / "m"),
                    "--no-progress"] + ([] if model == "default" else ["--model", model])
            c0, w0 = _children_cpu(), time.perf_counter()
            r = subprocess.run(args, capture_output=True, text=True, check=False, cwd=ROOT)
            run = Run(_children_cpu() - c0, time.perf_counter() - w0)
        if r.returncode != 0:
            raise RelightError(f"cbm fit --model {model}: exit {r.returncode}: {r.stderr.strip()[-200:]}")
        return run

    def theirs(basis: str) -> Run:
        with tempfile.TemporaryDirectory() as td:
            return fit(folder, Path(td) / "rti", basis)

    ref = {b: best(lambda b=b: theirs(b)) for b in ("ptm", "rbf")}
    runs = [(f"relight-cli {b}", r) for b, r in ref.items()]
    runs += [(f"cbm fit --model {m}", best(lambda m=m: ours(m))) for m in models]
    return [{"what": what, "cpu_s": r.cpu_s, "wall_s": r.wall_s, "cpu_x_relight_ptm": r.cpu_s / ref["ptm"].cpu_s,
             "wall_x_relight_ptm": r.wall_s / ref["ptm"].wall_s} for what, r in runs]


def main(argv: list[str] | None = None) -> int:
    from bench.real import DEV_ITEMS, RELIGHT, data_root, read_realrti_item
    from cbm.errors import InputError
    from cbm.io.benchreport import write_csv

    ap = argparse.ArgumentParser(prog="python -m bench.relight_cli", description=__doc__.split("\n")[0])
    ap.add_argument("--items", default=",".join(map(str, DEV_ITEMS)), help="RealRTI development items")
    ap.add_argument("--bases", default="ptm,hsh,rbf")
    ap.add_argument("--data", help="dataset cache (default $CBM_DATA or ~/.cache/cbm-rig/datasets)")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--speed-item", type=int, help="instead: time cbm fit against relight-cli on every image of "
                                                   "this RealRTI development item (issue 17's real set)")
    ap.add_argument("--speed-models", default="ptm,hsh3,default", help="models for --speed-item")
    a = ap.parse_args(argv)
    if find_binary() is None:
        print("bench/relight_cli.py: relight-cli not found ($RELIGHT_CLI or the tools cache, README "
              "'Real captures'); skipped")
        return 0
    bases = [b.strip() for b in a.bases.split(",") if b.strip()]
    rows: list[dict[str, Any]] = []
    root = data_root(a.data) / "RealRTI"
    try:
        if a.speed_item is not None:
            if a.speed_item not in DEV_ITEMS:
                raise InputError(f"--speed-item: item{a.speed_item} is not a development item {DEV_ITEMS}")
            folder = root / f"item{a.speed_item}"
            if not (folder / "dirs.lp").is_file():
                print(f"RealRTI item{a.speed_item}: not in {root}; skipped")
                return 0
            srows = real_speed(folder, [m.strip() for m in a.speed_models.split(",") if m.strip()])
            print(f"item{a.speed_item}, every image: what | CPU s | wall s | CPU x relight-cli ptm | wall x")
            for r in srows:
                print(f"{r['what']} | {r['cpu_s']:.2f} | {r['wall_s']:.2f} | {r['cpu_x_relight_ptm']:.2f}x"
                      f" | {r['wall_x_relight_ptm']:.2f}x")
            print(write_csv(srows, Path(a.out) / f"relight_cli_speed_item{a.speed_item}.csv"))
            return 0
        items = [int(s) for s in a.items.split(",") if s.strip()]
        for num in items:
            folder = root / f"item{num}"
            if not (folder / "dirs.lp").is_file():
                print(f"RealRTI item{num}: not in {root}; skipped")
                continue
            cap = read_realrti_item(folder)
            for basis in bases:
                res = heldout(cap, basis)
                ref = dict(zip(("ptm", "hsh", "rbf"), RELIGHT.get(num, (None,) * 3), strict=True)).get(basis)
                rows.append({"item": num, "basis": basis, "psnr": res["psnr"], "psnr_round": res["psnr_round"],
                             "rmse8": res["rmse8"],
                             "issue15_psnr": ref, "fit_cpu_s": res["fit_cpu_s"], "fit_wall_s": res["fit_wall_s"]})
                rnd = "" if res["psnr_round"] is None else f", rounded {res['psnr_round']:.2f}"
                print(f"  item{num:<3d} {basis:4s} PSNR {res['psnr']:6.2f} dB{rnd} (issue 15: "
                      f"{'-' if ref is None else f'{ref:.2f}'})  fit {res['fit_wall_s']:.1f} s wall, "
                      f"{res['fit_cpu_s']:.1f} s CPU")
    except (InputError, RelightError, ValueError) as exc:
        print(f"bench/relight_cli.py: {exc}", file=sys.stderr)
        return 2
    if rows:
        print(write_csv(rows, Path(a.out) / "relight_cli.csv"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
