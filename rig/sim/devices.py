"""Simulated devices. They satisfy the Protocols of rig.devices, so the sequencer drives them exactly as it
drives real hardware. The camera renders what the rig currently shows: the scene lit from the arm's current
direction through the projector's current pattern."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from cbm.patterns import Pattern
from cbm.synth.capture import SimOptics, projector_coords, simulate_frame
from cbm.synth.scene import Scene, light_dir
from rig.devices import DeviceInfo
from rig.errors import DeviceError, LimitError


class SimArm:
    """An arm that moves instantly, or at `speed_deg_s` when given, waiting on an injectable sleep."""

    def __init__(self, *, speed_deg_s: float | None = None, sleep: Callable[[float], None] = time.sleep,
                 park_position: tuple[float, float] = (0.0, 90.0),
                 elevation_limits: tuple[float, float] = (0.0, 90.0)) -> None:
        self.speed_deg_s = speed_deg_s
        self._sleep = sleep
        self._pos = park_position
        self._park = park_position
        self._limits = elevation_limits
        self.moves: list[tuple[float, float]] = []
        self._connected = False

    def connect(self) -> None:
        self._connected = True

    def move_to(self, azimuth_deg: float, elevation_deg: float) -> None:
        lo, hi = self._limits
        if not (lo <= elevation_deg <= hi) or not np.isfinite(azimuth_deg):
            raise LimitError(f"sim arm: elevation {elevation_deg} outside [{lo}, {hi}]",
                             command=f"move {azimuth_deg} {elevation_deg}", device="arm")
        if self.speed_deg_s:
            daz = abs((azimuth_deg - self._pos[0] + 180) % 360 - 180)
            dist = max(daz, abs(elevation_deg - self._pos[1]))
            self._sleep(dist / self.speed_deg_s)
        self._pos = (float(azimuth_deg), float(elevation_deg))
        self.moves.append(self._pos)

    def position(self) -> tuple[float, float]:
        return self._pos

    def park(self) -> None:
        self.move_to(*self._park)

    def info(self) -> DeviceInfo:
        return DeviceInfo("arm", "sim", "simulated arm", {"speed_deg_s": self.speed_deg_s})

    def close(self) -> None:
        self._connected = False


class SimProjector:
    """Holds the current pattern; the simulated camera reads it."""

    def __init__(self) -> None:
        self._pattern: Pattern | None = None
        self.shown: list[str] = []

    def connect(self) -> None:
        pass

    def show(self, pattern: Pattern) -> None:
        self._pattern = pattern
        self.shown.append(pattern.id)

    def dark(self) -> None:
        from cbm.patterns import BLACK

        self.show(BLACK)

    def current(self) -> Pattern | None:
        return self._pattern

    def info(self) -> DeviceInfo:
        return DeviceInfo("projector", "sim", "simulated projector", {})

    def close(self) -> None:
        self._pattern = None


class SimCamera:
    """Renders the scene as lit by `arm` through `projector` (deterministic per seed, position, pattern)."""

    def __init__(self, scene: Scene, arm: SimArm, projector: SimProjector, *, optics: SimOptics | None = None,
                 seed: int = 0) -> None:
        self.scene = scene
        self.arm = arm
        self.projector = projector
        self.optics = optics or SimOptics()
        self.seed = seed
        self._coords_key: tuple[float, float] | None = None
        self._coords: tuple[np.ndarray, np.ndarray] | None = None
        self.captures = 0
        self.exposure_scale = 1.0

    def connect(self) -> None:
        pass

    def flush(self, n: int) -> None:
        pass  # the simulator has no frame queue: nothing is stale

    @property
    def bit_depth(self) -> int:
        return 16

    def set_exposure_scale(self, scale: float) -> None:
        """Exposure relative to the configured one (for exposure brackets)."""
        if not (np.isfinite(scale) and scale > 0):
            raise DeviceError(f"sim camera: exposure scale must be positive, got {scale}", device="camera")
        self.exposure_scale = float(scale)

    def capture(self, average: int = 1) -> np.ndarray:
        pattern = self.projector.current()
        if pattern is None:
            raise DeviceError("sim camera: projector shows nothing (call show() first)", device="camera")
        pos = self.arm.position()
        l = light_dir(*pos)
        if self._coords_key != pos:
            self._coords = projector_coords(self.scene, l, self.optics)
            self._coords_key = pos
        self.captures += 1
        optics, key = self.optics, pattern
        if self.exposure_scale != 1.0:  # its own noise: a bracket's frames are separate exposures
            from dataclasses import replace

            optics = replace(optics, gain=optics.gain * self.exposure_scale)
            key = replace(pattern, id=f"{pattern.id}_x{self.exposure_scale:g}")
        return simulate_frame(self.scene, l, key, optics, self.seed, average, self._coords)

    def info(self) -> DeviceInfo:
        h, w = self.scene.shape
        opt = {k: v for k, v in asdict(self.optics).items()}
        return DeviceInfo("camera", "sim", f"simulated camera {w}x{h} scene={self.scene.name}",
                          {"seed": self.seed, **opt})

    def close(self) -> None:
        pass


def sim_rig(scene: Scene, *, optics: SimOptics | None = None, seed: int = 0,
            arm_speed_deg_s: float | None = None, sleep: Callable[[float], None] = time.sleep):
    """The all-simulated rig."""
    from rig.devices import Rig

    arm = SimArm(speed_deg_s=arm_speed_deg_s, sleep=sleep)
    proj = SimProjector()
    cam = SimCamera(scene, arm, proj, optics=optics, seed=seed)
    return Rig(arm, proj, cam, description=f"simulated rig (scene {scene.name}, seed {seed})")
