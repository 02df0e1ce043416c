"""Benchmark the calibration on the simulator's known sphere, lights and arm.

    .venv/bin/python -m bench.calibration [--size 192] [--lights 30] [--quick]

1. Light directions from one mirror sphere (automatic outline) vs camera noise and blur: mean / p95 / max
   angular error over the lights. Noise factor k scales the camera's noise (full well / k^2, read noise x k);
   k = 1 is the simulator's default camera. Blur is the camera PSF sigma (px). Also vs sphere radius.
2. Arm offsets from a sphere capture (two spheres, arm that misses its commands, near projector): fitted vs
   true zero angles, tilt and distance, and the direction error of the fitted model.
3. PTM and HSH fitted on calibrated vs nominal directions, on frames lit from the true directions of an arm
   that misses its commands by a few degrees: held-out RMSE against the simulator's truth rendered at
   the true held-out directions (`rmse_at_true`), and at each pipeline's own estimate of them (nominal
   commands vs the fitted arm model, `rmse_at_own`), and against the same model fitted on the true
   directions (`rmse_vs_true_fit`: what the directions alone cost). Matte and stone scenes.

Writes bench/out/calib_directions.csv, calib_radius.csv, calib_arm.csv, calib_fit.csv and
calib_directions.png.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import numpy as np

from calib.kinematics import ArmModel, fit_arm
from calib.nearlight import sphere_centre
from calib.sphere import angle_deg, calibrate_lights
from cbm.data import make_fit_input
from cbm.evaluate import rmse
from cbm.fit import fit
from cbm.heldout import holdout_indices
from cbm.lights import hemisphere
from cbm.patterns import WHITE
from cbm.synth.capture import SimOptics
from cbm.synth.scene import light_dir, make_scene
from cbm.synth.sphere import ArmOffsets, MirrorSphere, Props, sphere_frames
from rig.sim.calib_rig import calib_rig

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def _optics(k: float) -> SimOptics:
    # shot noise sigma sqrt(x / full_well) and read noise sigma read / full_well both scale by k
    return SimOptics(full_well=20000.0 / (k * k), read_noise=4.0 / k)


def _write(name: str, rows: list[dict[str, Any]]) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / name, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _table(title: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n{title}")
    keys = list(rows[0])
    print("  ".join(f"{k:>12s}" for k in keys))
    for r in rows:
        print("  ".join(f"{v:>12.4f}" if isinstance(v, float) else f"{str(v):>12s}" for v in r.values()))


def directions(size: int, n: int, noise: list[float], blur: list[float], radii: list[float]) -> None:
    scene = make_scene("stone", size, seed=11)
    lights = np.array([light_dir(a, e) for a, e in hemisphere(n, 15, 80)])
    rows = []
    r0 = 0.3 * size
    centre = (0.42 * size + 0.31, 0.47 * size + 0.17)  # off the pixel grid
    for b in blur:
        for k in noise:
            fr = sphere_frames(scene, lights, Props(spheres=(MirrorSphere(centre, r0),), psf_px=b),
                               optics=_optics(k), seed=5)
            cal = calibrate_lights(list(fr))
            ok = cal.ok
            e = angle_deg(cal.directions[ok], lights[ok]) if ok.any() else np.array([np.nan])
            o = cal.outlines[0] if cal.outlines else None
            rows.append({"blur_px": b, "noise_factor": k, "radius_px": r0, "accepted": int(ok.sum()),
                         "mean_deg": float(e.mean()), "p95_deg": float(np.percentile(e, 95)),
                         "max_deg": float(e.max()),
                         "centre_err_px": float(np.hypot(o.cx - centre[0], o.cy - centre[1])) if o else np.nan,
                         "radius_err_px": float(o.radius - r0) if o else np.nan})
    _write("calib_directions.csv", rows)
    _table(f"1. direction error vs noise and blur (sphere r={r0:.0f} px in {size}x{size}, {n} lights)", rows)
    rr = []
    for rad in radii:
        c = (size / 2 + 0.3, size / 2 + 0.2)
        fr = sphere_frames(scene, lights, Props(spheres=(MirrorSphere(c, rad),)), seed=6)
        cal = calibrate_lights(list(fr))
        e = angle_deg(cal.directions[cal.ok], lights[cal.ok])
        rr.append({"radius_px": rad, "accepted": int(cal.ok.sum()), "mean_deg": float(e.mean()),
                   "p95_deg": float(np.percentile(e, 95)), "max_deg": float(e.max())})
    _write("calib_radius.csv", rr)
    _table("   vs sphere radius (default noise, blur 0.7 px)", rr)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for b in blur:
        sel = [r for r in rows if r["blur_px"] == b]
        ax[0].plot([r["noise_factor"] for r in sel], [r["mean_deg"] for r in sel], "o-", label=f"blur {b} px")
        ax[1].plot([r["noise_factor"] for r in sel], [r["max_deg"] for r in sel], "o-", label=f"blur {b} px")
    for a, t in zip(ax, ("mean error", "max error"), strict=True):
        a.set_xscale("log")
        a.axhline(0.5, color="k", ls=":", lw=1)
        a.axvline(1.0, color="grey", ls=":", lw=1)
        a.set_xlabel("noise factor (1 = default camera)")
        a.set_ylabel("degrees")
        a.set_title(f"light direction {t}")
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "calib_directions.png", dpi=120)


def _capture_spheres(scene: Any, spheres: tuple[MirrorSphere, ...], off: ArmOffsets, cmd: np.ndarray,
                     optics: SimOptics | None = None) -> list[np.ndarray]:
    rig = calib_rig(scene, Props(spheres=spheres), offsets=off, optics=optics, seed=9)
    out = []
    for az, el in cmd:
        rig.arm.move_to(az, el)
        rig.projector.show(WHITE)
        out.append(rig.camera.capture().astype(np.float32) / np.float32(65535))
    return out


def arm(size: int, n: int) -> None:
    scene = make_scene("matte", size, seed=3)
    off = ArmOffsets(az0_deg=1.5, el0_deg=-0.8, tilt_x_deg=0.6, tilt_y_deg=-0.4, distance_px=6.0 * size)
    cmd = np.array(hemisphere(n, 15, 80))
    spheres = (MirrorSphere((0.25 * size, 0.27 * size), 0.18 * size),
               MirrorSphere((0.74 * size, 0.72 * size), 0.18 * size))
    frames = _capture_spheres(scene, spheres, off, cmd)
    cal = calibrate_lights(frames, spheres=2)
    order = [int(np.argmin([np.hypot(o.cx - s.center_px[0], o.cy - s.center_px[1]) for o in cal.outlines]))
             for s in spheres]
    pts = np.array([sphere_centre(cal.outlines[k], (size, size)) for k in order])
    meas = np.stack([[f.sphere_dirs[k] for f in cal.frames] for k in order])
    fitres = fit_arm(cmd, meas, valid=np.linalg.norm(meas, axis=-1) > 0.5, points=pts)
    m = fitres.model
    truth_c = np.array([off.light_dir(a, e) for a, e in cmd])
    rows = []
    for name, t, g in (("az0_deg", off.az0_deg, m.az0_deg), ("el0_deg", off.el0_deg, m.el0_deg),
                       ("tilt_x_deg", off.tilt_x_deg, m.tilt_x_deg), ("tilt_y_deg", off.tilt_y_deg, m.tilt_y_deg),
                       ("distance_px", off.distance_px, m.distance)):
        key = "distance" if name == "distance_px" else name
        rows.append({"parameter": name, "true": float(t), "fitted": float(g), "error": float(g - t),
                     "stderr": float(fitres.stderr.get(key, np.nan))})
    e_model = angle_deg(m.light_dirs(cmd), truth_c)
    e_nom = angle_deg(ArmModel().light_dirs(cmd), truth_c)
    rows.append({"parameter": "dir_err_model_max_deg", "true": 0.0, "fitted": float(e_model.max()),
                 "error": float(e_model.mean()), "stderr": np.nan})
    rows.append({"parameter": "dir_err_nominal_max_deg", "true": 0.0, "fitted": float(e_nom.max()),
                 "error": float(e_nom.mean()), "stderr": np.nan})
    rows.append({"parameter": "fit_rms_deg", "true": 0.0, "fitted": fitres.rms_deg, "error": 0.0, "stderr": np.nan})
    _write("calib_arm.csv", rows)
    _table(f"2. arm offsets from a two-sphere capture ({n} positions, {size}x{size}); "
           "dir_err rows: fitted = max, error = mean (deg)", rows)


def _rmse(pred: np.ndarray, truth: np.ndarray) -> float:
    r = rmse(pred, truth)
    assert r is not None
    return r


def fit_compare(size: int, n: int, kinds: tuple[str, ...] = ("ptm", "hsh3")) -> None:
    rows = []
    off = ArmOffsets(az0_deg=3.0, el0_deg=-2.0, tilt_x_deg=1.5, tilt_y_deg=-1.0)
    cmd_all = np.array(hemisphere(n, 15, 80))
    train, held = holdout_indices(n, 5)  # the protocol of a captured light set: every 5th light held out
    true_all = np.array([off.light_dir(a, e) for a, e in cmd_all])
    nominal_all = ArmModel().light_dirs(cmd_all)
    sph = (MirrorSphere((0.2 * size + 0.3, 0.2 * size + 0.1), 0.18 * size),)
    for name in ("matte", "stone"):
        scene = make_scene(name, size, seed=1)
        # the capture: frames lit from the true directions, a sphere in the corner measuring them
        frames = np.asarray(sphere_frames(scene, true_all[train], Props(), seed=2))
        sphere = sphere_frames(scene, true_all[train], Props(spheres=sph), seed=2)
        cal = calibrate_lights(list(sphere))
        measured = np.where(cal.ok[:, None], cal.directions, nominal_all[train])
        # the arm model from this sphere capture, for the held-out lights (no sphere needed there)
        arm_fit = fit_arm(cmd_all[train], measured, valid=cal.ok)
        truth = np.stack([scene.full(l) for l in true_all[held]])
        for kind in kinds:
            ref = fit(make_fit_input(true_all[train], frames), kind).render(true_all[held])
            for label, dirs, own in (("nominal", nominal_all[train], nominal_all[held]),
                                     ("sphere", measured, arm_fit.model.light_dirs(cmd_all[held])),
                                     ("true", true_all[train], true_all[held])):
                m = fit(make_fit_input(dirs, frames), kind)
                at_true = m.render(true_all[held])
                at_own = m.render(own)
                rows.append({"scene": name, "model": kind, "directions": label,
                             "dir_err_train_max_deg": float(angle_deg(dirs, true_all[train]).max()),
                             "dir_err_held_own_max_deg": float(angle_deg(own, true_all[held]).max()),
                             "rmse_at_true_x255": 255 * _rmse(at_true, truth),
                             "rmse_at_own_x255": 255 * _rmse(at_own, truth),
                             # what the directions alone cost: vs the same model fitted on the true directions
                             "rmse_vs_true_fit_x255": 255 * _rmse(at_true, ref)})
    _write("calib_fit.csv", rows)
    _table(f"3. held-out RMSE (x255) on {size}x{size}, {len(train)} lights, {len(held)} held out; frames lit "
           f"from an arm off by az0 {off.az0_deg}, el0 {off.el0_deg}, tilt ({off.tilt_x_deg}, {off.tilt_y_deg}) deg",
           rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--lights", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="fewer noise/blur settings")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    noise = [1.0, 4.0, 16.0] if a.quick else [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]
    blur = [0.7, 2.0] if a.quick else [0.5, 0.7, 1.0, 1.5, 2.5]
    radii = [0.08 * a.size, 0.15 * a.size, 0.3 * a.size]
    directions(a.size, a.lights, noise, blur, radii)
    arm(a.size, a.lights)
    fit_compare(128, a.lights)
    print(f"\nwrote {OUT}/calib_*.csv and calib_directions.png in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
