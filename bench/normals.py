"""Normals benchmark: photometric stereo on the direct component vs on full images, against the simulator's
true normals (mean / median / p95 angular error in degrees, and the fraction of pixels with a normal).

One command: ``.venv/bin/python -m bench.normals [--size 256] [--scenes stone,cloth,...] [--separated]``.
Lights: 30 over the hemisphere (15-80 degrees, `rig positions hemisphere`). Inputs per scene:

- ``true direct`` / ``true full``: the simulator's exact components (noise-free);
- ``sep direct`` / ``sep full`` (with ``--separated``): a simulated checkerboard capture (noise, defocus,
  black level) separated by ``cbm.separation.separate`` -- what a real capture gives.

Fits: ``classic`` least squares over every non-black sample, ``robust`` (shadow/highlight rejection, IRLS).
Prints a table, writes ``bench/out/normals.csv`` and ``bench/out/normals_<scene>.png`` error maps.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from cbm.lights import directions, hemisphere
from cbm.normals import angular_error_deg, photometric_stereo
from cbm.synth.scene import SCENES, make_scene

ROOT = Path(__file__).resolve().parents[1]


def separated(scene, lights: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    from cbm.synth.capture import separated_captures

    c = separated_captures(scene, lights, seed=seed)
    return c.direct, c.full, c.valid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--separated", action="store_true", help="also run on a simulated, separated capture")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lights = directions(hemisphere(30, 15, 80))
    rows = []
    print(f"{'scene':8s} {'input':12s} {'fit':8s} {'mean':>6s} {'median':>6s} {'p95':>6s} {'valid':>6s} {'s':>6s}")
    for name in args.scenes.split(","):
        sc = make_scene(name, (args.size, args.size), seed=args.seed)
        d = np.stack([sc.direct(x) for x in lights])
        g = np.stack([sc.global_(x) for x in lights])
        inputs: list[tuple[str, np.ndarray, np.ndarray | None]] = [("true direct", d, None),
                                                                    ("true full", d + g, None)]
        if args.separated:
            sd, sf, sv = separated(sc, lights, args.seed)
            inputs += [("sep direct", sd, sv), ("sep full", sf, None)]
        maps = {}
        for label, img, valid in inputs:
            for robust in (False, True):
                t0 = time.perf_counter()
                nm = photometric_stereo(img, lights, valid, robust=robust)
                dt = time.perf_counter() - t0
                err = angular_error_deg(nm.normals, sc.normals)
                e = err[nm.valid]
                fit = "robust" if robust else "classic"
                row = {"scene": name, "input": label, "fit": fit, "mean_deg": float(e.mean()),
                       "median_deg": float(np.median(e)), "p95_deg": float(np.percentile(e, 95)),
                       "valid": float(nm.valid.mean()), "seconds": dt, "size": args.size}
                rows.append(row)
                maps[(label, fit)] = np.where(nm.valid, err, 0)
                print(f"{name:8s} {label:12s} {fit:8s} {row['mean_deg']:6.2f} {row['median_deg']:6.2f} "
                      f"{row['p95_deg']:6.2f} {row['valid']:6.3f} {dt:6.2f}")
        _save_maps(out / f"normals_{name}.png", maps)
    with open(out / "normals.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    print(f"wrote {out / 'normals.csv'}")
    return 0


def _save_maps(path: Path, maps: dict[tuple[str, str], np.ndarray]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(maps)
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 3.2))
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        im = ax.imshow(maps[k], vmin=0, vmax=15, cmap="magma")
        ax.set_title(f"{k[0]}\n{k[1]}", fontsize=8)
        ax.axis("off")
    fig.colorbar(im, ax=list(np.atleast_1d(axes)), shrink=0.7, label="angular error (deg)")
    fig.savefig(path, dpi=80)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
