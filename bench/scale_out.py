"""Scale-out benchmark: one fit on a Dask LocalCluster of 2 workers against the single-process tiled fit.

    .venv/bin/python bench/scale_out.py [--megapixels 2] [--lights 30] [--kinds ptm cbm] [--workers 2]

A synthetic plain input: the built-in simulator's scene (256 px) tiled up to ``--megapixels`` and rendered
under ``--lights`` hemisphere lights, written as 16-bit TIFFs with an .lp (plain RTI: ``cbm`` fits as
``cbm-rti-res``, as `cbm fit` does; ``--kinds cbm-rti`` for the physics alone), once: kept under
bench/out/inputs/ and reused by later runs. Each fit runs
in its own child process (so each peak is its own): the local tiled fit (``cbm.fit.fit_model``, tiles on
one thread per CPU) and the distributed one (``cbm.distributed.fit_distributed`` on ``local:N``).
Reported: wall time of the fit (reading the input and writing the model folder included, the cluster's start
not; the Dask fit's workers write the model's arrays into the folder, the client commits it), the ratio to the
local fit, the CPU seconds of the fit's processes (local; client + workers: the work, which a shared machine's
load does not change as it changes wall times), peak resident memory of the fitting process (local), of the
client and of each worker (their ``VmHWM``), and whether the two models are equal (every array bitwise).
Before each fit the input's files are read through once (the page cache then holds them for both, where memory
allows; ``cache_read_s``: how long that took). Also: where the distributed fit's wall time went (the
scheduler's task stream: before the first task computes, the tasks' span, after the last; the workers' compute
seconds and idle share), the client's and the workers' CPU apart, and the load
average. Prints a table and writes bench/out/scale_out_<MP>mp_<kinds>.csv. ``--dask-only``: the
distributed fit alone (its memory at sizes where the local fit would take too long).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import cast

import numpy as np

OUT = Path(__file__).resolve().parent / "out"


def _dirs(n: int) -> np.ndarray:
    from cbm.lights import hemisphere

    ae = np.radians(np.array(hemisphere(n)))
    a, e = ae[:, 0], ae[:, 1]
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=1)


def make_input(folder: Path, megapixels: float, lights: int, tile: int = 256) -> Path:
    """The scene of ``tile`` px tiled up to about ``megapixels`` (4:3), one 16-bit TIFF per light."""
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp
    from cbm.synth.scene import make_scene

    w = int(round(np.sqrt(megapixels * 1e6 * 4 / 3)))
    h = int(round(megapixels * 1e6 / w))
    s = make_scene("stone", size=(tile, tile), seed=0)
    reps = (-(-h // tile), -(-w // tile), 1)
    names = []
    for i, x in enumerate(_dirs(lights)):
        img = np.tile(np.clip(s.direct(x) + s.global_(x), 0, 1), reps)[:h, :w]
        names.append(f"l{i:02d}.tif")
        write_image(folder / names[-1], np.round(img * 65535).astype(np.uint16), fsync=False, verify=False,
                    compression="none")
    write_lp(folder / "big.lp", names, _dirs(lights))
    return folder / "big.lp"


def cached_input(megapixels: float, lights: int) -> Path:
    """The input of ``megapixels`` x ``lights`` under bench/out/inputs/, written on first use (a 24 MP x 30
    input is 4.3 GB of TIFFs and minutes to write)."""
    folder = OUT / "inputs" / f"{megapixels:g}mp-{lights}"
    if not (folder / "complete").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        t0 = time.perf_counter()
        make_input(folder, megapixels, lights)
        (folder / "complete").write_text("", encoding="utf-8")
        print(f"input: {megapixels} MP x {lights} lights, written in {time.perf_counter() - t0:.1f}s",
              file=sys.stderr)
    return folder / "big.lp"


def _warm(kind: str) -> None:
    """What a worker of a running cluster has done before it gets a fit: imported the model code."""
    from cbm import models as registry

    registry.get(kind)


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def hwm_mb() -> float:
    """This process's peak resident memory since it started its program (``VmHWM``, MB). Not ``ru_maxrss``:
    Linux keeps that across ``execve``, so a child started from a large parent reports the parent's size."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _peak_mb() -> float:
    return hwm_mb()


def child(mode: str, lp: str, kind: str, workers: int, save: str) -> dict:
    """One fit in this (fresh) process; its model saved to ``save`` for the comparison."""
    from cbm.io.modelfile import save_model, staging_folder

    if mode in ("local", "local-whole"):
        from cbm.data import FitInput
        from cbm.distributed import banded_input
        from cbm.fit import fit_model
        from cbm.io.inputs import read_input

        t0, c0 = time.perf_counter(), _cpu_s()
        # as `cbm fit` reads it: a large .lp of TIFFs band by band (local-whole: the whole stack, as before)
        inp = cast(FitInput, (banded_input(lp, kind) if mode == "local" else None) or read_input(lp))
        read = time.perf_counter() - t0
        staged = staging_folder(save)  # as `cbm fit` does: the tiles' rows go into the model folder's files
        model = fit_model(inp, kind, staged=staged)
        save_model(model, save, staged=staged)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
        return {"wall_s": wall, "cpu_s": cpu, "peak_mb": _peak_mb(), "workers_peak_mb": [], "read_s": read}
    from distributed import get_task_stream

    from cbm.distributed import connect, fit_distributed, open_source

    with connect(f"local:{workers}") as client:
        client.run(_warm, kind)  # workers up, the model code imported, before the clock starts
        cc0, cw0 = _cpu_s(), sum(client.run(_cpu_s).values())
        t0, e0 = time.perf_counter(), time.time()
        with get_task_stream(client) as ts:  # as `cbm fit --scheduler`: the workers write the model's files
            staged = staging_folder(save)
            model = fit_distributed(open_source(lp), kind, client, staged=staged)
            save_model(model, save, staged=staged)
        wall, e1 = time.perf_counter() - t0, time.time()
        cpu_client = _cpu_s() - cc0
        cpu_workers = sum(client.run(_cpu_s).values()) - cw0
        peaks = sorted(client.run(_peak_mb).values())
    return {"wall_s": wall, "cpu_s": cpu_client + cpu_workers, "peak_mb": _peak_mb(), "workers_peak_mb": peaks,
            "tasks": model.info["scheduler"]["tasks"], "client_cpu_s": cpu_client, "workers_cpu_s": cpu_workers,
            **_phases(ts.data, e0, e1, workers)}


def _phases(records: list[dict], e0: float, e1: float, workers: int) -> dict:
    """Where a distributed fit's wall time went, from the scheduler's task stream: before the first task
    computes (opening, prepare, staging, broadcast), the span of the tasks, after the last (the last
    results' transfer, stitching), the workers' compute seconds in all, and their idle share of the span."""
    comp = [s for r in records for s in r.get("startstops", ()) if s.get("action") == "compute"]
    if not comp:
        return {}
    first, last = min(s["start"] for s in comp), max(s["stop"] for s in comp)
    busy = sum(s["stop"] - s["start"] for s in comp)
    span = last - first
    return {"before_tasks_s": first - e0, "tasks_span_s": span, "after_tasks_s": e1 - last, "compute_s": busy,
            "idle_share": 1.0 - busy / max(workers * span, 1e-9)}


def _read_through(lp: Path) -> float:
    """Read every image of the input once (seconds taken): each fit then starts with the input in the page
    cache (if memory allows), so neither pays for the disk the other did not (a 24 MP x 30 input is 4.3 GB)."""
    from cbm.io.lp import read_lp

    t0 = time.perf_counter()
    for p in read_lp(lp).paths:
        with open(p, "rb") as f:
            while f.read(1 << 24):
                pass
    return time.perf_counter() - t0


def _run_child(mode: str, lp: Path, kind: str, workers: int, save: Path) -> dict:
    cached_s = _read_through(lp)
    out = subprocess.run([sys.executable, __file__, "--child", mode, str(lp), kind, str(workers), str(save)],
                         capture_output=True, text=True, check=True)
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "cache_read_s": cached_s}


def _equal(a: Path, b: Path) -> bool:
    from cbm.io.modelfile import load_model

    x, y = load_model(a).fitted.arrays(), load_model(b).fitted.arrays()
    return sorted(x) == sorted(y) and all(np.array_equal(np.asarray(x[k]), np.asarray(y[k])) for k in x)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _, _, mode, lp_path, kind, workers, save = sys.argv
        print(json.dumps(child(mode, lp_path, kind, int(workers), save)))
        return
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--megapixels", type=float, default=2.0)
    ap.add_argument("--lights", type=int, default=30)
    ap.add_argument("--kinds", nargs="+", default=["ptm", "cbm"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dask-only", action="store_true",
                    help="only the distributed fit (its memory at sizes where the local fit takes too long)")
    ap.add_argument("--local-only", action="store_true", help="only the local fit (as `cbm fit` runs it)")
    ap.add_argument("--local-whole", action="store_true",
                    help="also the local fit from the whole image stack (how `cbm fit` read it before it read "
                         "large TIFF inputs band by band): its time and peak memory")
    a = ap.parse_args()
    if a.dask_only and a.local_only:
        ap.error("--dask-only and --local-only exclude each other")
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    lp = cached_input(a.megapixels, a.lights)
    with tempfile.TemporaryDirectory(dir=OUT) as d:
        for kind in a.kinds:
            from cbm.commands.fit import plain_kind

            k = plain_kind(kind, separated=False)  # plain input, as `cbm fit` picks
            loc = None if a.dask_only else _run_child("local", lp, k, a.workers, Path(d) / f"{k}-local.cbm")
            whole = None
            if a.local_whole:
                whole = _run_child("local-whole", lp, k, a.workers, Path(d) / f"{k}-whole.cbm")
                whole["bitwise_equal"] = None if loc is None else _equal(Path(d) / f"{k}-local.cbm",
                                                                         Path(d) / f"{k}-whole.cbm")
            extra = {} if whole is None else {"whole_s": round(whole["wall_s"], 2),
                                              "whole_cpu_s": round(whole["cpu_s"], 1),
                                              "whole_peak_mb": round(whole["peak_mb"]),
                                              "whole_equal_local": whole["bitwise_equal"]}
            if a.local_only:
                assert loc is not None
                rows.append({"kind": k, "megapixels": a.megapixels, "lights": a.lights,
                             "local_s": round(loc["wall_s"], 2), "local_cpu_s": round(loc["cpu_s"], 1),
                             "local_peak_mb": round(loc["peak_mb"]), **extra,
                             "load_avg": " ".join(f"{x:.1f}" for x in os.getloadavg())})
                continue
            dis = _run_child("dask", lp, k, a.workers, Path(d) / f"{k}-dask.cbm")
            same = None if loc is None else _equal(Path(d) / f"{k}-local.cbm", Path(d) / f"{k}-dask.cbm")
            rows.append({"kind": k, "megapixels": a.megapixels, "lights": a.lights, "workers": a.workers,
                         "tasks": dis["tasks"], "local_s": None if loc is None else round(loc["wall_s"], 2),
                         "dask_s": round(dis["wall_s"], 2),
                         "ratio": None if loc is None else round(dis["wall_s"] / loc["wall_s"], 3),
                         "local_cpu_s": None if loc is None else round(loc["cpu_s"], 1),
                         "dask_cpu_s": round(dis["cpu_s"], 1),
                         "cpu_ratio": None if loc is None else round(dis["cpu_s"] / loc["cpu_s"], 3),
                         "local_peak_mb": None if loc is None else round(loc["peak_mb"]),
                         "client_peak_mb": round(dis["peak_mb"]),
                         "worker_peak_mb": " ".join(str(round(p)) for p in dis["workers_peak_mb"]),
                         "bitwise_equal": same,
                         "local_read_s": None if loc is None else round(loc["read_s"], 2),
                         "client_cpu_s": round(dis["client_cpu_s"], 1), "workers_cpu_s": round(dis["workers_cpu_s"], 1),
                         **{k: round(dis[k], 3) for k in ("before_tasks_s", "tasks_span_s", "after_tasks_s",
                                                          "compute_s", "idle_share") if k in dis},
                         "cache_read_s": " ".join(f"{x['cache_read_s']:.1f}" for x in (loc, dis) if x is not None),
                         **extra, "load_avg": " ".join(f"{x:.1f}" for x in os.getloadavg())})
    cols = list(rows[0])
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols))
    only = "_dask" if a.dask_only else "_local" if a.local_only else ""
    csv_path = OUT / f"scale_out_{a.megapixels:g}mp_{'_'.join(a.kinds)}{only}.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    print(csv_path)


if __name__ == "__main__":
    main()
