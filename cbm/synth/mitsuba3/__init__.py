"""A second, independent scene source: meshes of real geometry rendered by Mitsuba 3 (optional extra,
``pip install 'cbm-rig[mitsuba]'``).

:class:`MitsubaScene` has the built-in scenes' ground-truth shape (``direct(l)``, ``global_(l)``,
``full(l)``, ``visibility(l)``, ``shape``, ``height``, ``normals``), so ``cbm.synth.scene.make_scene`` hands
one out for a name ``mitsuba:NAME`` and every bench and the simulated rig (``rig capture --scene
mitsuba:NAME``) use it like a built-in scene. A projected pattern is rendered by Mitsuba itself
(:meth:`MitsubaScene.pattern_radiance`, which ``cbm.synth.capture.radiance`` calls): the projector shows the
checkerboard through its own optics and the path tracer carries it through every bounce, instead of the
built-in simulator's linear model of the global component.

The scenes are in :mod:`cbm.synth.mitsuba3.scenes`, the renderer and its disk cache in
:mod:`cbm.synth.mitsuba3.render`. Nothing here imports Mitsuba until a render or ray cast is asked for.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.synth.mitsuba3.render import MitsubaMissing, Renderer, available, cache_dir
from cbm.synth.mitsuba3.scenes import SCENES, SceneDef, build

__all__ = ["PREFIX", "SCENES", "MitsubaMissing", "MitsubaScene", "available", "cache_dir", "components",
           "is_mitsuba_name", "make_mitsuba_scene"]

PREFIX = "mitsuba:"
DEFAULT_SPP = 64  # truth renders (direct, full) at the fit and held-out lights
DEFAULT_FRAME_SPP = 16  # checkerboard frames
SPP_ALLOWED = (1, 4, 16, 64, 256, 1024)  # the low-discrepancy sampler takes squares of powers of two
TEXEL = 4  # texels per projector pixel of a defocused pattern


def is_mitsuba_name(name: str) -> bool:
    """Whether a scene name asks for a Mitsuba scene (``mitsuba:NAME``)."""
    return name.startswith(PREFIX)


def _sample_seed(*parts: Any) -> int:
    key = "|".join(str(p) for p in parts).encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "little") & 0x7FFFFFFF


@dataclass(eq=False)
class MitsubaScene:
    """A Mitsuba scene with the built-in scenes' ground-truth interface (arrays float32, full scale 1).

    ``spp`` samples per pixel for the truth renders, ``frame_spp`` for pattern frames; ``sample_seed``
    changes every render's sampler seed (two scenes that differ only in it measure the render noise).
    """

    definition: SceneDef
    spp: int = DEFAULT_SPP
    frame_spp: int = DEFAULT_FRAME_SPP
    sample_seed: int = 0
    params: dict[str, Any] = field(default_factory=dict)
    _renderer: Renderer | None = field(default=None, repr=False)
    _memo: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return PREFIX + self.definition.name

    @property
    def shape(self) -> tuple[int, int]:
        return (self.definition.size, self.definition.size)

    @property
    def exposure(self) -> float:
        return self.definition.exposure

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.definition)
        return self._renderer

    # ---- geometry by ray casting -----------------------------------------------------------------------
    def _hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if "hits" not in self._memo:
            self._memo["hits"] = self.renderer.first_hits()
        return self._memo["hits"]  # type: ignore[no-any-return]

    @property
    def height(self) -> np.ndarray:
        """(H, W) height (px) of the first surface seen at each pixel centre: what the projector-camera
        mapping needs (``cbm.synth.capture.projector_coords``)."""
        return self._hits()[0]

    @property
    def normals(self) -> np.ndarray:
        """(H, W, 3) shading normal of the first surface seen at each pixel centre."""
        return self._hits()[1]

    def visibility(self, l: np.ndarray) -> np.ndarray:
        """(H, W) 1 where the first surface point of a pixel centre sees the projector, else 0."""
        key = "vis" + _light_key(l)
        if key not in self._memo:
            self._memo[key] = self.renderer.visibility(_unit(l), self.height)
        return self._memo[key]  # type: ignore[no-any-return]

    @property
    def albedo(self) -> np.ndarray:
        """(H, W, 3) an effective albedo: the direct image lit head-on over the exposure (what room light
        reflects, for a simulated ambient)."""
        return np.clip(self.direct(np.array([0.0, 0.0, 1.0])) / np.float32(self.exposure), 0, 1)

    # ---- light transport -------------------------------------------------------------------------------
    def _white(self) -> tuple[np.ndarray, float]:
        from cbm.synth.capture import SimOptics

        return np.ones((4, 4), np.float32), float(SimOptics().projector_wh(self.shape)[0])

    def _render(self, l: np.ndarray, texture: tuple[np.ndarray, float], depth: int, spp: int,
                tag: str) -> np.ndarray:
        seed = _sample_seed(self.definition.seed, self.sample_seed, tag, _light_key(l))
        return self.renderer.render(_unit(l), texture[0], max_depth=depth, spp=spp, seed=seed, span=texture[1])

    def direct(self, l: np.ndarray) -> np.ndarray:
        """(H, W, 3) true direct component (one bounce, ``max_depth=2``) under full white light from l."""
        return self._render(l, self._white(), 2, self.spp, "white")

    def full(self, l: np.ndarray) -> np.ndarray:
        """(H, W, 3) the full path-traced image under full white light from l."""
        return self._render(l, self._white(), -1, self.spp, "white")

    def global_(self, l: np.ndarray, emitted: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) true global component under full white light: the full render minus the direct one
        (same samples for the first bounce).

        Raises
        ------
        ValueError
            For a per-pixel ``emitted`` (the built-in scenes' pattern model): a Mitsuba scene renders
            patterns itself, see :meth:`pattern_radiance`.
        """
        if emitted is not None:
            raise ValueError("a Mitsuba scene renders projected patterns itself (pattern_radiance)")
        return np.clip(self.full(l) - self.direct(l), 0.0, None).astype(np.float32)

    def pattern_texture(self, pattern: Any, optics: Any, l: np.ndarray) -> tuple[np.ndarray, float]:
        """The projector's texture for ``pattern`` from light direction ``l``, ``b + (1 - b) * checker``, and
        the width in px it covers on the sample.

        ``optics.defocus_px`` is a Gaussian sigma *on the sample, in camera pixels* (``SimOptics``), so the
        texture is blurred by it across the beam and by ``sin(elevation)`` times it along the image's up axis,
        which the sample stretches by ``1 / sin(elevation)``: isotropic on the sample plane, as the simulator's
        lit fractions assume (an isotropic blur of the texture left them 2-4% off and the least-squares
        separation 4x worse than max/min on a flat plate)."""
        import cv2

        pw, ph = optics.projector_wh(self.shape)
        img = pattern.image(pw, ph).astype(np.float32) / 255.0
        sigma = float(optics.defocus_px) * float(optics.projector_scale)
        if sigma > 0:  # blurred at 4 texels per projector pixel, so the nearest-texel lookup has no staircase
            img = np.repeat(np.repeat(img, TEXEL, axis=0), TEXEL, axis=1)
            sigma *= TEXEL
            sin_el = float(np.clip(_unit(l)[2], 0.05, 1.0))
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=max(sigma * sin_el, 1e-3),
                                   borderType=cv2.BORDER_REFLECT)
        b = float(optics.black_level)
        return (b + (1.0 - b) * img).astype(np.float32), pw / float(optics.projector_scale)

    def pattern_radiance(self, l: np.ndarray, pattern: Any, optics: Any) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free (H, W, 3) image of the projector showing ``pattern`` from l, path traced, and the
        (H, W) lit fraction the simulator's projector-camera mapping predicts for it.

        White is the full truth render, black ``b`` times it (the emitter is linear), off is dark; a
        checkerboard is its own render at ``frame_spp``."""
        from cbm.synth.capture import lit_fraction

        lit = lit_fraction(self, _unit(l), pattern, optics)  # type: ignore[arg-type]
        if pattern.kind == "white":
            img = self.full(l)
        elif pattern.kind == "black":
            img = self.full(l) * np.float32(optics.black_level)
        elif pattern.kind == "off":
            img = np.zeros((*self.shape, 3), np.float32)
        else:
            tex = self.pattern_texture(pattern, optics, l)
            img = self._render(l, tex, -1, self.frame_spp, f"pattern:{pattern.id}")
        if optics.ambient > 0 and pattern.kind != "off":
            img = img + np.float32(optics.ambient) * self.albedo
        elif optics.ambient > 0:
            img = np.float32(optics.ambient) * self.albedo
        return img.astype(np.float32), lit

    def with_params(self, **changes: Any) -> MitsubaScene:
        """A copy with ``spp``, ``frame_spp`` or ``sample_seed`` replaced.

        Raises
        ------
        ValueError
            For any other field (a Mitsuba scene's geometry is fixed by its name, size and seed), or a sample
            count not in ``SPP_ALLOWED``.
        """
        bad = set(changes) - {"spp", "frame_spp", "sample_seed"}
        if bad:
            raise ValueError(f"Mitsuba scenes take only spp, frame_spp and sample_seed, not {', '.join(sorted(bad))}")
        for k in ("spp", "frame_spp"):
            if k in changes and int(changes[k]) not in SPP_ALLOWED:
                raise ValueError(f"{k}: expected one of {', '.join(map(str, SPP_ALLOWED))}, got {changes[k]}")
        return MitsubaScene(self.definition, **{"spp": self.spp, "frame_spp": self.frame_spp,
                                                "sample_seed": self.sample_seed, **changes},
                            params=dict(self.params))


def _unit(l: np.ndarray) -> np.ndarray:
    l = np.asarray(l, np.float64).reshape(3)
    n = float(np.linalg.norm(l))
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"light direction must be a non-zero finite 3-vector, got {l}")
    return l / n


def _light_key(l: np.ndarray) -> str:
    return ",".join(f"{v:.9f}" for v in _unit(l))


def make_mitsuba_scene(name: str, size: tuple[int, int] | int = (64, 64), seed: int = 0,
                       **overrides: Any) -> MitsubaScene:
    """The Mitsuba scene ``mitsuba:NAME`` (or bare ``NAME``) at a square size.

    Raises
    ------
    ValueError
        For an unknown name, a non-square size or an override other than ``spp``, ``frame_spp``,
        ``sample_seed``.
    """
    bare = name[len(PREFIX):] if is_mitsuba_name(name) else name
    hh, ww = (size, size) if isinstance(size, int) else size
    if hh != ww:
        raise ValueError(f"Mitsuba scenes are square, got {ww}x{hh}")
    if bare not in SCENES:
        raise ValueError(f"unknown scene '{name}': expected one of {', '.join(PREFIX + s for s in SCENES)}")
    scene = MitsubaScene(build(bare, int(hh), int(seed)), params={"seed": seed, "source": "mitsuba"})
    return scene.with_params(**overrides) if overrides else scene


def components(name: str, light_dirs: np.ndarray, size: int = 64, seed: int = 0,
               **overrides: Any) -> tuple[np.ndarray, np.ndarray]:
    """True (direct, global) components of the Mitsuba scene ``name`` at each light: two (N, H, W, 3) float32
    arrays, the shape ``cbm.data.make_fit_input`` takes (renders come from the cache when they are there).

    Raises
    ------
    ValueError
        As :func:`make_mitsuba_scene`, or for light directions that are not (N, 3).
    """
    l = np.asarray(light_dirs, np.float64)
    if l.ndim != 2 or l.shape[1] != 3:
        raise ValueError(f"light_dirs: expected shape (N, 3), got {l.shape}")
    s = make_mitsuba_scene(name, size, seed, **overrides)
    return np.stack([s.direct(x) for x in l]), np.stack([s.global_(x) for x in l])
