"""Calibration targets for the simulator: a mirror (chrome) sphere and a matte white reference patch,
composited into a simulated frame before the camera's noise, plus an arm whose true light direction
differs from the commanded one by known offsets.

It is a compositing step on the noise-free radiance of `cbm.synth.capture.radiance`, so a test or a camera
can apply it to any scene: `render_frame` is `simulate_frame` with the props added, and `CalibCamera` is a
`SimCamera` that renders them (and the arm offsets) during a simulated capture.

World coordinates are the simulator's: pixels, x right, y up, z toward the camera, origin at the centre of
the sample plane (image point (u, v) <-> (u - W/2, -(v - H/2))). The camera is orthographic (straight
down) unless a `PinholeView` is given, in which case the props are ray-traced through a pinhole camera
looking straight down from `distance_px` above the sample centre (the scene itself stays orthographic).

The sphere reflects a dark room (`environment`) and the light source, a disc of angular radius
`light_radius_deg` (default: the scene's penumbra, the same source that softens its shadows) and radiance
`light_radiance` scaled by what the projector emits toward the sphere. It casts no shadow on the sample
and the sample is not reflected in it (a stand lifts it clear; both are second-order for calibration).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from cbm.patterns import WHITE, Pattern
from cbm.synth.capture import SimOptics, emitted_fraction, expose_mean, radiance
from cbm.synth.scene import Scene, light_dir


@dataclass(frozen=True)
class MirrorSphere:
    """A chrome sphere. `center_px` is its position over the sample as an image point (u, v) of the
    orthographic view; `height_px` the height of its centre above the sample plane (default: resting on
    it, = radius)."""

    center_px: tuple[float, float]
    radius_px: float
    reflectance: float = 0.8
    environment: float = 0.01  # radiance of the (dark) room it reflects
    light_radiance: float = 3.0  # radiance of the light source seen in the mirror, full-scale units
    light_radius_deg: float | None = None  # None = the scene's penumbra_deg
    height_px: float | None = None

    def center_world(self, shape: tuple[int, int]) -> np.ndarray:
        h, w = shape
        z = self.radius_px if self.height_px is None else self.height_px
        return np.array([self.center_px[0] - w / 2, -(self.center_px[1] - h / 2), z], np.float64)


@dataclass(frozen=True)
class WhitePatch:
    """A flat matte (Lambertian) reference of albedo `albedo` covering pixels [u0, u1) x [v0, v1)."""

    box: tuple[int, int, int, int]
    albedo: float = 0.95


@dataclass(frozen=True)
class PinholeView:
    """A pinhole camera straight above the sample centre, at `distance_px`, focal length in pixels."""

    focal_px: float
    distance_px: float

    def intrinsics(self, shape: tuple[int, int]) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in OpenCV convention; the principal point is the sample centre."""
        h, w = shape
        return (self.focal_px, self.focal_px, w / 2 - 0.5, h / 2 - 0.5)


@dataclass(frozen=True)
class Props:
    """What `composite` adds to a frame."""

    spheres: tuple[MirrorSphere, ...] = ()
    patches: tuple[WhitePatch, ...] = ()
    psf_px: float = 0.7  # camera blur (Gaussian sigma, px) of the composited frame: optical, so it acts
    # on the sphere before pixel sampling (a sub-pixel highlight lands between pixels, not in one)
    vignetting: float = 0.0  # camera falloff: 1 - vignetting * (r / half-diagonal)^2
    view: PinholeView | None = None
    supersample: int = 8  # sub-samples per pixel side on the spheres


@dataclass(frozen=True)
class ArmOffsets:
    """How a real arm misses its commands. The turntable axis is tilted from the sample normal by the
    rotation vector (tilt_x, tilt_y, 0); angles read `az0`/`el0` off; the projector sits `distance_px`
    from the pivot at the sample centre (inf: a distant light)."""

    az0_deg: float = 0.0
    el0_deg: float = 0.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    distance_px: float = math.inf

    def _tilt(self) -> np.ndarray:
        # Rodrigues' formula (written out here, apart from calib.kinematics, so the tests check one
        # implementation against another)
        k = np.radians([self.tilt_x_deg, self.tilt_y_deg, 0.0])
        th = float(np.linalg.norm(k))
        if th == 0:
            return np.eye(3)
        k = k / th
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * (kx @ kx)

    def arm_dir(self, az_cmd: float, el_cmd: float) -> np.ndarray:
        """Unit vector from the pivot to the projector."""
        return self._tilt() @ light_dir(az_cmd + self.az0_deg, el_cmd + self.el0_deg)

    def light_position(self, az_cmd: float, el_cmd: float) -> np.ndarray | None:
        """World position of the projector (None for a distant light)."""
        if not math.isfinite(self.distance_px):
            return None
        return self.distance_px * self.arm_dir(az_cmd, el_cmd)

    def light_dir(self, az_cmd: float, el_cmd: float, at: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
        """True unit direction from world point `at` to the light."""
        p = self.light_position(az_cmd, el_cmd)
        if p is None:
            return self.arm_dir(az_cmd, el_cmd)
        d = p - np.asarray(at, np.float64)
        return d / np.linalg.norm(d)


@dataclass(frozen=True, eq=False)
class _Geometry:
    """What a sphere looks like regardless of the light: its box, sub-sample hits, surface points and
    reflected view rays (computed once per sphere, view and frame size)."""

    box: tuple[int, int, int, int]
    s: int
    hit: np.ndarray  # (hh, ww, s, s) bool
    cov: np.ndarray  # (hh, ww) float32
    points: np.ndarray  # (M, 3) world points of the hits
    refl: np.ndarray  # (M, 3) reflected view rays of the hits


_GEOMETRY: dict[tuple[object, ...], _Geometry | None] = {}


def _geometry(sph: MirrorSphere, shape: tuple[int, int], props: Props) -> _Geometry | None:
    key = (sph.center_px, sph.radius_px, sph.height_px, shape, props.view, props.supersample, props.psf_px)
    if key in _GEOMETRY:
        return _GEOMETRY[key]
    h, w = shape
    c = sph.center_world(shape)
    r = sph.radius_px
    view = props.view
    if view is None:
        cu, cv_, ri = sph.center_px[0], sph.center_px[1], r
    else:
        fx, fy, px0, py0 = view.intrinsics(shape)
        zc = view.distance_px - c[2]
        if zc <= r:
            raise ValueError("sphere is not in front of the pinhole camera")
        cu, cv_ = fx * c[0] / zc + px0, fy * -c[1] / zc + py0
        ri = 1.3 * fx * r / math.sqrt(zc * zc - r * r) + 2
    m = 2 + int(math.ceil(4 * props.psf_px))
    u0, v0 = max(0, int(math.floor(cu - ri - m))), max(0, int(math.floor(cv_ - ri - m)))
    u1, v1 = min(w, int(math.ceil(cu + ri + m)) + 1), min(h, int(math.ceil(cv_ + ri + m)) + 1)
    if u1 <= u0 or v1 <= v0:
        _GEOMETRY[key] = None
        return None
    s = props.supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    su = (uu[..., None, None] + offs[None, None, None, :])  # (hh, ww, s, s)
    sv = (vv[..., None, None] + offs[None, None, :, None])
    su, sv = np.broadcast_arrays(su, sv)
    if view is None:
        org = np.stack([su - w / 2, -(sv - h / 2), np.full(su.shape, 1e6)], -1)
        ray = np.broadcast_to(np.array([0.0, 0.0, -1.0]), org.shape)
    else:
        fx, fy, px0, py0 = view.intrinsics(shape)
        ray = np.stack([(su - px0) / fx, -(sv - py0) / fy, -np.ones(su.shape)], -1)
        ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
        org = np.broadcast_to(np.array([0.0, 0.0, view.distance_px]), ray.shape)
    oc = org - c
    b = (oc * ray).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    hit = disc > 0
    t = -b[hit] - np.sqrt(disc[hit])
    x = org[hit] + t[:, None] * ray[hit]
    n = (x - c) / r
    v = -ray[hit]
    refl = 2 * (n * v).sum(-1, keepdims=True) * n - v
    geo = _Geometry((u0, v0, u1, v1), s, hit, hit.mean(axis=(-1, -2)).astype(np.float32), x, refl)
    if len(_GEOMETRY) > 32:
        _GEOMETRY.clear()
    _GEOMETRY[key] = geo
    return geo


def _sphere_layer(sph: MirrorSphere, shape: tuple[int, int], l: np.ndarray, light_pos: np.ndarray | None,
                  emitted: float, penumbra_deg: float, props: Props
                  ) -> tuple[tuple[int, int, int, int], np.ndarray, np.ndarray] | None:
    """(box, coverage (h, w), contribution (h, w)) of one sphere, or None when it is off the frame. The
    contribution (coverage x radiance) is already blurred by the PSF at sub-pixel resolution."""
    geo = _geometry(sph, shape, props)
    if geo is None:
        return None
    rad_deg = sph.light_radius_deg if sph.light_radius_deg is not None else penumbra_deg
    rho = math.radians(max(rad_deg, 0.05))
    if light_pos is None:
        cosg = geo.refl @ (np.asarray(l, np.float64) / np.linalg.norm(l))
    else:
        ld = light_pos - geo.points
        cosg = (geo.refl * ld).sum(-1) / np.linalg.norm(ld, axis=-1)
    lit = np.full(len(cosg), sph.reflectance * sph.environment, np.float32)
    near = cosg > math.cos(1.25 * rho)  # only the few samples that see the light disc
    if near.any():
        gam = np.arccos(np.clip(cosg[near], -1, 1))
        x01 = np.clip((rho * 1.25 - gam) / (rho * 0.5), 0, 1)  # a disc with a soft edge: 1 inside 0.75 rho
        lit[near] += (sph.reflectance * emitted * sph.light_radiance * x01 * x01 * (3 - 2 * x01)).astype(np.float32)
    contrib = np.zeros(geo.hit.shape, np.float32)  # (hh, ww, s, s) -> sub-pixel image, blurred
    contrib[geo.hit] = lit
    s = geo.s
    hh, ww = int(geo.hit.shape[0]), int(geo.hit.shape[1])
    fine: np.ndarray = contrib.transpose(0, 2, 1, 3).reshape(hh * s, ww * s)
    if props.psf_px > 0:
        fine = cv2.GaussianBlur(fine, (0, 0), props.psf_px * s, borderType=cv2.BORDER_CONSTANT)
    val = fine.reshape(hh, s, ww, s).mean(axis=(1, 3))
    return geo.box, geo.cov, val.astype(np.float32)


def composite(signal: np.ndarray, scene: Scene, l: np.ndarray, emitted: np.ndarray, props: Props,
              optics: SimOptics | None = None, light_position: np.ndarray | None = None,
              sphere_dirs: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Add the props to a noise-free (H, W, 3) radiance image lit from `l` (or from the near light at
    `light_position`), the projector sending `emitted` (H, W) of full white to each pixel.

    `sphere_dirs` overrides the light direction per sphere (a distant light seen at different angles)."""
    optics = optics or SimOptics()
    out: np.ndarray = np.array(signal, np.float32, copy=True)
    extra = np.zeros_like(out)  # sphere light, blurred by the PSF before pixel sampling
    h, w = scene.shape
    l = np.asarray(l, np.float64)
    for patch in props.patches:
        u0, v0, u1, v1 = patch.box
        e = emitted[v0:v1, u0:u1]
        val = scene.exposure * patch.albedo * max(float(l[2] / np.linalg.norm(l)), 0.0) * e
        out[v0:v1, u0:u1, :] = (val + optics.ambient * patch.albedo)[..., None]
    for k, sph in enumerate(props.spheres):
        cu, cv_ = int(np.clip(round(sph.center_px[0]), 0, w - 1)), int(np.clip(round(sph.center_px[1]), 0, h - 1))
        lk = l if sphere_dirs is None else np.asarray(sphere_dirs[k], np.float64)
        layer = _sphere_layer(sph, (h, w), lk, light_position, float(emitted[cv_, cu]), scene.penumbra_deg, props)
        if layer is None:
            continue
        (u0, v0, u1, v1), cov, val = layer
        out[v0:v1, u0:u1, :] *= (1 - cov[..., None])
        extra[v0:v1, u0:u1, :] += val[..., None]
    if props.psf_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), props.psf_px, borderType=cv2.BORDER_REFLECT)
    out += extra
    if props.vignetting:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        out *= (1 - props.vignetting * r2)[..., None]
    return out


def render_frame(scene: Scene, l: np.ndarray, pattern: Pattern, optics: SimOptics, seed: int, props: Props,
                 *, light_position: np.ndarray | None = None, average: int = 1,
                 coords: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """`cbm.synth.capture.simulate_frame` with the props composited before the camera: uint16 (H, W, 3)."""
    sig, lit = radiance(scene, l, pattern, optics, coords)
    sig = composite(sig, scene, l, emitted_fraction(pattern, lit, optics), props, optics, light_position)
    return expose_mean(sig, optics, seed, l, pattern.id, average)


def sphere_frames(scene: Scene, light_dirs: np.ndarray, props: Props, *, optics: SimOptics | None = None,
                  seed: int = 0, pattern: Pattern = WHITE,
                  light_positions: Sequence[np.ndarray | None] | None = None) -> np.ndarray:
    """(N, H, W, 3) float32 frames (full scale 1) of the scene with props, one per light."""
    optics = optics or SimOptics()
    out = []
    for i, l in enumerate(np.asarray(light_dirs, np.float64).reshape(-1, 3)):
        lp = None if light_positions is None else light_positions[i]
        out.append(render_frame(scene, l, pattern, optics, seed, props, light_position=lp))
    return np.asarray(out, np.float32) / np.float32(65535.0)


def white_card(shape: tuple[int, int] | int, albedo: float = 0.9) -> Scene:
    """A flat uniform white target filling the view (for flat fields)."""
    hh, ww = (shape, shape) if isinstance(shape, int) else shape
    return Scene(name="white_card", height=np.zeros((hh, ww), np.float32),
                 albedo=np.full((hh, ww, 3), albedo, np.float32), ks=np.zeros((hh, ww), np.float32),
                 roughness=np.full((hh, ww), 0.5, np.float32))
