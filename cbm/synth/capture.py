"""Capture physics of the simulated rig: a projected pattern, through the projector's optics, onto the
scene, into a noisy, quantized, clipping camera.

The projector is distant and orthographic. Its image plane is perpendicular to the light direction l, so a
square of s projector pixels lands on the sample plane stretched by 1/sin(elevation) along the light's
azimuth, and a point at height h sees the pattern displaced by the parallax of its height. Defocus blurs the
projected pattern on the surface (a Gaussian of `defocus_px` camera pixels). An "off" projector pixel
still emits `black_level` of an "on" one.

The camera adds shot noise (Poisson statistics through a Gaussian of variance signal/full_well) and read
noise, quantizes to `bit_depth` bits and clips at full scale. Each frame's noise is drawn from a generator
seeded by (seed, light direction, pattern id, repeat): frames are the same whatever order they are taken
in, and a frame retaken after a crash is byte-identical to the lost one.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from cbm.patterns import Pattern
from cbm.synth.scene import Scene, az_el


@dataclass(frozen=True)
class SimOptics:
    """Projector and camera of the simulated rig."""

    projector_size: tuple[int, int] | None = None  # (width, height); None = large enough for the scene
    projector_scale: float = 1.0  # projector pixels per camera pixel, at normal incidence
    black_level: float = 0.02  # b: an "off" projector pixel emits b of an "on" one
    defocus_px: float = 0.6  # projector defocus on the sample, Gaussian sigma in camera pixels
    supersample: int = 3  # sub-samples per camera pixel side for the pattern's box filter
    ambient: float = 0.0  # ambient light (room) as irradiance on a horizontal surface, full-scale units
    full_well: float = 20000.0  # electrons at full scale (shot noise)
    read_noise: float = 4.0  # electrons rms
    bit_depth: int = 12
    gain: float = 1.0  # multiplies the signal before noise (exposure)
    noise: bool = True

    def projector_wh(self, scene_shape: tuple[int, int]) -> tuple[int, int]:
        if self.projector_size is not None:
            return self.projector_size
        hh, ww = scene_shape
        d = int(np.ceil(np.hypot(hh, ww) * self.projector_scale * 1.2 + 16))
        d += d % 2
        return (d, d)


def _axes(l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    az, el = np.radians(az_el(l))
    a1 = np.array([-np.sin(az), np.cos(az), 0.0])
    a2 = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    return a1, a2


def projector_coords(scene: Scene, l: np.ndarray, optics: SimOptics) -> tuple[np.ndarray, np.ndarray]:
    """Projector (x, y) pixel coordinates of every camera sub-sample: two (S*S, H, W) float32 arrays."""
    hh, ww = scene.shape
    s = optics.supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    pw, ph = optics.projector_wh(scene.shape)
    a1, a2 = _axes(l)
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float64)
    h = scene.height.astype(np.float64)
    px, py = [], []
    for oy in offs:
        for ox in offs:
            wx = xs + ox - ww / 2
            wy = -(ys + oy - hh / 2)
            x = (wx * a1[0] + wy * a1[1] + h * a1[2]) * optics.projector_scale + pw / 2
            y = -(wx * a2[0] + wy * a2[1] + h * a2[2]) * optics.projector_scale + ph / 2
            px.append(x)
            py.append(y)
    return np.asarray(px, np.float32), np.asarray(py, np.float32)


def lit_fraction(scene: Scene, l: np.ndarray, pattern: Pattern, optics: SimOptics,
                 coords: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(H, W) fraction of each camera pixel's footprint that the pattern lights, after defocus."""
    if pattern.kind in ("white",):
        return np.ones(scene.shape, np.float32)
    if pattern.kind in ("black", "off"):
        return np.zeros(scene.shape, np.float32)
    pw, ph = optics.projector_wh(scene.shape)
    img = pattern.image(pw, ph)
    px, py = coords if coords is not None else projector_coords(scene, l, optics)
    ix = np.clip(np.floor(px).astype(np.int64), 0, pw - 1)
    iy = np.clip(np.floor(py).astype(np.int64), 0, ph - 1)
    frac = (img[iy, ix] > 127).mean(axis=0).astype(np.float32)
    if optics.defocus_px > 0:
        frac = cv2.GaussianBlur(frac, (0, 0), optics.defocus_px, borderType=cv2.BORDER_REFLECT)
    return np.clip(frac, 0.0, 1.0)


def emitted_fraction(pattern: Pattern, lit: np.ndarray, optics: SimOptics) -> np.ndarray:
    """(H, W) light reaching each pixel relative to full white: b + (1 - b) * lit, or 0 when off."""
    if pattern.kind == "off":
        return np.zeros_like(lit)
    b = optics.black_level
    return (b + (1.0 - b) * lit).astype(np.float32)


def radiance(scene: Scene, l: np.ndarray, pattern: Pattern, optics: SimOptics,
             coords: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (H, W, 3) image for one pattern and the (H, W) lit fraction that produced it (a scene that
    renders patterns itself, a Mitsuba scene, does so through its ``pattern_radiance``)."""
    own = getattr(scene, "pattern_radiance", None)
    if own is not None:
        return own(l, pattern, optics)  # type: ignore[no-any-return]
    lit = lit_fraction(scene, l, pattern, optics, coords)
    emitted = emitted_fraction(pattern, lit, optics)
    img = scene.direct(l) * emitted[..., None] + scene.global_(l, emitted)
    if optics.ambient > 0:
        img = img + optics.ambient * scene.albedo
    return img.astype(np.float32), lit


def frame_seed(seed: int, l: np.ndarray, pattern_id: str, repeat: int) -> np.random.Generator:
    az, el = az_el(l)
    key = f"{seed}|{az:.6f}|{el:.6f}|{pattern_id}|{repeat}".encode()
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key).digest()[:8], "little"))


def expose(signal: np.ndarray, optics: SimOptics, rng: np.random.Generator | None) -> np.ndarray:
    """Camera: noise, quantization and clipping. Returns uint16 with full scale 65535."""
    x = signal.astype(np.float32) * np.float32(optics.gain)
    if optics.noise and rng is not None:
        electrons = np.clip(x, 0, None) * np.float32(optics.full_well)
        sigma = np.sqrt(electrons + np.float32(optics.read_noise**2)) / np.float32(optics.full_well)
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * sigma
    levels = (1 << optics.bit_depth) - 1
    q = np.clip(np.round(x * np.float32(levels)), 0, levels)
    return np.round(q * np.float32(65535.0 / levels)).astype(np.uint16)


def expose_mean(signal: np.ndarray, optics: SimOptics, seed: int, l: np.ndarray, pattern_id: str,
                average: int = 1) -> np.ndarray:
    """The uint16 frame of `signal`: one exposure, or the rounded mean of `average` independent ones."""
    if average <= 1:
        return expose(signal, optics, frame_seed(seed, l, pattern_id, 0))
    acc = np.zeros(signal.shape, np.float64)
    for r in range(average):
        acc += expose(signal, optics, frame_seed(seed, l, pattern_id, r))
    return np.round(acc / average).astype(np.uint16)


def simulate_frame(scene: Scene, l: np.ndarray, pattern: Pattern, optics: SimOptics, seed: int,
                   average: int = 1, coords: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The uint16 (H, W, 3) frame a camera records for one light direction and pattern."""
    sig, _ = radiance(scene, l, pattern, optics, coords)
    return expose_mean(sig, optics, seed, l, pattern.id, average)


@dataclass(frozen=True)
class SimStack:
    """What a capture at one light position records, with the truth behind it."""

    frames: np.ndarray  # (K, H, W, 3) float32 full scale 1: the checkerboard frames
    lit_fraction: np.ndarray  # (K, H, W) true lit fraction of each pattern
    white: np.ndarray  # (H, W, 3)
    black: np.ndarray  # (H, W, 3)
    ambient: np.ndarray  # (H, W, 3) projector off
    direct: np.ndarray  # (H, W, 3) true direct
    global_: np.ndarray  # (H, W, 3) true global
    black_level: float


def simulate_stack(scene: Scene, l: np.ndarray, patterns: list[Pattern], seed: int = 0,
                   optics: SimOptics | None = None, average: int = 1) -> SimStack:
    """Frames of all `patterns` from light direction l, plus white/black/ambient frames and the truth."""
    from cbm.patterns import BLACK, OFF, WHITE

    optics = optics or SimOptics()
    coords = projector_coords(scene, l, optics)
    frames, lits = [], []
    for p in patterns:
        frames.append(simulate_frame(scene, l, p, optics, seed, average, coords))
        lits.append(lit_fraction(scene, l, p, optics, coords))
    f = [simulate_frame(scene, l, p, optics, seed, average, coords).astype(np.float32) / 65535.0
         for p in (WHITE, BLACK, OFF)]
    return SimStack(frames=np.asarray(frames, np.float32) / 65535.0, lit_fraction=np.asarray(lits),
                    white=f[0], black=f[1], ambient=f[2], direct=scene.direct(l).copy(),
                    global_=scene.global_(l).copy(), black_level=optics.black_level)


@dataclass(frozen=True)
class SeparatedCaptures:
    """Simulated checkerboard captures at several lights, each separated by `cbm.separation.separate`:
    the components a real capture would give, with their masks, and the full-on images."""

    direct: np.ndarray  # (N, H, W, 3)
    global_: np.ndarray  # (N, H, W, 3)
    valid: np.ndarray  # (N, H, W) bool
    reasons: np.ndarray  # (N, H, W) uint8
    full: np.ndarray  # (N, H, W, 3) white minus ambient: what a plain RTI capture records
    warning_codes: tuple[str, ...]


def separated_captures(scene: Scene, light_dirs: np.ndarray, *, seed: int = 0, optics: SimOptics | None = None,
                       known_lit_fraction: bool = True) -> SeparatedCaptures:
    """Capture (8 shifted 8 px checkerboards) and separate at every light; light i draws noise with seed + i.
    `known_lit_fraction` gives separation the projector-camera mapping (least squares), else max/min."""
    from cbm.patterns import PatternConfig
    from cbm.separation import separate

    pats = PatternConfig(square=8).patterns()
    ds, gs, vs, rs, fs = [], [], [], [], []
    codes: set[str] = set()
    for i, l in enumerate(np.asarray(light_dirs)):
        st = simulate_stack(scene, l, pats, seed=seed + i, optics=optics)
        sep = separate(st.frames, white=st.white, black=st.black, ambient=st.ambient,
                       lit_fraction=st.lit_fraction if known_lit_fraction else None)
        ds.append(sep.direct)
        gs.append(sep.global_)
        vs.append(sep.valid)
        rs.append(sep.reasons)
        fs.append(np.clip(st.white - st.ambient, 0, None))
        codes.update(str(c) for c in sep.info.get("warning_codes", ()) or ())
    return SeparatedCaptures(np.stack(ds), np.stack(gs), np.stack(vs), np.stack(rs), np.stack(fs),
                             tuple(sorted(codes)))
