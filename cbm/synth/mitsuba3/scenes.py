"""The Mitsuba scenes as data: meshes (from :mod:`cbm.synth.mitsuba3.meshes`) with a Mitsuba BSDF each.

Nothing here imports Mitsuba: a scene is a list of :class:`Part` whose ``bsdf`` is the plain dict that
``mitsuba.load_dict`` takes (a vertex-colour reflectance is written as ``{"type": "mesh_attribute", "name":
"vertex_color"}``, an image texture as ``{"type": "bitmap", "bitmap": ARRAY}`` with an (h, w, 3) array).
Sizes are in camera pixels, so a 64 px scene has the same character at the checker scale as a 96 px one;
geometry extends ``MARGIN`` px beyond the image so shadows and interreflection come in from outside the frame.
Same name, size and seed give the same geometry, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.synth.mitsuba3.meshes import (
    MeshData,
    cavity,
    height_field,
    merge,
    pebble,
    plate_with_holes,
    tube,
)

MARGIN = 16.0
VERTEX_COLOR: dict[str, Any] = {"type": "mesh_attribute", "name": "vertex_color"}


@dataclass(frozen=True, eq=False)
class Part:
    """One mesh and its material (a ``mitsuba.load_dict`` BSDF dict)."""

    name: str
    mesh: MeshData
    bsdf: dict[str, Any]


@dataclass(frozen=True, eq=False)
class SceneDef:
    """A Mitsuba scene before it meets the renderer: its parts, the projector's full-white irradiance
    ``exposure`` (radiance of a white Lambertian lit head-on, full-scale units, like the built-in scenes'
    ``exposure``) and what it is, in one line."""

    name: str
    size: int
    seed: int
    parts: tuple[Part, ...]
    exposure: float
    about: str
    params: dict[str, Any] = field(default_factory=dict)


def _diffuse(reflectance: Any) -> dict[str, Any]:
    return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": reflectance}}


def _rgb(v: tuple[float, float, float]) -> dict[str, Any]:
    return {"type": "rgb", "value": list(v)}


def _noise2d(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Smooth noise of unit standard deviation (white noise blurred by a Gaussian of ``sigma`` samples)."""
    from scipy.ndimage import gaussian_filter

    n = gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return n / (n.std() + 1e-12)


def _extent(size: int) -> float:
    return size / 2 + MARGIN


def _ground(size: int, z: float, colour: tuple[float, float, float]) -> Part:
    e = _extent(size) + 8
    return Part("ground", height_field(np.full((2, 2), z, np.float32), e), _diffuse(_rgb(colour)))


def cloth(size: int, rng: np.random.Generator) -> SceneDef:
    """Plain weave: warp threads along y, weft along x, each an elliptical tube going over and under the
    crossing threads. Threads overhang their own footprint (round undersides) and leave gaps down to the
    dark backing: height steps and overhangs no height field has."""
    period, e = 10.0, _extent(size)
    amp, across, vertical = 0.2 * period, 0.44 * period, 0.2 * period
    s = np.arange(-e, e + 0.25, 0.5)
    parts = []
    for axis, base in ((0, (0.62, 0.17, 0.12)), (1, (0.16, 0.26, 0.58))):
        tubes = []
        for k, c in enumerate(np.arange(-e + period / 2, e, period)):
            z = amp * np.cos(np.pi * s / period + np.pi * k + (np.pi if axis else 0.0))
            path = np.stack([np.full_like(s, c), s, z], 1) if axis == 0 else np.stack([s, np.full_like(s, c), z], 1)
            fibre = 1 + 0.18 * _noise2d(rng, (len(s), 1), 3.0)[:, 0]
            col = np.clip(np.asarray(base)[None, :] * fibre[:, None], 0.02, 0.95)
            tubes.append(tube(path, (across / 2, vertical), sides=12, color=col))
        parts.append(Part("warp" if axis == 0 else "weft", merge(tubes), _diffuse(VERTEX_COLOR)))
    parts.append(_ground(size, -amp - vertical - 0.5, (0.05, 0.05, 0.05)))
    return SceneDef("cloth", size, 0, tuple(parts), 0.6,
                    "plain-weave cloth: red warp and blue weft tubes, 10 px period, gaps to a dark backing")


def gravel(size: int, rng: np.random.Generator) -> SceneDef:
    """Lumpy, randomly oriented ellipsoidal stones partly sunk into sand: undercuts where a stone bulges
    over its contact, cast shadows on the sand and on each other, interreflection between stones."""
    e = _extent(size)
    stones = []
    for _ in range(int((2 * e) ** 2 / 55)):
        r = rng.uniform(3.0, 7.5)
        radii = np.array([r, r * rng.uniform(0.6, 1.0), r * rng.uniform(0.45, 0.75)])
        c = np.array([rng.uniform(-e, e), rng.uniform(-e, e), 0.0])
        c[2] = radii[2] * rng.uniform(0.1, 0.5)
        m = pebble(rng, c, radii)
        tone = rng.uniform(0.25, 0.7)
        tint = np.array([1.0, 0.93, 0.82]) * tone * (1 + 0.05 * rng.standard_normal(3))
        speck = 1 + 0.15 * rng.standard_normal((len(m.vertices), 1))
        stones.append(MeshData(m.vertices, m.faces, None, np.clip(tint * speck, 0.03, 0.9).astype(np.float32)))
    n = int(2 * (e + 8)) + 1
    sand = height_field(0.4 * _noise2d(rng, (n, n), 1.5).astype(np.float32), e + 8)
    return SceneDef("gravel", size, 0, (Part("stones", merge(stones), _diffuse(VERTEX_COLOR)),
                                        Part("sand", sand, _diffuse(_rgb((0.42, 0.36, 0.28))))), 0.6,
                    "gravel: lumpy ellipsoid stones 3-7.5 px, partly sunk in sand, undercut")


def foam(size: int, rng: np.random.Generator) -> SceneDef:
    """A bright foam: a plate pierced by round openings into spherical pores wider than their openings
    (undercut walls the camera cannot see, deep cavities with strong interreflection)."""
    e = _extent(size)
    holes: list[tuple[float, float, float, float]] = []  # x, y, opening, pore radius
    for _ in range(4000):
        r = rng.uniform(2.5, 6.0)
        big = r * rng.uniform(1.3, 1.7)
        x, y = rng.uniform(-e, e, 2)
        if all(np.hypot(x - a, y - b) > big + bb + 0.8 for a, b, _, bb in holes):
            holes.append((x, y, r, big))
    hole_arr = np.array([(x, y, r) for x, y, r, _ in holes])
    plate = plate_with_holes(e, 0.5, hole_arr)
    pores = merge([cavity((x, y), r, big) for x, y, r, big in holes])
    colour = _rgb((0.85, 0.72, 0.38))
    deepest = max(big * 2 for *_, big in holes)
    return SceneDef("foam", size, 0, (Part("plate", plate, _diffuse(colour)), Part("pores", pores, _diffuse(colour)),
                                      _ground(size, -deepest - 1, (0.3, 0.25, 0.12))), 0.6,
                    f"foam: plate with {len(holes)} round openings (2.5-6 px) into undercut spherical pores, "
                    "albedo 0.85")


def brushed(size: int, rng: np.random.Generator) -> SceneDef:
    """Brushed aluminium: an anisotropic GGX conductor (alpha 0.1 along the brushing, 0.4 across) on a
    hammered plate with engraved grooves (cast shadows, highlights stretched across the brushing)."""
    e = _extent(size)
    n = int(round(4 * e)) + 1
    xs = np.linspace(-e, e, n)
    xx, yy = np.meshgrid(xs, xs[::-1])
    h = 1.2 * _noise2d(rng, (n, n), 14.0)
    for _ in range(5):  # engraved grooves, straight at random angles
        a = rng.uniform(0, np.pi)
        d = (xx - rng.uniform(-e, e)) * np.sin(a) - (yy - rng.uniform(-e, e)) * np.cos(a)
        h -= 2.5 * np.exp(-0.5 * (d / 1.2) ** 2)
    for _ in range(int(e * e / 60)):  # hammer dents, slopes up to ~35 deg
        cx, cy, r = rng.uniform(-e, e), rng.uniform(-e, e), rng.uniform(2.5, 6.0)
        h -= 0.6 * r * np.exp(-0.5 * ((xx - cx) ** 2 + (yy - cy) ** 2) / r**2)
    bsdf = {"type": "roughconductor", "material": "Al", "distribution": "ggx", "alpha_u": 0.1, "alpha_v": 0.4}
    return SceneDef("brushed", size, 0, (Part("plate", height_field(h.astype(np.float32), e), bsdf),), 0.25,
                    "brushed aluminium: anisotropic GGX (alpha_u 0.1, alpha_v 0.4), hammer dents and engraved grooves")


def coin(size: int, rng: np.random.Generator) -> SceneDef:
    """A copper coin on a dark cloth: raised rim (a 4 px vertical step), an embossed motif of rings and
    bars, a domed field, a rough conductor (GGX alpha 0.3)."""
    from scipy.ndimage import gaussian_filter

    e = _extent(size)
    n = int(round(4 * e)) + 1
    xs = np.linspace(-e, e, n)
    xx, yy = np.meshgrid(xs, xs[::-1])
    rr = np.hypot(xx, yy)
    radius = 0.44 * size
    motif = np.zeros_like(xx)
    for _ in range(3):
        c = rng.uniform(-0.3, 0.3, 2) * radius
        r0 = rng.uniform(0.15, 0.5) * radius
        motif = np.maximum(motif, (np.abs(np.hypot(xx - c[0], yy - c[1]) - r0) < 1.5).astype(float))
    for _ in range(4):
        a = rng.uniform(0, np.pi)
        c = rng.uniform(-0.4, 0.4, 2) * radius
        u = (xx - c[0]) * np.cos(a) + (yy - c[1]) * np.sin(a)
        v = -(xx - c[0]) * np.sin(a) + (yy - c[1]) * np.cos(a)
        motif = np.maximum(motif, ((np.abs(u) < rng.uniform(4, 10)) & (np.abs(v) < 1.5)).astype(float))
    motif = gaussian_filter(motif, 0.6) * 2.5
    dome = 3.0 * np.clip(1 - (rr / radius) ** 2, 0, 1)
    h = np.where(rr < radius, 3.0 + dome + motif * (rr < radius - 4) + 1.5 * (rr > radius - 3), 0.0)
    on_coin = rr < radius
    hf = height_field(h.astype(np.float32), e)
    inside = on_coin.ravel()[hf.faces].any(axis=1)
    metal = MeshData(hf.vertices, hf.faces[inside], hf.uv)
    table = MeshData(hf.vertices, hf.faces[~inside], hf.uv)
    bsdf = {"type": "roughconductor", "material": "Cu", "distribution": "ggx", "alpha": 0.3}
    return SceneDef("coin", size, 0, (Part("coin", metal, bsdf),
                                      Part("table", table, _diffuse(_rgb((0.08, 0.08, 0.1))))), 0.35,
                    f"copper coin, radius {radius:.0f} px: 4.5 px rim step, embossed rings and bars, GGX alpha 0.3")


def painted(size: int, rng: np.random.Generator) -> SceneDef:
    """Impasto paint under varnish: overlapping brush strokes (ridged height up to ~3 px) in several paint
    colours, a rough plastic BSDF (diffuse paint under a dielectric coat, GGX alpha 0.08, IOR 1.5)."""
    e = _extent(size)
    n = int(round(4 * e)) + 1
    xs = np.linspace(-e, e, n)
    xx, yy = np.meshgrid(xs, xs[::-1])
    h = np.zeros_like(xx)
    col = np.broadcast_to(np.array([0.75, 0.72, 0.65]), (*xx.shape, 3)).copy()
    paints = np.array([[0.7, 0.15, 0.1], [0.1, 0.25, 0.6], [0.85, 0.7, 0.15], [0.15, 0.45, 0.2], [0.9, 0.9, 0.85]])
    for _ in range(int(e * e / 40)):
        a = rng.uniform(0, np.pi)
        c = rng.uniform(-e, e, 2)
        length, width = rng.uniform(8, 22), rng.uniform(2.5, 5)
        u = (xx - c[0]) * np.cos(a) + (yy - c[1]) * np.sin(a)
        v = -(xx - c[0]) * np.sin(a) + (yy - c[1]) * np.cos(a)
        inside = (np.abs(u) < length / 2) & (np.abs(v) < width / 2)
        ridge = 1.0 + 0.5 * np.cos(np.pi * v / width * 3) ** 2  # bristle ridges across the stroke
        taper = np.clip(1 - np.abs(u) / (length / 2), 0, 1) ** 0.3
        stroke = np.where(inside, 1.2 * ridge * taper, 0.0)
        h = np.where(inside, np.maximum(h, h * 0.5 + stroke), h)
        col[inside] = paints[rng.integers(len(paints))] * rng.uniform(0.85, 1.1)
    from scipy.ndimage import gaussian_filter

    h = gaussian_filter(h, 1.0)
    hf = height_field(h.astype(np.float32), e)
    v = hf.vertices
    uv = np.stack([(v[:, 0] + e) / (2 * e), (e - v[:, 1]) / (2 * e)], 1).astype(np.float32)  # row 0 at the top
    paint = {"type": "bitmap", "bitmap": np.clip(col, 0.02, 0.95).astype(np.float32), "raw": True,
             "filter_type": "bilinear"}
    bsdf = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.08, "int_ior": 1.5,
            "diffuse_reflectance": paint}
    hf = MeshData(v, hf.faces, uv)
    return SceneDef("painted", size, 0, (Part("paint", hf, bsdf),), 0.6,
                    "impasto brush strokes (ridged, up to ~3 px) under varnish: roughplastic GGX alpha 0.08")


BUILDERS: dict[str, Callable[[int, np.random.Generator], SceneDef]] = {
    "cloth": cloth, "gravel": gravel, "foam": foam, "brushed": brushed, "coin": coin, "painted": painted}
SCENES = tuple(BUILDERS)


def build(name: str, size: int, seed: int = 0) -> SceneDef:
    """The scene ``name`` at ``size`` x ``size`` pixels from ``seed``.

    Raises
    ------
    ValueError
        For an unknown name or a size below 8.
    """
    if name not in BUILDERS:
        raise ValueError(f"unknown Mitsuba scene '{name}': expected one of {', '.join(SCENES)}")
    if size < 8:
        raise ValueError(f"scene size must be at least 8, got {size}")
    rng = np.random.default_rng([seed, SCENES.index(name), 3])
    d = BUILDERS[name](size, rng)
    return SceneDef(d.name, size, seed, d.parts, d.exposure, d.about, {**d.params, "seed": seed, "size": size})
