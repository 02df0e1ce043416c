"""How the highlight models hold up when the surface's lobe is not the simulator's: held-out RMSE and
sharpness of CBM with our GGX lobe around the normal, with a Beckmann one, with eq. 7's per-pixel light-space
lobe (the paper's), and of HSH3, on the glossy scene whose true lobe is

- ``ggx``: the simulator's GGX (what our default assumes),
- ``beckmann``: a Beckmann distribution of the same roughness (shorter tails),
- ``two-lobe``: 70% GGX of the scene's roughness + 30% GGX three times as rough (a sharp coat over a hazy
  base, common on varnished objects),
- ``perspective``: GGX seen by a camera at ``--camera`` image widths above the centre instead of straight down
  from afar (the view direction changes across the image by up to ~14 degrees at 2 widths; every model here
  assumes one view direction).

    .venv/bin/python -m bench.lobe_robustness [--size 128] [--seeds 0,1] [--lights rings,dome30+8random] [--camera 2]

Writes bench/out/lobe_robustness.csv and prints a table (8-bit RMSE units).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.glossy_grid import _list
from cbm import heldout
from cbm.data import make_fit_input
from cbm.errors import InputError
from cbm.io.benchreport import write_csv
from cbm.synth.scene import Scene, make_scene

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
LOBES = ("ggx", "beckmann", "two-lobe", "perspective")
MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "cbm": ("cbm", {}),
    "cbm (ggx, distant)": ("cbm", {"spec_shape": "ggx", "spec_camera": "distant"}),
    "cbm (beckmann, distant)": ("cbm", {"spec_shape": "beckmann", "spec_camera": "distant"}),
    "cbm (eq. 7 lobe)": ("cbm", {"spec_space": "light", "spec_shape": "gaussian"}),
    "hsh3": ("hsh3", {}),
}


@dataclass(frozen=True, eq=False)
class LobeScene(Scene):
    """The simulator's scene with another specular lobe (``lobe``) and, for ``perspective``, a camera at
    ``camera`` image widths above the image centre."""

    lobe: str = "ggx"
    camera: float = 2.0

    def specular_lobe(self, l: np.ndarray) -> np.ndarray:
        if self.lobe == "ggx":
            return super().specular_lobe(l)
        l = np.asarray(l, np.float64)
        l = l / np.linalg.norm(l)
        hh, ww = self.shape
        if self.lobe == "perspective":
            # x right, y up, z to the camera; pixel units, the camera above the centre
            ys, xs = np.mgrid[:hh, :ww].astype(np.float64)
            v = np.stack([(ww - 1) / 2 - xs, ys - (hh - 1) / 2, np.full(xs.shape, self.camera * ww)], -1)
            v /= np.linalg.norm(v, axis=-1, keepdims=True)
        else:
            v = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (hh, ww, 3))
        h = l + v
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        c = np.clip((self.normals * h).sum(-1), 1e-3, 1.0)
        a2 = np.square(self.roughness.astype(np.float64))

        def ggx(alpha2: np.ndarray) -> np.ndarray:
            return (alpha2 / (c * c * (alpha2 - 1) + 1)) ** 2

        if self.lobe == "beckmann":
            t2 = (1 - c * c) / (c * c)
            out = np.exp(-t2 / a2) / c**4
        elif self.lobe == "two-lobe":
            out = 0.7 * ggx(a2) + 0.3 * ggx(9 * a2)
        else:  # perspective
            out = ggx(a2)
        return out.astype(np.float32)


def lobe_scene(lobe: str, size: int, seed: int, camera: float) -> LobeScene:
    s = make_scene("glossy", size=(size, size), seed=seed)
    kw = {f.name: getattr(s, f.name) for f in fields(s) if f.name not in ("_cache", "_memo")}
    return LobeScene(**kw, lobe=lobe, camera=camera)


def run(lobe: str, size: int, seed: int, lights: str, camera: float) -> list[dict[str, Any]]:
    """Every model of :data:`MODELS` on the glossy scene with true lobe ``lobe`` under light protocol
    ``lights`` (cbm.heldout), through the evaluation core (component models on the true components, the
    others on whole images)."""
    s = lobe_scene(lobe, size, seed, camera)
    case = heldout.scene_case(s, heldout.light_split(lights, seed), name=lobe)
    plain = replace(case, fit=make_fit_input(case.fit.light_dirs, case.fit.total()))
    rows = []
    for label, (kind, opts) in MODELS.items():
        r = heldout.run(case if kind.startswith("cbm") else plain, kind, **opts).metrics
        rows.append({"lobe": lobe, "size": size, "seed": seed, "lights": lights, "model": label,
                     "rmse": 255 * float(r["rmse"]), "p99": 255 * float(r["p99"]),
                     "sharpness": float(r["sharpness"])})
    return rows


def _is_protocol(name: str) -> bool:
    try:
        heldout.protocol(name)
    except InputError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seeds", type=lambda t: _list(int, t), default=[0, 1])
    ap.add_argument("--lights", type=lambda t: _list(str, t), default=["rings", "dome30+8random"])
    ap.add_argument("--lobes", type=lambda t: _list(str, t), default=list(LOBES))
    ap.add_argument("--camera", type=float, default=2.0, help="camera height in image widths (perspective)")
    ap.add_argument("--out", type=Path, default=OUT / "lobe_robustness.csv")
    a = ap.parse_args(argv)
    bad = [x for x in a.lobes if x not in LOBES] + [x for x in a.lights if not _is_protocol(x)]
    if bad or a.size < 16 or a.camera <= 0:
        print(f"lobe_robustness: bad argument(s) {bad or [a.size, a.camera]}: lobes from {list(LOBES)}, lights "
              "from cbm.heldout's protocols (rings, dome30+8random, ...), --size >= 16, --camera > 0",
              file=sys.stderr)
        return 2
    rows = []
    for lobe in a.lobes:
        for seed in a.seeds:
            for lights in a.lights:
                rows += run(lobe, a.size, seed, lights, a.camera)
    write_csv(rows, a.out)
    print(f"glossy scene, {a.size} px, seeds {a.seeds}, lights {a.lights}: mean held-out RMSE (8-bit) / "
          "sharpness range")
    print(f"{'true lobe':<12}" + "".join(f"{m:>26}" for m in MODELS))
    for lobe in a.lobes:
        cells = []
        for m in MODELS:
            sel = [r for r in rows if r["lobe"] == lobe and r["model"] == m]
            rm = np.mean([r["rmse"] for r in sel])
            sh = [r["sharpness"] for r in sel]
            cells.append(f"{rm:8.2f} ({min(sh):.2f}-{max(sh):.2f})")
        print(f"{lobe:<12}" + "".join(f"{c:>26}" for c in cells))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
