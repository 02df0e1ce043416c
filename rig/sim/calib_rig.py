"""The simulated calibration rig: an arm that misses its commanded angles and a camera that renders the
calibration props (mirror spheres, white patch) with the scene. The props' physics is in cbm.synth.sphere."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cbm.synth.capture import SimOptics, emitted_fraction, expose_mean, projector_coords, radiance
from cbm.synth.scene import Scene, light_dir
from cbm.synth.sphere import ArmOffsets, Props, composite
from rig.sim.devices import SimArm, SimCamera, SimProjector


class OffsetArm(SimArm):
    """A simulated arm that reports the commanded angles but lights from `offsets.light_dir(...)`."""

    def __init__(self, offsets: ArmOffsets, **kw: object) -> None:
        super().__init__(**kw)  # type: ignore[arg-type]
        self.offsets = offsets

    def true_light_dir(self, at: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
        return self.offsets.light_dir(*self.position(), at=at)


@dataclass
class _CoordCache:
    key: tuple[float, ...] | None = None
    coords: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)


class CalibCamera(SimCamera):
    """A SimCamera that renders the props, lit from the arm's *true* direction (arm offsets applied).

    The hook this subclass stands in for (see docs/decisions/calibration.md): SimCamera taking a
    `light_of(position) -> l` and a `compositor(signal, l, emitted) -> signal` applied before `expose`."""

    def __init__(self, scene: Scene, arm: SimArm, projector: SimProjector, *, props: Props,
                 optics: SimOptics | None = None, seed: int = 0) -> None:
        super().__init__(scene, arm, projector, optics=optics, seed=seed)
        self.props = props
        self._cc = _CoordCache()

    def _truth(self) -> tuple[np.ndarray, np.ndarray | None, list[np.ndarray]]:
        pos = self.arm.position()
        if isinstance(self.arm, OffsetArm):
            off = self.arm.offsets
            l = off.light_dir(*pos)
            lp = off.light_position(*pos)
            sd = [off.light_dir(*pos, at=s.center_world(self.scene.shape)) for s in self.props.spheres]
            return l, lp, sd
        l = light_dir(*pos)
        return l, None, [l for _ in self.props.spheres]

    def capture(self, average: int = 1) -> np.ndarray:
        from rig.errors import DeviceError

        pattern = self.projector.current()
        if pattern is None:
            raise DeviceError("sim camera: projector shows nothing (call show() first)", device="camera")
        l, _, sd = self._truth()
        key = tuple(np.round(l, 12).tolist())
        if self._cc.key != key:
            self._cc = _CoordCache(key, projector_coords(self.scene, l, self.optics))
        self.captures += 1
        sig, lit = radiance(self.scene, l, pattern, self.optics, self._cc.coords)
        # near light: each sphere sees the light from its own position; the sample uses the centre's
        sig = composite(sig, self.scene, l, emitted_fraction(pattern, lit, self.optics), self.props,
                        self.optics, None, sd)
        return expose_mean(sig, self.optics, self.seed, l, pattern.id, average)


def calib_rig(scene: Scene, props: Props, *, offsets: ArmOffsets | None = None, optics: SimOptics | None = None,
              seed: int = 0, sleep: Callable[[float], None] = time.sleep):
    """A simulated rig with calibration props in view and (optionally) an arm that misses its commands."""
    from rig.devices import Rig

    arm = OffsetArm(offsets or ArmOffsets(), sleep=sleep)
    proj = SimProjector()
    cam = CalibCamera(scene, arm, proj, props=props, optics=optics, seed=seed)
    return Rig(arm, proj, cam, description=f"simulated calibration rig (scene {scene.name}, seed {seed})")
