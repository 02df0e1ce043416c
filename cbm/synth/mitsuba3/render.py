"""Rendering a :class:`~cbm.synth.mitsuba3.scenes.SceneDef` with Mitsuba 3 (``scalar_rgb``), cached on disk.

Camera: orthographic, straight down, one world unit per pixel, pixel (row i, column j) centred on world
``(j - W/2, H/2 - i)`` (the built-in simulator's convention, so ``cbm.synth.capture.projector_coords`` maps
it). Projector: Mitsuba's ``projector`` emitter (a pinhole with an irradiance texture) placed ``DISTANCE`` px
away along the light direction, its image axes those of ``cbm.synth.capture`` (x along the light's azimuth
normal, up toward +z), field of view so that one texture pixel covers ``1 / projector_scale`` px at the
sample: at 8000 px the perspective departs from the simulator's orthographic projector by under 0.1 px
across a 96 px scene. Its ``scale`` makes a full-white texture give irradiance ``exposure`` on a surface
facing the light (radiance ``exposure * albedo`` on a white Lambertian lit head-on).

Direct = path tracing with ``max_depth=2`` (emitter -> surface -> camera, one bounce); full = ``max_depth=-1``
(unbounded, Russian roulette after depth 5). Both use the same sampler seed, so the first bounce of the full
render draws the same samples as the direct one: ``full - direct`` (the global component) carries the noise of
the later bounces only.

Cache: every render is a float32 ``.npy`` named by the SHA-256 of its content key (scene name, size, seed,
the hash of its meshes and materials, light, texture bytes, depth, spp, sampler and its seed, Mitsuba version,
``CACHE_VERSION``) under ``cache_dir()``:
``$CBM_MITSUBA_CACHE`` or ``~/.cache/cbm-rig/mitsuba`` (outside any repository; ``bench/out/`` is another
place git ignores).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cbm.synth.mitsuba3.meshes import compact
from cbm.synth.mitsuba3.scenes import SceneDef

CACHE_VERSION = 2
DISTANCE = 8000.0
CAMERA_HEIGHT = 1000.0
VARIANT = "scalar_rgb"
SAMPLER = "ldsampler"  # low-discrepancy: 5-7x less pixel-footprint noise than "independent" at 64 spp


class MitsubaMissing(RuntimeError):
    """Mitsuba 3 is not installed (``pip install 'cbm-rig[mitsuba]'``)."""


def mitsuba() -> Any:
    """The ``mitsuba`` module with the ``scalar_rgb`` variant set.

    Raises
    ------
    MitsubaMissing
        When Mitsuba 3 is not importable or lacks the variant.
    """
    try:
        import mitsuba as mi
    except ImportError:
        raise MitsubaMissing("Mitsuba scenes need Mitsuba 3: pip install 'cbm-rig[mitsuba]'") from None
    if mi.variant() != VARIANT:
        try:
            mi.set_variant(VARIANT)
        except (ImportError, AttributeError, ValueError) as exc:
            raise MitsubaMissing(f"Mitsuba has no {VARIANT} variant ({exc})") from None
        mi.set_log_level(mi.LogLevel.Error)  # no per-render chatter on stderr
    return mi


def available() -> bool:
    """Whether Mitsuba 3 with the ``scalar_rgb`` variant can be used."""
    try:
        mitsuba()
    except MitsubaMissing:
        return False
    return True


def cache_dir() -> Path:
    """Where renders are cached: ``$CBM_MITSUBA_CACHE`` or ``~/.cache/cbm-rig/mitsuba``."""
    env = os.environ.get("CBM_MITSUBA_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cbm-rig" / "mitsuba"


def projector_axes(l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The projector image's x and up axes for light direction ``l`` (those of ``cbm.synth.capture``)."""
    l = np.asarray(l, np.float64) / np.linalg.norm(l)
    az = np.arctan2(l[1], l[0])
    el = np.arcsin(np.clip(l[2], -1, 1))
    a1 = np.array([-np.sin(az), np.cos(az), 0.0])
    a2 = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    return a1, a2


class Renderer:
    """Mitsuba objects for one scene (meshes built once) and the renders of it, cached on disk."""

    def __init__(self, scene: SceneDef, *, cache: Path | None = None) -> None:
        self.scene = scene
        self.cache = cache if cache is not None else cache_dir()
        self._shapes: dict[str, Any] | None = None
        self._geometry: Any = None
        self._hash: dict[str, str] = {}
        self.renders = 0  # renders actually computed (not from the cache)
        self.render_s = 0.0

    # ---- Mitsuba objects -------------------------------------------------------------------------------
    def shapes(self) -> dict[str, Any]:
        """``load_dict`` entries of the scene's meshes (Mitsuba ``Mesh`` objects, built on first use)."""
        if self._shapes is None:
            mi = mitsuba()
            out: dict[str, Any] = {}
            for part in self.scene.parts:
                m = compact(part.mesh)
                props = mi.Properties()
                props["bsdf"] = mi.load_dict(_with_bitmaps(mi, part.bsdf))
                mesh = mi.Mesh(part.name, len(m.vertices), len(m.faces), props=props,
                               has_vertex_normals=True, has_vertex_texcoords=m.uv is not None)
                params = mi.traverse(mesh)
                params["vertex_positions"] = np.ascontiguousarray(m.vertices, np.float32).ravel()
                params["faces"] = np.ascontiguousarray(m.faces, np.uint32).ravel()
                if m.uv is not None:
                    params["vertex_texcoords"] = np.ascontiguousarray(m.uv, np.float32).ravel()
                params.update()
                mesh.recompute_vertex_normals()  # smooth shading: a faceted metal would sparkle per triangle
                if m.color is not None:
                    mesh.add_attribute("vertex_color", 3, np.ascontiguousarray(m.color, np.float32).ravel())
                out[part.name] = mesh
            self._shapes = out
        return self._shapes

    def _sensor(self, spp: int) -> dict[str, Any]:
        mi = mitsuba()
        n = self.scene.size
        T = mi.ScalarTransform4f
        to_world = T().look_at(origin=[-0.5, 0.5, CAMERA_HEIGHT], target=[-0.5, 0.5, 0.0], up=[0, 1, 0]) \
            @ T().scale([n / 2, n / 2, 1])
        return {"type": "orthographic", "to_world": to_world, "near_clip": 1.0, "far_clip": 2 * CAMERA_HEIGHT,
                "film": {"type": "hdrfilm", "width": n, "height": n, "rfilter": {"type": "box"},
                         "pixel_format": "rgb"},
                "sampler": {"type": SAMPLER, "sample_count": spp}}

    def _projector(self, l: np.ndarray, texture: np.ndarray, span: float) -> dict[str, Any]:
        mi = mitsuba()
        l = np.asarray(l, np.float64) / np.linalg.norm(l)
        fov = float(np.degrees(2 * np.arctan(span / 2 / DISTANCE)))
        rgb = np.ascontiguousarray(np.repeat(texture[..., None], 3, axis=2), np.float32)
        _, up = projector_axes(l)
        return {"type": "projector", "fov": fov, "fov_axis": "x",
                "scale": self.scene.exposure * DISTANCE**2,
                "irradiance": {"type": "bitmap", "bitmap": mi.Bitmap(rgb), "filter_type": "nearest", "raw": True,
                               "wrap_mode": "clamp"},
                "to_world": mi.ScalarTransform4f().look_at(origin=(l * DISTANCE).tolist(), target=[0, 0, 0],
                                                          up=up.tolist())}

    def _scene(self, l: np.ndarray, texture: np.ndarray, max_depth: int, spp: int, span: float) -> Any:
        mi = mitsuba()
        d: dict[str, Any] = {"type": "scene", "integrator": {"type": "path", "max_depth": int(max_depth)},
                             "sensor": self._sensor(spp), "projector": self._projector(l, texture, span)}
        d.update(self.shapes())
        return mi.load_dict(d)

    def geometry(self) -> Any:
        """A Mitsuba scene of the meshes alone (for ray casts: heights, normals, shadows)."""
        if self._geometry is None:
            d: dict[str, Any] = {"type": "scene"}
            d.update(self.shapes())
            self._geometry = mitsuba().load_dict(d)
        return self._geometry

    # ---- renders ---------------------------------------------------------------------------------------
    def geometry_hash(self) -> str:
        """SHA-256 of every mesh array and material: the scene's content, whatever code built it."""
        if "geometry" not in self._hash:
            h = hashlib.sha256()
            for part in self.scene.parts:
                h.update(part.name.encode())
                for a in (part.mesh.vertices, part.mesh.faces, part.mesh.uv, part.mesh.color):
                    h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
                h.update(json.dumps(part.bsdf, sort_keys=True, default=_array_digest).encode())
            self._hash["geometry"] = h.hexdigest()
        return self._hash["geometry"]

    def key(self, l: np.ndarray, texture: np.ndarray, max_depth: int, spp: int, seed: int,
            span: float) -> str:
        """The content key of one render."""
        mi = mitsuba()
        tex = hashlib.sha256(np.ascontiguousarray(texture, np.float32).tobytes()).hexdigest()
        doc = {"v": CACHE_VERSION, "mitsuba": mi.__version__, "variant": VARIANT, "sampler": SAMPLER,
               "scene": self.scene.name,
               "size": self.scene.size, "seed": self.scene.seed, "geometry": self.geometry_hash(),
               "light": np.round(np.asarray(l, np.float64), 9).tolist(), "texture": tex,
               "texture_shape": list(texture.shape), "max_depth": int(max_depth), "spp": int(spp),
               "sample_seed": int(seed), "span": float(span), "distance": DISTANCE}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()

    def render(self, l: np.ndarray, texture: np.ndarray, *, max_depth: int, spp: int, seed: int,
               span: float) -> np.ndarray:
        """(H, W, 3) float32 radiance for light direction ``l`` with the projector showing ``texture``
        ((h, w) float, 1 = full white) whose width covers ``span`` px across the light's beam, from the
        cache when it is there."""
        import time

        key = self.key(l, texture, max_depth, spp, seed, span)
        path = self.cache / key[:2] / f"{key}.npy"
        if path.exists():
            try:
                return np.load(path)
            except (OSError, ValueError):
                pass  # a damaged cache entry is rendered again
        t0 = time.perf_counter()
        mi = mitsuba()
        img = np.asarray(mi.render(self._scene(l, texture, max_depth, spp, span), spp=int(spp),
                                   seed=int(seed)), np.float32)[..., :3]
        self.render_s += time.perf_counter() - t0
        self.renders += 1
        img = np.where(np.isfinite(img), img, 0.0).astype(np.float32)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, img)
        os.replace(tmp, path)
        return img

    # ---- ray casts -------------------------------------------------------------------------------------
    def first_hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At each pixel centre, straight down: (H, W) height of the first surface, (H, W, 3) its shading
        normal (facing the camera) and (H, W) bool hit. One Mitsuba ``aov`` render (position and shading
        normal) with one unjittered sample per pixel, i.e. exactly at the pixel centres."""
        mi = mitsuba()
        sensor = self._sensor(1)
        sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
        d: dict[str, Any] = {"type": "scene", "integrator": {"type": "aov", "aovs": "pp:position,nn:sh_normal"},
                             "sensor": sensor}
        d.update(self.shapes())
        img = np.asarray(mi.render(mi.load_dict(d), spp=1), np.float64)
        normal = img[..., 3:6]
        length = np.linalg.norm(normal, axis=-1)
        hit = length > 0.5  # a miss leaves the AOVs at zero
        normal = np.where(hit[..., None], normal / np.maximum(length, 1e-12)[..., None], [0.0, 0.0, 1.0])
        normal = np.where(normal[..., 2:3] < 0, -normal, normal)
        height = np.where(hit, img[..., 2], 0.0)
        return height.astype(np.float32), normal.astype(np.float32), hit

    def visibility(self, l: np.ndarray, height: np.ndarray) -> np.ndarray:
        """(H, W) 1 where the projector's pinhole sees the first surface point of each pixel centre."""
        mi = mitsuba()
        n = self.scene.size
        sc = self.geometry()
        src = np.asarray(l, np.float64) / np.linalg.norm(l) * DISTANCE
        out = np.zeros((n, n), np.float32)
        for i in range(n):
            for j in range(n):
                p = np.array([j - n / 2, n / 2 - i, height[i, j]])
                d = src - p
                dist = float(np.linalg.norm(d))
                ray = mi.Ray3f(mi.Ray3f(p + d / dist * 1e-2, d / dist), dist * (1 - 1e-6))
                out[i, j] = 0.0 if sc.ray_test(ray) else 1.0
        return out


def _with_bitmaps(mi: Any, d: dict[str, Any]) -> dict[str, Any]:
    """A BSDF dict with every ``"bitmap": ndarray`` entry made a Mitsuba ``Bitmap``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _with_bitmaps(mi, v)
        elif k == "bitmap" and isinstance(v, np.ndarray):
            out[k] = mi.Bitmap(np.ascontiguousarray(v, np.float32))
        else:
            out[k] = v
    return out


def _array_digest(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    return str(x)
