"""A physically meaningful scene simulator: the ground truth every accuracy claim is checked against.

The sample is a height field (in pixel units) seen by an orthographic camera from straight above and lit by
a distant projector from direction ``l``. Its light transport, per pixel:

direct (what a checkerboard separates as direct)
    ``E0 * V(l) * (albedo * max(n.l, 0) + ks * lobe(n, l))``: Lambertian albedo in colour, a GGX-shaped
    microfacet lobe (peak ``ks``, width from the roughness alpha), and the soft cast-shadow visibility ``V``
    from the height field's horizon in the light's azimuth (a light of angular radius ``penumbra_deg``
    gives soft penumbrae).
global (what separates as global)
    light that entered the surface somewhere and leaves elsewhere: subsurface scatter, a sum of Gaussian
    kernels of per-channel radius (red travels further: chrominance changes with light direction), applied
    to the light that enters; and one bounce of interreflection from neighbouring direct radiance, weighted
    by how occluded the pixel's sky is. Both are linear in the illumination, so a projected pattern acts on
    them exactly as Nayar et al. assume: they see the pattern through a wide blur.

All features are sized in pixels (not fractions of the image), so a 64x64 test scene has the same
character at the checker scale as a 512x512 benchmark scene. Scenes are built from a seed: same name, size
and seed give the same scene, bit for bit.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from cbm.scenes import SCENES


def light_dir(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector (x right, y up, z to camera) for an azimuth/elevation in degrees."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float64)


def az_el(l: np.ndarray) -> tuple[float, float]:
    """(azimuth_deg, elevation_deg) of a light direction."""
    l = np.asarray(l, np.float64)
    l = l / np.linalg.norm(l)
    return float(np.degrees(np.arctan2(l[1], l[0]))), float(np.degrees(np.arcsin(np.clip(l[2], -1, 1))))


@dataclass(frozen=True)
class ScatterKernel:
    """Subsurface transport: Gaussian radius per channel (px) and per-channel gain."""

    sigma_px: tuple[float, float, float]
    gain: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class Scene:
    """A simulated sample. Arrays are float32; height in pixel units (z toward the camera)."""

    name: str
    height: np.ndarray  # (H, W)
    albedo: np.ndarray  # (H, W, 3)
    ks: np.ndarray  # (H, W) specular peak
    roughness: np.ndarray  # (H, W) GGX alpha
    spec_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    scatter: tuple[ScatterKernel, ...] = ()
    interreflection: float = 0.0  # gain of one-bounce interreflection from occluded sky
    interreflection_sigma_px: float = 6.0
    penumbra_deg: float = 1.5  # angular radius of the light source
    exposure: float = 0.6  # E0: radiance of albedo 1 under normal incidence, in full-scale units
    params: dict[str, Any] = field(default_factory=dict)
    _cache: OrderedDict[tuple[float, ...], np.ndarray] = field(default_factory=OrderedDict, repr=False)
    _memo: dict[tuple[str, ...], np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.height.shape[0]), int(self.height.shape[1]))

    # ---- geometry -------------------------------------------------------------------------------------
    @property
    def normals(self) -> np.ndarray:
        """(H, W, 3) unit surface normals (x right, y up, z to camera)."""
        key = ("normals",)
        if key not in self._memo:
            h = self.height.astype(np.float64)
            dh_dx = np.gradient(h, axis=1)
            dh_dy_up = -np.gradient(h, axis=0)  # rows grow downward, y grows upward
            n = np.stack([-dh_dx, -dh_dy_up, np.ones_like(h)], axis=-1)
            n /= np.linalg.norm(n, axis=-1, keepdims=True)
            self._memo[key] = n.astype(np.float32)
        return self._memo[key]

    def horizon(self, azimuth_deg: float) -> np.ndarray:
        """(H, W) horizon elevation (radians) seen from each pixel toward the given azimuth."""
        h = self.height.astype(np.float32)
        hh, ww = self.shape
        az = np.radians(azimuth_deg)
        dx, dy = np.cos(az), -np.sin(az)  # image columns right, rows down
        span = float(h.max() - h.min())
        max_t = int(min(max(hh, ww), np.ceil(span / np.tan(np.radians(8.0))) + 2))
        xs, ys = np.meshgrid(np.arange(ww, dtype=np.float32), np.arange(hh, dtype=np.float32))
        best = np.full((hh, ww), -np.inf, np.float32)
        t = 1.0
        while t <= max_t:
            sampled = cv2.remap(h, xs + np.float32(t * dx), ys + np.float32(t * dy), cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
            np.maximum(best, (sampled - h) / np.float32(t), out=best)
            t += 1.0 if t < 16 else 2.0
        return np.arctan(best).astype(np.float32)

    @property
    def sky_occlusion(self) -> np.ndarray:
        """(H, W) fraction of the upper hemisphere hidden by the surface (0 on a plane)."""
        key = ("sky",)
        if key not in self._memo:
            occ = np.zeros(self.shape, np.float32)
            azs = np.arange(0, 360, 45.0)
            for a in azs:
                occ += np.sin(np.clip(self.horizon(a), 0, None))
            self._memo[key] = occ / len(azs)
        return self._memo[key]

    # ---- per-light quantities --------------------------------------------------------------------------
    def _cached(self, kind: str, l: np.ndarray, fn: Any) -> np.ndarray:
        key = (hash(kind), *np.round(np.asarray(l, np.float64), 9).tolist())
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        val = fn()
        val.setflags(write=False)
        self._cache[key] = val
        while len(self._cache) > 64:
            self._cache.popitem(last=False)
        return val

    def visibility(self, l: np.ndarray) -> np.ndarray:
        """(H, W) soft cast-shadow visibility in [0, 1] for light direction l."""
        l = _unit(l)

        def compute() -> np.ndarray:
            az, el = az_el(l)
            if el >= 89.999:
                return np.ones(self.shape, np.float32)
            hor = np.degrees(self.horizon(az))
            p = max(self.penumbra_deg, 1e-3)
            x = np.clip((el - hor + p) / (2 * p), 0.0, 1.0)
            return (x * x * (3 - 2 * x)).astype(np.float32)

        return self._cached("vis", l, compute)

    def cosine(self, l: np.ndarray) -> np.ndarray:
        """(H, W) max(n.l, 0)."""
        return np.clip(self.normals @ _unit(l).astype(np.float32), 0.0, None)

    def irradiance(self, l: np.ndarray) -> np.ndarray:
        """(H, W) direct irradiance E0 * V * max(n.l, 0): light entering the surface at each pixel."""
        return (self.exposure * self.visibility(l) * self.cosine(l)).astype(np.float32)

    def specular_lobe(self, l: np.ndarray) -> np.ndarray:
        """(H, W) GGX-shaped lobe for the view straight down, 1 at the mirror direction."""
        l = _unit(l)
        h = l + np.array([0.0, 0.0, 1.0])
        h /= np.linalg.norm(h)
        nh = np.clip(self.normals @ h.astype(np.float32), 0.0, 1.0)
        a2 = np.square(self.roughness)
        d = a2 / np.square(nh * nh * (a2 - 1) + 1)  # GGX D * pi, so D(1) = 1 / a2
        return (d * a2).astype(np.float32)

    def direct(self, l: np.ndarray) -> np.ndarray:
        """(H, W, 3) true direct component under full (white) illumination from l."""
        l = _unit(l)

        def compute() -> np.ndarray:
            vis = self.visibility(l)
            diffuse = self.albedo * self.cosine(l)[..., None]
            spec = (self.ks * self.specular_lobe(l) * (self.cosine(l) > 0))[..., None] * np.asarray(
                self.spec_tint, np.float32)
            return (self.exposure * vis[..., None] * (diffuse + spec)).astype(np.float32)

        return self._cached("direct", l, compute)

    def global_(self, l: np.ndarray, emitted: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) global component from l; `emitted` (H, W) is the fraction of the light the
        projector sends to each pixel (None = full white)."""
        l = _unit(l)
        if emitted is None:
            return self._cached("global", l, lambda: self._global(l, None))
        return self._global(l, emitted)

    def _global(self, l: np.ndarray, emitted: np.ndarray | None) -> np.ndarray:
        src = self.irradiance(l)
        direct = self.direct(l)
        if emitted is not None:
            src = src * emitted
            direct = direct * emitted[..., None]
        out = np.zeros((*self.shape, 3), np.float32)
        for k in self.scatter:
            for c in range(3):
                if k.gain[c] > 0:
                    out[..., c] += k.gain[c] * self.albedo[..., c] * _blur(src * self.albedo[..., c],
                                                                          k.sigma_px[c])
        if self.interreflection > 0:
            occl = self.sky_occlusion[..., None]
            for c in range(3):
                out[..., c] += (self.interreflection * occl[..., 0] * self.albedo[..., c]
                                * _blur(direct[..., c], self.interreflection_sigma_px))
        return out

    def full(self, l: np.ndarray) -> np.ndarray:
        """(H, W, 3) the full-on image: direct + global."""
        return self.direct(l) + self.global_(l)

    def with_params(self, **changes: Any) -> Scene:
        """A copy with some fields replaced (caches dropped)."""
        return replace(self, params=dict(self.params), _cache=OrderedDict(), _memo={}, **changes)


def _unit(l: np.ndarray) -> np.ndarray:
    l = np.asarray(l, np.float64).reshape(3)
    n = np.linalg.norm(l)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"light direction must be a non-zero finite 3-vector, got {l}")
    return l / n


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return img.astype(np.float32)
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=float(sigma), sigmaY=float(sigma),
                            borderType=cv2.BORDER_REFLECT)


# ---- procedural scenes --------------------------------------------------------------------------------
def _fbm(rng: np.random.Generator, shape: tuple[int, int], scales: tuple[float, ...],
         gains: tuple[float, ...] | None = None) -> np.ndarray:
    """Band-limited noise: white noise blurred at several pixel scales, each octave normalized, summed."""
    out = np.zeros(shape, np.float32)
    gains = gains or tuple(1.0 for _ in scales)
    for s, g in zip(scales, gains, strict=True):
        n = _blur(rng.standard_normal(shape).astype(np.float32), s)
        n /= n.std() + 1e-12
        out += g * n
    return out / (np.abs(out).max() + 1e-12)


def _rgb(base: tuple[float, float, float], var: np.ndarray, amount: float) -> np.ndarray:
    rgb = np.asarray(base, np.float32) * (1 + amount * var[..., None])
    return np.clip(rgb, 0.02, 0.98).astype(np.float32)


def make_scene(name: str, size: tuple[int, int] | int = (128, 128), seed: int = 0, **overrides: Any) -> Scene:
    """Build one of the built-in scenes (see SCENES).

    overrides replace Scene fields after construction (e.g. ``penumbra_deg=4``), and a few shape
    parameters: ``relief`` scales the height field (shadow density), ``roughness`` sets the specular alpha
    everywhere, ``ks`` the specular peak everywhere.
    A name ``mitsuba:NAME`` gives a scene rendered by Mitsuba 3 (``cbm.synth.mitsuba3``, the optional extra
    ``cbm-rig[mitsuba]``) with the same ground-truth interface.
    """
    if name.startswith("mitsuba:"):
        from cbm.synth.mitsuba3 import make_mitsuba_scene

        return make_mitsuba_scene(name, size, seed, **overrides)  # type: ignore[return-value]
    if name not in SCENES:
        raise ValueError(f"unknown scene '{name}': expected one of {', '.join(SCENES)}")
    hh, ww = (size, size) if isinstance(size, int) else size
    if hh < 8 or ww < 8:
        raise ValueError(f"scene size must be at least 8x8, got {hh}x{ww}")
    rng = np.random.default_rng([seed, SCENES.index(name)])
    shape = (hh, ww)
    yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float32)
    relief = float(overrides.pop("relief", 1.0))
    tint = (1.0, 1.0, 1.0)
    subchecker = False
    scatter: tuple[ScatterKernel, ...]
    if name == "stone":
        h = 11.0 * _fbm(rng, shape, (2.0, 5.0, 12.0, 28.0), (0.25, 0.5, 1.0, 1.0))
        var = _fbm(rng, shape, (1.0, 4.0, 16.0))
        albedo = _rgb((0.55, 0.48, 0.40), var, 0.35)
        ks = np.full(shape, 0.05, np.float32)
        rough = np.full(shape, 0.45, np.float32)
        scatter = (ScatterKernel((14.0, 12.0, 10.0), (0.55, 0.45, 0.40)),)
        ir, ir_sigma = 0.35, 6.0
    elif name == "cloth":
        period = 12.0
        def thread(u: np.ndarray) -> np.ndarray:
            r = (np.mod(u, period) - period / 2) / (period / 2 * 0.92)
            return np.sqrt(np.clip(1 - r * r, 0, 1))
        cx = np.floor(xx / period)
        cy = np.floor(yy / period)
        warp = thread(xx) * (0.5 + 0.5 * np.cos(np.pi * yy / period + np.pi * np.mod(cx, 2)))
        weft = thread(yy) * (0.5 + 0.5 * np.cos(np.pi * xx / period + np.pi * (np.mod(cy, 2) + 1)))
        h = 4.0 * np.maximum(warp, weft) + 0.4 * _fbm(rng, shape, (1.5,))
        is_warp = warp >= weft
        var = _fbm(rng, shape, (1.0, 6.0))
        albedo = np.where(is_warp[..., None], _rgb((0.70, 0.18, 0.15), var, 0.2),
                          _rgb((0.20, 0.30, 0.65), var, 0.2))
        ks = np.full(shape, 0.10, np.float32)
        rough = np.full(shape, 0.30, np.float32)
        scatter = (ScatterKernel((16.0, 13.0, 12.0), (0.75, 0.60, 0.60)),)
        ir, ir_sigma = 0.30, 5.0
    elif name == "sponge":
        pores = _fbm(rng, shape, (2.5, 5.0), (1.0, 0.6))
        depth = np.clip((pores - 0.05) / 0.12, 0, 1)  # steep pore walls
        h = -9.0 * depth + 0.8 * _fbm(rng, shape, (1.5, 8.0))
        var = _fbm(rng, shape, (2.0, 10.0))
        albedo = _rgb((0.85, 0.70, 0.25), var, 0.15)
        ks = np.full(shape, 0.06, np.float32)
        rough = np.full(shape, 0.25, np.float32)
        # a short-range kernel smaller than the checker period: the separation's known failure case
        scatter = (ScatterKernel((2.5, 2.2, 2.0), (0.30, 0.22, 0.10)),
                   ScatterKernel((16.0, 14.0, 12.0), (0.45, 0.35, 0.20)))
        ir, ir_sigma = 0.6, 5.0
        subchecker = True
    elif name == "glossy":
        h = 9.0 * _fbm(rng, shape, (6.0, 14.0, 30.0), (0.3, 1.0, 1.0))
        var = _fbm(rng, shape, (3.0, 20.0))
        albedo = _rgb((0.25, 0.12, 0.35), var, 0.3)
        ks = np.full(shape, 0.55, np.float32)
        rough = np.full(shape, 0.10, np.float32)
        scatter = (ScatterKernel((14.0, 14.0, 14.0), (0.6, 0.6, 0.7)),)
        ir, ir_sigma = 0.15, 6.0
    else:  # matte
        h = 0.5 * _fbm(rng, shape, (8.0, 24.0))
        var = _fbm(rng, shape, (1.0, 3.0, 12.0))
        albedo = _rgb((0.70, 0.66, 0.58), var, 0.4)
        ks = np.zeros(shape, np.float32)
        rough = np.full(shape, 0.5, np.float32)
        scatter = (ScatterKernel((18.0, 16.0, 14.0), (0.20, 0.18, 0.16)),)
        ir, ir_sigma = 0.0, 6.0
    if "roughness" in overrides:
        rough = np.full(shape, float(overrides.pop("roughness")), np.float32)
    if "ks" in overrides:
        ks = np.full(shape, float(overrides.pop("ks")), np.float32)
    scene = Scene(name=name, height=(h * relief).astype(np.float32), albedo=albedo.astype(np.float32),
                  ks=ks, roughness=rough, spec_tint=tint, scatter=scatter, interreflection=ir,
                  interreflection_sigma_px=ir_sigma,
                  params={"seed": seed, "relief": relief, "subchecker_scatter": subchecker})
    return scene.with_params(**overrides) if overrides else scene
