"""`rig.yaml`: which driver runs each device and how it is set up, plus `build_rig(config) -> Rig`.

One section per device, each choosing its driver, so real and simulated devices mix freely::

    arm:       {driver: grbl, port: /dev/ttyUSB0}
    camera:    {driver: v4l2, device: /dev/video0}
    projector: {driver: framebuffer, device: /dev/fb0}

Everything else has a documented default (see `rig.example.yaml`). Angles are degrees; the arm maps
azimuth and elevation onto controller axes as `controller = offset + units_per_degree * angle`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cbm.scenes import SceneName
from rig.devices import Rig
from rig.yamlconf import load_yaml_model

if TYPE_CHECKING:
    from rig.sequencer import RetryPolicy


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------------------------- arm
class AxisConfig(_Model):
    """How one angle maps onto a controller axis, and its soft limits (in degrees)."""

    axis: Literal["X", "Y", "Z", "A", "B", "C"]
    units_per_degree: float = Field(default=1.0, description="controller units (GRBL 'mm') per degree")
    offset: float = Field(default=0.0, description="controller position at angle 0")
    min_deg: float
    max_deg: float

    @field_validator("units_per_degree")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if v == 0 or not math.isfinite(v):
            raise ValueError("units_per_degree must be finite and non-zero")
        return v

    @model_validator(mode="after")
    def _limits(self) -> AxisConfig:
        if not self.min_deg < self.max_deg:
            raise ValueError(f"min_deg {self.min_deg} must be below max_deg {self.max_deg}")
        return self

    def to_controller(self, deg: float) -> float:
        return self.offset + self.units_per_degree * deg

    def to_degrees(self, units: float) -> float:
        return (units - self.offset) / self.units_per_degree


class ArmTimeouts(_Model):
    banner_s: float = Field(default=2.5, gt=0, description="wait for the banner after opening (Arduino boot)")
    reply_s: float = Field(default=2.0, gt=0, description="wait for ok/error after one line")
    move_s: float = Field(default=120.0, gt=0, description="wait for one move to complete")
    home_s: float = Field(default=120.0, gt=0, description="wait for the homing cycle")


class RecoveryConfig(_Model):
    """What the sequencer does when the arm fails mid-step (serial timeout, lost reply, alarm, disconnect)."""

    retries: int = Field(
        default=2, ge=0, description="reconnect-and-retry attempts per step before a clean stop"
    )
    rehome: bool = Field(
        default=False, description="home after reconnecting (else unlock and verify the position)"
    )


class ParkConfig(_Model):
    azimuth: float = 0.0
    elevation: float = 90.0


class _ArmBase(_Model):
    azimuth: AxisConfig = AxisConfig(axis="X", min_deg=-360.0, max_deg=360.0)
    elevation: AxisConfig = AxisConfig(axis="Y", min_deg=0.0, max_deg=90.0)
    park: ParkConfig = ParkConfig()
    settle_s: float = Field(
        default=0.5, ge=0, description="mechanical settle before imaging (applied by the sequencer)"
    )
    recovery: RecoveryConfig = RecoveryConfig()

    @model_validator(mode="after")
    def _axes(self) -> _ArmBase:
        if self.azimuth.axis == self.elevation.axis:
            raise ValueError(f"azimuth and elevation both on axis {self.azimuth.axis}")
        for name, axis, v in (
            ("azimuth", self.azimuth, self.park.azimuth),
            ("elevation", self.elevation, self.park.elevation),
        ):
            if not axis.min_deg <= v <= axis.max_deg:
                raise ValueError(f"park {name} {v} outside [{axis.min_deg}, {axis.max_deg}]")
        return self


class GrblArmConfig(_ArmBase):
    driver: Literal["grbl"]
    port: str = Field(description="any pyserial URL: /dev/ttyUSB0, loop://, spy://..., grblemu://...")
    baudrate: int = Field(default=115200, gt=0)
    feed_rate: float = Field(default=3000.0, gt=0, description="controller units per minute (G1 F)")
    home_on_connect: bool = False
    unlock_on_connect: bool = Field(default=True, description="send $X when the controller starts in Alarm")
    completion: Literal["sync", "poll", "both"] = Field(
        default="both", description="G4 P0.01 sync, '?' polling until Idle at the target, or both"
    )
    tolerance: float = Field(
        default=0.01, gt=0, description="controller units between target and reported position"
    )
    idle_reports: int = Field(
        default=2, ge=1, description="consecutive Idle reports at the target when polling"
    )
    poll_interval_s: float = Field(default=0.02, gt=0)
    timeouts: ArmTimeouts = ArmTimeouts()


class SimArmConfig(_ArmBase):
    driver: Literal["sim"]
    speed_deg_s: float | None = Field(default=None, gt=0, description="None = instantaneous moves")


ArmConfig = Annotated[GrblArmConfig | SimArmConfig, Field(discriminator="driver")]


# ------------------------------------------------------------------------------------------ camera
class _CameraBase(_Model):
    discard: int = Field(default=2, ge=0, description="frames to discard after each pattern change")
    average: int = Field(default=1, ge=1, description="frames averaged per capture")


class V4l2CameraConfig(_CameraBase):
    driver: Literal["v4l2"]
    device: str | int = Field(default="/dev/video0", description="device path or index")
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)
    fourcc: str = Field(default="YUYV", description="pixel format: YUYV, MJPG (lossy), GREY, Y16, Y10, ...")
    fps: float | None = Field(default=None, gt=0)
    exposure_us: float | None = Field(default=None, gt=0, description="manual exposure; None leaves it as is")
    exposure_unit_us: float = Field(
        default=100.0, gt=0, description="driver units of CAP_PROP_EXPOSURE (UVC: 100 us)"
    )
    gain: float | None = None
    white_balance_k: float | None = Field(
        default=None, gt=0, description="fixed white balance (auto is always off)"
    )
    focus: float | None = Field(default=None, description="fixed focus (autofocus is always off)")
    buffer_size: int = Field(default=1, ge=1)
    on_mismatch: Literal["fail", "warn"] = Field(
        default="fail", description="when the driver clamps or ignores a setting"
    )
    read_retries: int = Field(default=3, ge=0, description="failed reads retried per frame before raising")
    tolerance: float = Field(default=0.01, ge=0, description="relative tolerance when reading settings back")

    @field_validator("fourcc")
    @classmethod
    def _fourcc(cls, v: str) -> str:
        if len(v) != 4 and v.upper() not in ("Y16", "Y10"):
            raise ValueError(f"fourcc must have 4 characters, got {v!r}")
        return v.upper() if v.upper() in ("Y16", "Y10") else v

    @model_validator(mode="after")
    def _size(self) -> V4l2CameraConfig:
        if (self.width is None) != (self.height is None):
            raise ValueError("set both width and height, or neither")
        return self


class SimCameraConfig(_CameraBase):
    driver: Literal["sim"]
    scene: SceneName = "stone"
    size: tuple[int, int] = Field(default=(48, 64), description="(height, width) in pixels")
    seed: int = 0
    noise: bool = True


CameraConfig = Annotated[V4l2CameraConfig | SimCameraConfig, Field(discriminator="driver")]


# --------------------------------------------------------------------------------------- projector
class Geometry(_Model):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    bits_per_pixel: Literal[8, 16, 24, 32] = 32
    stride: int | None = Field(default=None, gt=0, description="bytes per row (default width*bpp/8)")


class _ProjectorBase(_Model):
    settle_frames: int | None = Field(
        default=None, ge=0, description="camera frames of projector latency; None = measure at connect"
    )


class FramebufferProjectorConfig(_ProjectorBase):
    driver: Literal["framebuffer"]
    device: str = "/dev/fb0"
    sysfs: str | None = Field(default=None, description="sysfs folder (default /sys/class/graphics/fbN)")
    geometry: Geometry | None = Field(default=None, description="override what sysfs reports")
    pixel_format: Literal["auto", "rgb", "bgr"] = Field(
        default="auto", description="byte order of 24/32-bit pixels; auto = BGR(X), the usual fbdev layout"
    )


class SimProjectorConfig(_ProjectorBase):
    driver: Literal["sim"]


ProjectorConfig = Annotated[FramebufferProjectorConfig | SimProjectorConfig, Field(discriminator="driver")]


class RigConfig(_Model):
    """The whole `rig.yaml`."""

    name: str = "rig"
    arm: ArmConfig
    camera: CameraConfig
    projector: ProjectorConfig


def load_rig_config(path: str | Path) -> RigConfig:
    """Read and validate a rig.yaml; `ConfigError("file:line: field: ...")` when invalid."""
    return load_yaml_model(path, RigConfig)


def build_rig(config: RigConfig, *, description: str = "") -> Rig:
    """The devices a config describes, not yet connected (no I/O happens here).

    Real drivers are imported lazily so a simulated rig needs neither pyserial nor OpenCV at import.
    """
    from rig.drivers import make_arm, make_camera, make_projector

    arm = make_arm(config.arm)
    projector = make_projector(config.projector)
    camera = make_camera(config.camera, arm=arm, projector=projector)
    return Rig(
        arm=arm,
        projector=projector,
        camera=camera,
        description=description
        or f"{config.name}: arm={config.arm.driver} "
        f"camera={config.camera.driver} projector={config.projector.driver}",
    )


def retry_policy(config: RigConfig) -> RetryPolicy:
    """The sequencer's fault policy for this rig: `arm.recovery.retries` attempts, each after
    `rig.drivers.recover_rig` (GRBL: hold, soft reset, re-home or verify; camera: reopen)."""
    from rig.drivers import recover_rig
    from rig.sequencer import RetryPolicy

    return RetryPolicy(max_retries=config.arm.recovery.retries, recover=recover_rig)


def discard_frames(rig: Rig, config: RigConfig) -> int:
    """Frames to discard after each pattern change on a connected rig: `camera.discard`, raised to
    `projector.settle_frames`, or to the latency measured now (`measure_latency`) when settle_frames is
    unset and both the projector and the camera are real."""
    n = config.camera.discard
    settle = config.projector.settle_frames
    if settle is not None:
        return max(n, settle)
    if config.projector.driver == "sim" or config.camera.driver == "sim":
        return n
    from rig.drivers.framebuffer import measure_latency

    return max(n, measure_latency(rig.projector, rig.camera))
