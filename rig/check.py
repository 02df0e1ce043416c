"""`rig check`: connect to each configured device on its own, read back identity and settings, and say
what differs from the config. One device failing does not stop the others being checked."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from rig.config import GrblArmConfig, RigConfig, V4l2CameraConfig
from rig.devices import Arm, Camera, Projector, SettingsReadback
from rig.errors import RigError

Status = Literal["ok", "differs", "FAIL"]


@dataclass(frozen=True)
class CheckRow:
    device: str  # "arm" | "camera" | "projector"
    driver: str
    status: Status
    identity: str = ""
    differences: list[str] = field(default_factory=list)


def _grbl_differences(arm: Arm, cfg: GrblArmConfig) -> list[str]:
    from rig.drivers.grbl import AXIS_INDEX, GrblArm

    if not isinstance(arm, GrblArm):
        return []
    s = arm.controller_settings()
    out = []
    for name, axis in (("azimuth", cfg.azimuth), ("elevation", cfg.elevation)):
        i = AXIS_INDEX[axis.axis]
        rate = s.get(110 + i)
        if rate is not None and cfg.feed_rate > rate:
            out.append(f"feed_rate {cfg.feed_rate:g} exceeds ${110 + i}={rate:g} ({axis.axis} max rate)")
        travel = s.get(130 + i)
        span = abs(axis.units_per_degree) * (axis.max_deg - axis.min_deg)
        if s.get(20) and travel is not None and span > travel:
            out.append(f"{name} limits span {span:g} units, more than ${130 + i}={travel:g} ({axis.axis} travel)")
    if cfg.home_on_connect and s.get(22) == 0:
        out.append("home_on_connect set but homing is disabled on the controller ($22=0)")
    return out


def _check_one(kind: str, driver: str, make: Callable[[], Arm | Camera | Projector],
               differences: Callable[[Arm | Camera | Projector], list[str]], strict: bool) -> CheckRow:
    dev = None
    try:
        dev = make()
        dev.connect()
        info = dev.info()
        diffs = differences(dev)
    except (RigError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return CheckRow(kind, driver, "FAIL", differences=[msg])
    finally:
        if dev is not None:
            try:
                dev.close()
            except (RigError, OSError):
                pass  # the row already says how the device behaved; closing is best effort here
    status: Status = "ok" if not diffs else ("FAIL" if strict else "differs")
    return CheckRow(kind, driver, status, info.identity, diffs)


def check_rig(config: RigConfig) -> list[CheckRow]:
    """One row per device: arm, projector, camera."""
    from rig.drivers import make_arm, make_camera, make_projector

    rows = []
    arm_cfg = config.arm
    rows.append(_check_one("arm", arm_cfg.driver, lambda: make_arm(arm_cfg),
                           lambda d: _grbl_differences(d, arm_cfg) if isinstance(arm_cfg, GrblArmConfig)  # type: ignore[arg-type]
                           else [], strict=False))
    rows.append(_check_one("projector", config.projector.driver, lambda: make_projector(config.projector),
                           lambda d: [], strict=False))
    cam_cfg = config.camera
    strict = isinstance(cam_cfg, V4l2CameraConfig) and cam_cfg.on_mismatch == "fail"
    if isinstance(cam_cfg, V4l2CameraConfig):
        cam_cfg = cam_cfg.model_copy(update={"on_mismatch": "warn"})  # report every difference, not the first
    from rig.sim.devices import SimArm, SimProjector

    rows.append(_check_one("camera", config.camera.driver,
                           lambda: make_camera(cam_cfg, arm=SimArm(), projector=SimProjector()),
                           lambda d: list(d.mismatches) if isinstance(d, SettingsReadback) else [],
                           strict=strict))
    return rows


def format_table(rows: list[CheckRow]) -> str:
    head = ("device", "driver", "status", "identity / differences")
    body = []
    for r in rows:
        detail = "; ".join([r.identity, *r.differences] if r.identity else r.differences) or "-"
        body.append((r.device, r.driver, r.status, detail))
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(3)]
    lines = []
    for row in [head, *body]:
        lines.append("  ".join(c.ljust(w) for c, w in zip(row[:3], widths, strict=True)) + "  " + row[3])
    return "\n".join(lines)
