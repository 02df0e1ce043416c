"""Where `cbm` loses on the Mitsuba scenes: oracles for the shadow and the global term, and shadow-model variants.

    .venv/bin/python -m bench.hard_geometry [--scenes cloth,gravel,foam,painted] [--variants cbm-height,cbm]

Needs the optional Mitsuba extra (renders come from the cache; held-out direct renders are added to it).
For each scene: fit on the 30 hemisphere30 lights (true components, as ``bench/mitsuba_scenes.py``), render the
6 held-out lights and report held-out RMSE x255 of

- each CBM variant of ``--variants`` (``cbm-height``: height-field horizons alone; ``cbm``: with the
  shadow residual carried between the captured lights),
- ``oracle-vis``: the first variant's fit rendered with the true visibility masks at the held-out lights in place of
  its shadow term (what a perfect shadow term buys that model),
- ``oracle-global``: that fit with the true global component at the held-out lights,
- ``oracle-both``: both at once (what is left is the base and the highlight),
- ``oracle-ratio``: the ideal soft shadow term of that fit (true direct over its unshadowed direct, in [0, 1]),
- ``oracle-direct``: the true direct with the fit's global (the global term's own error),

with the RMSE inside true cast shadows and the cosine-weighted visibility error of the shadow term (mean
``base * |v - v_true|`` over the base's mean at the held-out lights). Writes bench/out/hard_geometry.csv.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cbm.evaluate import compare
from cbm.io.benchreport import write_csv
from cbm.models.cbm import CONFIGS, CbmModel, fit_cbm

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def _render_with(m: CbmModel, l: np.ndarray, vis: np.ndarray | None, glob: np.ndarray | None) -> np.ndarray:
    """``m``'s render at ``l`` with its shadow term and/or global term replaced by given arrays."""
    assert m.base is not None
    v = m.shadow_mask(l) if vis is None else vis
    out = (m.base.luminance(l) * v)[..., None] * m.base.chroma[None]
    if m.specular is not None:
        spec = m.specular.render(l, out.shape[-1])
        if m.specular.space == "normal":
            spec = spec * (m.shadow_mask(l, ambient=False) if vis is None else vis)[..., None]
        out = out + spec
    if glob is not None:
        out = out + glob
    elif m.global_ is not None:
        out = out + m.global_.render(l)
    return out.astype(np.float32)


def vis_error(m: CbmModel, l: np.ndarray, vis_true: np.ndarray) -> float:
    """Cosine-weighted visibility error at ``l``: mean ``base |v - v_true|`` over mean base."""
    assert m.base is not None
    b = m.base.luminance(l)
    return float((b * np.abs(m.shadow_mask(l, ambient=False) - vis_true)).mean() / max(float(b.mean()), 1e-12))


def scene_rows(name: str, shadows: list[str], size: int, seed: int) -> list[dict[str, Any]]:
    from bench.mitsuba_scenes import scene_datasets
    from cbm.synth.scene import make_scene

    datasets, _ = scene_datasets(name, size, seed, 64, 16, False)
    ds = datasets[0]
    s: Any = make_scene(f"mitsuba:{name}", size, seed, spp=64)
    lh = np.asarray(ds.held_dirs)
    vis_true = np.stack([s.visibility(x) for x in lh]).astype(np.float32)
    g_true = np.stack([s.global_(x) for x in lh])
    d_true = np.stack([s.direct(x) for x in lh])
    rows: list[dict[str, Any]] = []

    def add(label: str, pred: np.ndarray, m: CbmModel | None) -> None:
        r = compare(pred, ds.truth, ds.shadow)
        row = {"scene": name, "method": label, "rmse_x255": 255 * r["rmse"], "sharpness": r["sharpness"],
               "shadow_rmse_x255": None if r.get("shadow_rmse") is None else 255 * r["shadow_rmse"],
               "vis_error": None if m is None or m.shadow is None else vis_error(m, lh, vis_true)}
        rows.append(row)
        print(f"  {name:8s} {label:16s} rmse {row['rmse_x255']:6.2f}  shadow {row['shadow_rmse_x255'] or 0:6.2f}"
              f"  sharp {row['sharpness']:.2f}  vis_err {row['vis_error'] or 0:.3f}", file=sys.stderr, flush=True)

    base_model = None
    for sh in shadows:
        m = fit_cbm(ds.fit, CONFIGS[sh], kind=sh)
        add(sh, m.render(lh), m)
        if base_model is None:
            base_model = m
    assert base_model is not None
    add("oracle-vis", _render_with(base_model, lh, vis_true, None), None)
    add("oracle-global", _render_with(base_model, lh, None, g_true), None)
    add("oracle-both", _render_with(base_model, lh, vis_true, g_true), None)
    # the ideal multiplicative shadow term of this base: the true direct over the unshadowed model
    bm = base_model
    unsh = _render_with(bm, lh, np.ones_like(vis_true), np.zeros_like(g_true))
    lum = lambda a: a @ np.array([0.2126, 0.7152, 0.0722], np.float32)  # noqa: E731
    ratio = np.clip(lum(d_true) / np.maximum(lum(unsh), 1e-6), 0, 1)
    add("oracle-ratio", _render_with(bm, lh, ratio, None), None)
    add("oracle-direct", d_true + (bm.global_.render(lh) if bm.global_ is not None else 0), None)
    add("true-direct-only", d_true + g_true, None)
    return rows


def main(argv: list[str] | None = None) -> int:
    from cbm.synth.mitsuba3 import available

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="cloth,gravel,foam,painted")
    ap.add_argument("--variants", default="cbm-height,cbm-phys", help="CBM variants (cbm.models.cbm.CONFIGS); the "
                    "oracles replace the first one's shadow / global terms")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    if not available():
        print("hard_geometry: Mitsuba 3 is not installed (pip install -e '.[mitsuba]'); nothing to do")
        return 0
    rows: list[dict[str, Any]] = []
    for name in [s for s in args.scenes.split(",") if s]:
        rows += scene_rows(name, [s for s in args.variants.split(",") if s], args.size, args.seed)
    write_csv(rows, Path(args.out) / "hard_geometry.csv")
    print(f"\nHeld-out RMSE x255 ({args.size} px; inside true cast shadows; sharpness; visibility error)")
    for r in rows:
        print(f"{r['scene']:8s} {r['method']:16s} {r['rmse_x255']:6.2f}  {r['shadow_rmse_x255'] or 0:6.2f}  "
              f"{r['sharpness']:.2f}  {'' if r['vis_error'] is None else format(r['vis_error'], '.3f')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
