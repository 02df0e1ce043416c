"""CBM study: held-out-light accuracy of the CBM variants against PTM and HSH3 on the simulator's scenes.

One command: ``.venv/bin/python bench/cbm_study.py [--size 128] [--scenes stone,cloth,...] [--variants ...]``.
Fits on a 30-light hemisphere, renders 10 held-out lights at intermediate elevations/azimuths, uses the
simulator's *true* direct/global components (separation is studied elsewhere), prints a table and writes
``bench/out/cbm_study.csv``.

Metrics on the full image (direct + global), in full-scale units: RMSE, p99 of |error|, RMSE inside cast
shadows (true visibility < 0.5), sharpness ratio (gradient energy of the render over that of the truth).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cbm.data import make_fit_input  # noqa: E402
from cbm.models.cbm import fit_cbm  # noqa: E402
from cbm.scenes import SHADOW_RICH  # noqa: E402
from cbm.study import ABLATIONS, TrueShadowOracle  # noqa: E402
from cbm.study import VARIANTS as REGISTERED  # noqa: E402
from cbm.synth.scene import light_dir, make_scene  # noqa: E402


def fit_lights() -> np.ndarray:
    """30 lights: rings at 15 (8), 30 (8), 50 (8), 70 (5) degrees elevation and the zenith."""
    rows = []
    for el, n, off in ((15, 8, 0.0), (30, 8, 22.5), (50, 8, 0.0), (70, 5, 36.0)):
        rows += [light_dir(off + k * 360.0 / n, el) for k in range(n)]
    rows.append(light_dir(0.0, 90.0))
    return np.array(rows)


def random_lights(n: int, seed: int, el_min: float = 12.0, el_max: float = 88.0) -> np.ndarray:
    """n lights uniform in solid angle between two elevations (a hand-held / irregular dome)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(np.sin(np.radians(el_min)), np.sin(np.radians(el_max)), n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def test_lights() -> np.ndarray:
    """10 held-out lights between the fit rings, at azimuths between the fit azimuths."""
    rows = [light_dir(a, 22.0) for a in (11.0, 101.0, 191.0, 281.0)]
    rows += [light_dir(a, 40.0) for a in (34.0, 154.0, 274.0)]
    rows += [light_dir(a, 60.0) for a in (67.5, 187.5, 307.5)]
    return np.array(rows)


# ---- baselines (the colleague's modules when present, else least squares here) ----------------------------
def _hsh_basis(l: np.ndarray, order: int) -> np.ndarray:
    """Hemispherical harmonics (Gautron 2004) up to ``order`` bands: P_l^m(2 cos t - 1) x cos/sin(m phi)."""
    from scipy.special import lpmv

    theta = np.arccos(np.clip(l[:, 2], 0.0, 1.0))
    theta = np.minimum(theta, np.pi / 2 - 0.01)
    phi = np.arctan2(l[:, 1], l[:, 0])
    x = 2 * np.cos(theta) - 1
    cols = []
    for n in range(order):
        for m in range(-n, n + 1):
            p = lpmv(abs(m), n, x)
            if m > 0:
                cols.append(p * np.cos(m * phi))
            elif m < 0:
                cols.append(p * np.sin(-m * phi))
            else:
                cols.append(p)
    return np.stack(cols, axis=1)


class _LinBaseline:
    def __init__(self, basis: Any, L: np.ndarray, imgs: np.ndarray, ncoef: int):
        self.basis = basis
        B = basis(L)
        N, H, W, C = imgs.shape
        self.coef = (np.linalg.pinv(B) @ imgs.reshape(N, -1)).reshape(B.shape[1], H, W, C)
        self.n_coefficients = ncoef

    def render(self, L: np.ndarray) -> np.ndarray:
        return np.einsum("mk,khwc->mhwc", self.basis(L), self.coef).astype(np.float32)


def ptm_basis(l: np.ndarray) -> np.ndarray:
    u, v = l[:, 0], l[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


def fit_baseline(name: str, L: np.ndarray, total: np.ndarray) -> Any:
    try:
        from cbm import models

        if name in models.names():
            from cbm.fit import fit

            m = fit(make_fit_input(L, total), name)
            m.n_coefficients = int(m.meta()["n_coefficients"])  # type: ignore[attr-defined]
            return m
    except Exception:  # noqa: BLE001 - fall back to the local least-squares version
        pass
    if name == "ptm":
        return _LinBaseline(ptm_basis, L, total, 18)
    if name == "hsh3":
        return _LinBaseline(lambda l: _hsh_basis(l, 3), L, total, 27)
    raise KeyError(name)


# ---- metrics --------------------------------------------------------------------------------------------
def _grad_energy(img: np.ndarray) -> float:
    gx = np.diff(img, axis=-2)
    gy = np.diff(img, axis=-3)
    return float((gx**2).mean() + (gy**2).mean())


def metrics(pred: np.ndarray, truth: np.ndarray, vis: np.ndarray, spec: np.ndarray) -> dict[str, float]:
    """``spec`` (M, H, W): the true highlight luminance. highlight_recall: of the pixels with a true highlight
    above 0.05, the fraction rendered with at least half of it; false_highlights: of the pixels without one
    (< 0.01), the fraction rendered more than 0.05 too bright."""
    err = pred - truth
    ae = np.abs(err)
    sh = vis < 0.5
    lum_err = err.mean(axis=-1)
    hi, lo = spec > 0.05, spec < 0.01
    return {
        "rmse": float(np.sqrt((err**2).mean())),
        "p99": float(np.percentile(ae, 99)),
        "rmse_shadow": float(np.sqrt((err[sh] ** 2).mean())) if sh.any() else 0.0,
        "sharpness": _grad_energy(pred) / max(_grad_energy(truth), 1e-12),
        "highlight_recall": float((lum_err[hi] > -0.5 * spec[hi]).mean()) if hi.any() else float("nan"),
        "false_highlights": float((lum_err[lo] > 0.05).mean()) if lo.any() else float("nan"),
    }


def true_specular(scene: Any, l: np.ndarray) -> np.ndarray:
    """The highlight part of the simulator's direct component (H, W), as in cbm.synth.scene.Scene.direct."""
    return (scene.exposure * scene.visibility(l) * scene.ks * scene.specular_lobe(l)
            * (scene.cosine(l) > 0)).astype(np.float32)


def separated(scene: Any, lights: np.ndarray, seed: int) -> Any:
    """FitInput from simulated checkerboard captures separated by cbm.separation (realistic noise/bias)."""
    from cbm.synth.capture import separated_captures

    c = separated_captures(scene, lights, seed=seed)
    return make_fit_input(lights, c.direct, c.global_, c.valid)


# ---- variants -------------------------------------------------------------------------------------------
# registered variants (the product's and the paper's: cbm.study.VARIANTS), then ablations of the best one
# (cbm.study.ABLATIONS)
VARIANTS: dict[str, dict[str, Any]] = {**{k: dict(v) for k, v in REGISTERED.items()}, **ABLATIONS}


def run_scene(name: str, size: int, variants: list[str], seed: int = 0, noise: float = 0.0,
              sep: bool = False, plain: bool = False, lights: str = "rings") -> list[dict[str, Any]]:
    scene = make_scene(name, size=(size, size), seed=seed)
    if lights == "random":
        Lf, Lt = random_lights(30, 100 + seed), random_lights(10, 200 + seed, 18.0, 80.0)
    else:
        Lf, Lt = fit_lights(), test_lights()
    d = np.stack([scene.direct(l) for l in Lf])
    g = np.stack([scene.global_(l) for l in Lf])
    if noise > 0:
        # separation noise: independent per component (the max-min / least-squares estimates amplify the
        # camera's), so negative values occur, as in real separated data
        rng = np.random.default_rng(seed + 1)
        d = (d + rng.normal(0, noise, d.shape)).astype(np.float32)
        g = (g + rng.normal(0, noise, g.shape)).astype(np.float32)
    truth = np.stack([scene.full(l) for l in Lt])
    vis_t = np.stack([scene.visibility(l) for l in Lt])[..., None] * np.ones((1, 1, 1, 3))
    spec_t = np.stack([true_specular(scene, l) for l in Lt])
    inp = make_fit_input(Lf, d, g) if not sep else separated(scene, Lf, seed)
    assert inp.global_ is not None
    d, g = inp.direct, inp.global_
    cond = "separated" if sep else f"noise={noise:g}"
    if plain:  # ordinary RTI images: no separation, the direct model sees the whole image
        inp = make_fit_input(Lf, d + g)
        cond += ",plain"
    rows = []
    for b in ("ptm", "hsh3"):
        t0 = time.perf_counter()
        base = fit_baseline(b, Lf, d + g)
        tf = time.perf_counter() - t0
        rows.append(dict(scene=name, seed=seed, input=cond, method=b, ncoef=base.n_coefficients, fit_s=tf,
                         **metrics(base.render(Lt), truth, vis_t, spec_t)))
    for v in variants:
        opts = dict(VARIANTS[v])
        t0 = time.perf_counter()
        m: Any = fit_cbm(inp, kind=v, **opts)
        tf = time.perf_counter() - t0
        if opts.get("shadow") == "true":
            m = TrueShadowOracle(m, vis_t[..., 0])
        ncoef = m.meta()["n_coefficients"]
        rows.append(dict(scene=name, seed=seed, input=cond, method=v, ncoef=ncoef, fit_s=tf,
                         **metrics(m.render(Lt), truth, vis_t, spec_t)))
    return rows


def global_table(scenes: list[str], size: int, seed: int) -> list[dict[str, Any]]:
    """Table-1-style: held-out RMSE of each global model alone, on the true global component."""
    from cbm.global_ import GLOBAL_MODELS, fit_global

    rows = []
    Lf, Lt = fit_lights(), test_lights()
    for name in scenes:
        scene = make_scene(name, size=(size, size), seed=seed)
        g = np.stack([scene.global_(l) for l in Lf])
        gt = np.stack([scene.global_(l) for l in Lt])
        for kind in GLOBAL_MODELS:
            for color in ("rgb", "lrgb"):
                m = fit_global(kind, g, Lf, color=color)
                rows.append(dict(scene=name, model=kind, color=color, ncoef=m.n_coefficients,
                                 rmse=float(np.sqrt(((m.render(Lt) - gt) ** 2).mean()))))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--scenes", default="stone,cloth,sponge,glossy,matte")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.0, help="separation noise sigma added to both components")
    ap.add_argument("--global-table", action="store_true", help="also the Table-1-style global model comparison")
    ap.add_argument("--plain", action="store_true", help="fit CBM on whole images (plain RTI input)")
    ap.add_argument("--lights", choices=("rings", "random"), default="rings",
                    help="rings: 30 on rings + 10 between them; random: 30 + 10 uniform on the dome")
    ap.add_argument("--separated", action="store_true",
                    help="fit on components separated from simulated checkerboard captures")
    ap.add_argument("--out", default=None, help="CSV path (default bench/out/cbm_study[_noiseX].csv)")
    a = ap.parse_args(argv)
    variants = [v for v in a.variants.split(",") if v]
    rows: list[dict[str, Any]] = []
    for s in a.scenes.split(","):
        rows += run_scene(s, a.size, variants, a.seed, a.noise, a.separated, a.plain, a.lights)
    best_base: dict[str, float] = {}
    for r in rows:
        if r["method"] in ("ptm", "hsh3"):
            best_base[r["scene"]] = min(best_base.get(r["scene"], np.inf), r["rmse"])
    for r in rows:
        r["rmse_vs_best_baseline"] = r["rmse"] / best_base[r["scene"]]
    hdr = f"{'scene':8s} {'method':26s} {'ncoef':>5s} {'rmse':>8s} {'xbest':>6s} {'p99':>7s} {'rmse_sh':>8s} " \
          f"{'sharp':>6s} {'hl_rec':>6s} {'hl_fp':>6s} {'fit_s':>6s}"
    print(hdr)
    for r in rows:
        print(f"{r['scene']:8s} {r['method']:26s} {r['ncoef']:5d} {r['rmse']:8.5f} {r['rmse_vs_best_baseline']:6.3f} "
              f"{r['p99']:7.4f} {r['rmse_shadow']:8.5f} {r['sharpness']:6.3f} {r['highlight_recall']:6.3f} "
              f"{r['false_highlights']:6.3f} {r['fit_s']:6.2f}")
    # geometric mean over the shadow-rich scenes of the ratio to the better baseline
    print("\ngeometric mean of rmse / min(PTM, HSH3) over shadow-rich scenes present:")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for mth in methods:
        rs = [r["rmse_vs_best_baseline"] for r in rows if r["method"] == mth and r["scene"] in SHADOW_RICH]
        if rs:
            print(f"  {mth:26s} {float(np.exp(np.mean(np.log(rs)))):.3f}")
    out = Path(a.out) if a.out else ROOT / "bench" / "out" / (
        "cbm_study_random_lights.csv" if a.lights == "random" else
        "cbm_study_plain.csv" if a.plain else "cbm_study_separated.csv" if a.separated else
        "cbm_study.csv" if a.noise == 0 else f"cbm_study_noise{a.noise:g}.csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    print(f"\nwrote {out}")
    if a.global_table:
        gt = global_table(a.scenes.split(","), a.size, a.seed)
        print("\nglobal component alone, held-out RMSE x 1000 (Table 1 style; rgb = per channel):")
        models_ = list(dict.fromkeys((r["model"], r["color"]) for r in gt))
        print(f"{'scene':8s} " + " ".join(f"{m + '/' + c:>17s}" for m, c in models_))
        for sc in dict.fromkeys(r["scene"] for r in gt):
            vals = {(r["model"], r["color"]): r["rmse"] for r in gt if r["scene"] == sc}
            print(f"{sc:8s} " + " ".join(f"{1000 * vals[k]:17.3f}" for k in models_))
        gout = out.with_name("cbm_global_table.csv")
        with gout.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(gt[0]))
            wr.writeheader()
            wr.writerows(gt)
        print(f"wrote {gout}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
