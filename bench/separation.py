"""Direct/global separation against the simulator's ground truth: accuracy, stability, throughput.

One command: ``.venv/bin/python -m bench.separation [--size 192] [--sweep-size 128] [--tp-size 512]``.

1. Accuracy: relative error ||est - true|| / ||true|| of direct and global (all pixels, masked ones
   included) per scene, averaged over three lights (elevations 70, 50, 30 deg), max/min vs least squares,
   at the simulator's default optics (squares 8 px, defocus 0.6 px, black level 0.02, full well 20000 e-).
   Targets on scenes without sub-checker scattering: direct <= 3 %, global <= 6 %.
2. Stability: the same errors while one parameter moves away from the default -- black level b (0..0.1),
   blur sigma (0..s/2), noise (full well), K (number of shifted patterns), exposure (saturation) and arm
   jitter (frames taken before the arm settled) -- on two scenes. A method *breaks down* at the first value
   where it misses a target; the charts mark those points and the warnings that fired.
3. Throughput: seconds to separate one light's frames against seconds to read the same frames from disk
   (16-bit TIFF as `rig capture` writes them, and PNG): the ratio, target <= 1.5. Also `cbm separate`'s
   whole pipeline on an .lp of pattern folders (read + separate + write EXRs) against reading alone.

Writes bench/out/separation_accuracy.csv, separation_sweeps.csv, separation_sweeps.png,
separation_throughput.csv.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from cbm.io.images import read_image, to_float, write_image
from cbm.patterns import Pattern, PatternConfig
from cbm.separation import separate
from cbm.synth.capture import SimOptics, SimStack, projector_coords, simulate_frame, simulate_stack
from cbm.synth.scene import SCENES, Scene, light_dir, make_scene

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
TARGET_DIRECT, TARGET_GLOBAL = 0.03, 0.06
SQUARE = 8
LIGHTS = ((30.0, 70.0), (150.0, 50.0), (270.0, 30.0))
METHODS = ("maxmin", "lstsq")


def rel(est: np.ndarray, true: np.ndarray) -> float:
    n = float(np.linalg.norm(true))
    return float(np.linalg.norm(est - true) / n) if n > 0 else float("nan")


def patterns(k: int = 8) -> list[Pattern]:
    """Shift sets of a square-8 checkerboard with K patterns (K = 2: one complementary pair)."""
    if k == 2:
        return [Pattern("p0", "checker", SQUARE, 0, 0), Pattern("p1", "checker", SQUARE, 0, SQUARE)]
    if k == 4:
        return [Pattern(f"p{i}", "checker", SQUARE, 0, dy) for i, dy in enumerate(range(0, 2 * SQUARE, 4))]
    step = {8: 4, 32: 2, 128: 1}[k]
    return PatternConfig(square=SQUARE, step=step).patterns()


def run_methods(ss: SimStack, frames: np.ndarray | None = None, scale: float = 1.0) -> dict[str, dict[str, Any]]:
    out = {}
    for m in (*METHODS, "auto"):
        r = separate(ss.frames if frames is None else frames, white=ss.white, black=ss.black,
                     ambient=ss.ambient, lit_fraction=ss.lit_fraction, method=m)
        out[m] = {"direct": rel(r.direct, ss.direct * scale), "global": rel(r.global_, ss.global_ * scale),
                  "mask": 1.0 - float(r.valid.mean()), "warnings": "|".join(r.info["warning_codes"]),
                  "used": r.info["method"]}
    return out


# ---- 1. accuracy -------------------------------------------------------------------------------------------
def accuracy(size: int) -> list[dict[str, Any]]:
    rows = []
    for name in SCENES:
        scene = make_scene(name, (size, size), seed=0)
        acc: dict[str, list[dict[str, Any]]] = {m: [] for m in METHODS}
        warns: set[str] = set()
        for i, (az, el) in enumerate(LIGHTS):
            ss = simulate_stack(scene, light_dir(az, el), patterns(8), seed=i)
            res = run_methods(ss)
            for m in METHODS:
                acc[m].append(res[m])
            warns.update(w for w in res["auto"]["warnings"].split("|") if w)
        sub = bool(scene.params.get("subchecker_scatter"))
        row: dict[str, Any] = {"scene": name, "subchecker_scatter": sub}
        for m in METHODS:
            row[f"{m}_direct"] = float(np.mean([a["direct"] for a in acc[m]]))
            row[f"{m}_global"] = float(np.mean([a["global"] for a in acc[m]]))
            row[f"{m}_mask"] = float(np.mean([a["mask"] for a in acc[m]]))
        row["warnings"] = "|".join(sorted(warns))
        row["lstsq_beats_maxmin"] = (row["lstsq_direct"] < row["maxmin_direct"]
                                     and row["lstsq_global"] < row["maxmin_global"])
        row["meets_target"] = (row["lstsq_direct"] <= TARGET_DIRECT and row["lstsq_global"] <= TARGET_GLOBAL)
        rows.append(row)
    return rows


# ---- 2. stability sweeps -----------------------------------------------------------------------------------
def jittered(scene: Scene, l_azel: tuple[float, float], jitter_deg: float, seed: int) -> tuple[SimStack, np.ndarray]:
    """The truth/lit fractions of a settled capture, and frames whose light wobbles by ~jitter_deg."""
    ss = simulate_stack(scene, light_dir(*l_azel), patterns(8), seed=seed)
    opt, rng = SimOptics(), np.random.default_rng(seed + 100)
    frames = []
    for p in patterns(8):
        l = light_dir(l_azel[0] + jitter_deg * rng.normal(), l_azel[1] + jitter_deg * rng.normal())
        frames.append(simulate_frame(scene, l, p, opt, seed, coords=projector_coords(scene, l, opt)))
    return ss, np.asarray(frames, np.float32) / 65535.0


SWEEPS: dict[str, tuple[str, list[float]]] = {
    "black_level": ("projector black level b", [0.0, 0.01, 0.02, 0.04, 0.06, 0.08, 0.1]),
    "blur": ("blur sigma / square", [0.0, 1 / 16, 1 / 8, 3 / 16, 1 / 4, 3 / 8, 1 / 2]),
    "noise": ("shot noise sigma at full scale (1/sqrt(full well))",
              [1 / np.sqrt(f) for f in (200000.0, 50000.0, 20000.0, 5000.0, 2000.0, 800.0, 300.0)]),
    "K": ("number of shifted patterns K", [2, 4, 8, 32, 128]),
    "exposure": ("exposure gain (1 = default; saturation above)", [1.0, 1.5, 2.0, 2.5, 3.0, 4.0]),
    "jitter": ("arm jitter between frames (deg)", [0.0, 0.05, 0.1, 0.2, 0.4]),
}


def sweep_stack(scene: Scene, sweep: str, v: float, seed: int) -> tuple[SimStack, np.ndarray | None, float]:
    l = (30.0, 50.0)
    if sweep == "jitter":
        ss, frames = jittered(scene, l, v, seed)
        return ss, frames, 1.0
    opt: dict[str, Any] = {}
    k = 8
    if sweep == "black_level":
        opt["black_level"] = v
    elif sweep == "blur":
        opt["defocus_px"] = v * SQUARE
    elif sweep == "noise":
        opt["full_well"] = 1.0 / v**2
        opt["read_noise"] = 4.0 * np.sqrt(opt["full_well"] / 20000.0)
    elif sweep == "K":
        k = int(v)
    elif sweep == "exposure":
        opt["gain"] = v
    ss = simulate_stack(scene, light_dir(*l), patterns(k), seed=seed, optics=SimOptics(**opt))
    return ss, None, float(opt.get("gain", 1.0))


def sweeps(size: int, scenes: tuple[str, ...]) -> list[dict[str, Any]]:
    rows = []
    for name in scenes:
        scene = make_scene(name, (size, size), seed=0)
        for sweep, (_, values) in SWEEPS.items():
            for v in values:
                ss, frames, scale = sweep_stack(scene, sweep, v, seed=1)
                res = run_methods(ss, frames, scale)
                for m, r in res.items():
                    rows.append({"scene": name, "sweep": sweep, "value": float(v), "method": m,
                                 "err_direct": r["direct"], "err_global": r["global"], "mask": r["mask"],
                                 "warnings": r["warnings"], "used": r["used"]})
    return rows


DEFAULTS = {"black_level": 0.02, "blur": 0.6 / SQUARE, "noise": 1 / np.sqrt(20000.0), "K": 8, "exposure": 1.0,
            "jitter": 0.0}


def breakdowns(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Where each method misses a target (direct 3 %, global 6 %): ``breaks_at`` is the first such value
    going away from the default, on the harsher side (for K: both ways, the nearest to 8)."""
    out = []
    keys = sorted({(r["scene"], r["sweep"], r["method"]) for r in rows})
    for scene, sweep, method in keys:
        sel = sorted((r for r in rows if (r["scene"], r["sweep"], r["method"]) == (scene, sweep, method)),
                     key=lambda r: r["value"])
        miss = [r["value"] for r in sel if r["err_direct"] > TARGET_DIRECT or r["err_global"] > TARGET_GLOBAL]
        d0 = DEFAULTS[sweep]
        harsher = [v for v in miss if v >= d0] if sweep != "K" else miss
        first = min(harsher, key=lambda v: abs(np.log(v / d0)) if sweep == "K" else v - d0, default=None)
        warned = next((r for r in sel if r["warnings"] and r["value"] >= d0), None)
        out.append({"scene": scene, "sweep": sweep, "method": method, "breaks_at": first,
                    "misses_at": " ".join(f"{v:.4g}" for v in miss),
                    "first_warning_at": None if warned is None else warned["value"],
                    "first_warning": None if warned is None else warned["warnings"]})
    return out


def chart(rows: list[dict[str, Any]], bd: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    scenes = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(2, len(SWEEPS), figsize=(4.2 * len(SWEEPS), 7.5), squeeze=False)
    colors = {"maxmin": "tab:orange", "lstsq": "tab:blue", "auto": "tab:green"}
    styles = dict(zip(scenes, ("-", "--", ":"), strict=False))
    for j, (sweep, (label, _)) in enumerate(SWEEPS.items()):
        for i, (key, target) in enumerate((("err_direct", TARGET_DIRECT), ("err_global", TARGET_GLOBAL))):
            ax = axes[i][j]
            for scene in scenes:
                for m in ("maxmin", "lstsq", "auto"):
                    sel = sorted((r for r in rows if r["scene"] == scene and r["sweep"] == sweep
                                  and r["method"] == m), key=lambda r: r["value"])
                    if m == "auto" and all(r["used"] == "lstsq" for r in sel):
                        continue  # auto = lstsq everywhere: the same line
                    xs = [r["value"] for r in sel]
                    ys = [max(r[key], 1e-4) for r in sel]
                    ax.plot(xs, ys, styles[scene], color=colors[m], marker="o", ms=3,
                            label=f"{m} ({scene})")
                    wx = [r["value"] for r in sel if r["warnings"]]
                    wy = [max(r[key], 1e-4) for r in sel if r["warnings"]]
                    ax.scatter(wx, wy, marker="x", s=40, color="k", zorder=5)
                    b = next((x for x in bd if (x["scene"], x["sweep"], x["method"]) == (scene, sweep, m)), None)
                    if b and b["breaks_at"] is not None and m != "auto":
                        ax.axvline(b["breaks_at"], color=colors[m], ls=styles[scene], lw=0.8, alpha=0.6)
                    mx = [r["value"] for r in sel if r[key] > target]
                    my = [max(r[key], 1e-4) for r in sel if r[key] > target]
                    ax.scatter(mx, my, marker="o", s=60, facecolors="none", edgecolors="red", zorder=4)
            ax.axhline(target, color="gray", lw=0.8, ls="-.")
            ax.set_yscale("log")
            if sweep in ("noise", "K"):
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel(label, fontsize=8)
            ax.set_ylabel(f"relative error, {key[4:]}", fontsize=8)
            ax.tick_params(labelsize=7)
            if i == 0 and j == 0:
                ax.legend(fontsize=6)
    fig.suptitle("cbm.separation stability on the simulator (x: a warning fired; red ring: target missed; "
                 "vertical line: breakdown; dash-dot: target)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- 3. throughput -----------------------------------------------------------------------------------------
def best_of(fn: Callable[[], object], n: int = 5) -> float:
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def interleaved(jobs: dict[str, Callable[[], object]], n: int = 7) -> dict[str, float]:
    """Best-of-n seconds of each job, the jobs taking turns so that a busy machine slows all of them alike."""
    best = dict.fromkeys(jobs, float("inf"))
    for fn in jobs.values():  # warm-up (imports, caches)
        fn()
    for _ in range(n):
        for name, fn in jobs.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def read_all(paths: list[Path]) -> list[np.ndarray]:
    return [to_float(read_image(p)) for p in paths]


def throughput(size: int) -> list[dict[str, Any]]:
    scene = make_scene("stone", (size, size), seed=0)
    ss = simulate_stack(scene, light_dir(30.0, 50.0), patterns(8), seed=0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        imgs = [*ss.frames, ss.white, ss.black, ss.ambient]
        for ext in ("tif", "png"):
            paths = []
            for k, f in enumerate(imgs):
                p = d / f"{k}.{ext}"
                write_image(p, np.round(np.clip(f, 0, 1) * 65535).astype(np.uint16))
                paths.append(p)
            jobs: dict[str, Callable[[], object]] = {"read": partial(read_all, list(paths))}
            for m in METHODS:
                jobs[m] = partial(separate, ss.frames, white=ss.white, black=ss.black, ambient=ss.ambient,
                                  lit_fraction=ss.lit_fraction if m == "lstsq" else None, method=m)
            best = interleaved(jobs)
            for m in METHODS:
                rows.append({"what": f"separate {m}", "format": ext, "size": size, "frames": len(imgs),
                             "read_s": best["read"], "work_s": best[m], "ratio": best[m] / best["read"]})
        # the CLI pipeline: an .lp of pattern folders -> EXR components (reads overlap separation)
        from cbm.commands.separate import plan_input, separate_to_folder

        lights = 4
        folder_paths = []
        rows_lp = []
        for i in range(lights):
            f = d / f"L{i}"
            f.mkdir()
            for k, img in enumerate(ss.frames):
                write_image(f / f"c{k}.tif", np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16))
            for nm, img in (("white", ss.white), ("black", ss.black), ("off", ss.ambient)):
                write_image(f / f"{nm}.tif", np.round(np.clip(img, 0, 1) * 65535).astype(np.uint16))
            folder_paths += sorted(f.iterdir())
            rows_lp.append(f"L{i} 0 0 1")
        (d / "x.lp").write_text(f"{lights}\n" + "\n".join(rows_lp) + "\n")
        t_read = best_of(partial(read_all, folder_paths), 2)
        t_cli = best_of(lambda: separate_to_folder(plan_input(d / "x.lp"), d / "out"), 2)
        rows.append({"what": "cbm separate pipeline (read+separate+write EXR)", "format": "tif", "size": size,
                     "frames": len(folder_paths), "read_s": t_read, "work_s": t_cli, "ratio": t_cli / t_read})
    return rows


# ---- main ----------------------------------------------------------------------------------------------------
def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=192, help="image size of the accuracy runs (default 192)")
    ap.add_argument("--sweep-size", type=int, default=128, help="image size of the sweeps (default 128)")
    ap.add_argument("--tp-size", type=int, default=512, help="image size of the throughput runs (default 512)")
    ap.add_argument("--sweep-scenes", default="stone,matte", help="scenes of the sweeps (default stone,matte)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: accuracy,sweeps,throughput")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    skip = set(filter(None, args.skip.split(",")))
    t0 = time.perf_counter()

    if "accuracy" not in skip:
        acc = accuracy(args.size)
        write_csv(OUT / "separation_accuracy.csv", acc)
        print(f"\n== accuracy ({args.size}x{args.size}, lights at el 70/50/30, default optics); "
              f"relative error, all pixels")
        print(f"{'scene':8s} {'sub-chk':7s} {'maxmin d':>9s} {'maxmin g':>9s} {'lstsq d':>8s} {'lstsq g':>8s} "
              f"{'mask':>6s}  {'ls<mm':5s} {'target':6s} warnings")
        for r in acc:
            print(f"{r['scene']:8s} {('yes' if r['subchecker_scatter'] else 'no'):7s} "
                  f"{r['maxmin_direct']:9.2%} {r['maxmin_global']:9.2%} {r['lstsq_direct']:8.2%} "
                  f"{r['lstsq_global']:8.2%} {r['lstsq_mask']:6.1%}  {str(r['lstsq_beats_maxmin']):5s} "
                  f"{('-' if r['subchecker_scatter'] else ('ok' if r['meets_target'] else 'MISS')):6s} "
                  f"{r['warnings'] or '-'}")

    if "sweeps" not in skip:
        rows = sweeps(args.sweep_size, tuple(args.sweep_scenes.split(",")))
        bd = breakdowns(rows)
        write_csv(OUT / "separation_sweeps.csv", rows)
        write_csv(OUT / "separation_breakdown.csv", bd)
        chart(rows, bd, OUT / "separation_sweeps.png")
        print(f"\n== stability ({args.sweep_size}x{args.sweep_size}); breakdown = first value missing "
              "direct 3 % / global 6 %")
        print(f"{'scene':7s} {'sweep':12s} {'method':7s} {'breaks at':>10s} {'warns from':>11s}  "
              f"{'warning':24s} misses the target at")
        for b in bd:
            ba = "never" if b["breaks_at"] is None else f"{b['breaks_at']:.4g}"
            wa = "-" if b["first_warning_at"] is None else f"{b['first_warning_at']:.4g}"
            print(f"{b['scene']:7s} {b['sweep']:12s} {b['method']:7s} {ba:>10s} {wa:>11s}  "
                  f"{(b['first_warning'] or '-'):24s} {b['misses_at'] or '-'}")

    if "throughput" not in skip:
        tp = throughput(args.tp_size)
        write_csv(OUT / "separation_throughput.csv", tp)
        print(f"\n== throughput ({args.tp_size}x{args.tp_size}x3, 8 patterns + white/black/off; "
              "best of 7, interleaved)")
        print(f"{'what':48s} {'fmt':4s} {'read s':>8s} {'work s':>8s} {'ratio':>6s}")
        for r in tp:
            print(f"{r['what']:48s} {r['format']:4s} {r['read_s']:8.3f} {r['work_s']:8.3f} {r['ratio']:6.2f}")
    print(f"\n({time.perf_counter() - t0:.0f} s; CSV/PNG in {OUT})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
