"""Real device drivers (GRBL arm, V4L2 camera, framebuffer projector), the GRBL emulator, and the
factories `rig.config.build_rig` uses to turn config sections into devices."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.config import ArmConfig, CameraConfig, ProjectorConfig
    from rig.devices import Arm, Camera, Projector, Rig
    from rig.errors import DeviceError


def make_arm(cfg: ArmConfig) -> Arm:
    """The arm a config section describes (``driver: grbl`` or ``sim``), not yet connected (no I/O).

    Parameters
    ----------
    cfg : ArmConfig

    Returns
    -------
    Arm
    """
    if cfg.driver == "grbl":
        from rig.drivers.grbl import GrblArm, open_transport

        return GrblArm(open_transport(cfg.port, cfg.baudrate), cfg)
    from rig.sim.devices import SimArm

    return SimArm(
        speed_deg_s=cfg.speed_deg_s,
        park_position=(cfg.park.azimuth, cfg.park.elevation),
        elevation_limits=(cfg.elevation.min_deg, cfg.elevation.max_deg),
    )


def make_projector(cfg: ProjectorConfig) -> Projector:
    """The projector a config section describes (``driver: framebuffer`` or ``sim``), not yet connected.

    Parameters
    ----------
    cfg : ProjectorConfig

    Returns
    -------
    Projector
    """
    if cfg.driver == "framebuffer":
        from rig.drivers.framebuffer import FramebufferProjector

        return FramebufferProjector(cfg)
    from rig.sim.devices import SimProjector

    return SimProjector()


def make_camera(cfg: CameraConfig, *, arm: Arm, projector: Projector) -> Camera:
    """The camera a config section describes (``driver: v4l2`` or ``sim``), not yet connected.

    Parameters
    ----------
    cfg : CameraConfig
    arm, projector : Arm, Projector
        The rig's other devices: a simulated camera renders the scene as they light it.

    Returns
    -------
    Camera
    """
    if cfg.driver == "v4l2":
        from rig.drivers.v4l2 import V4l2Camera

        return V4l2Camera(cfg)
    from cbm.synth.capture import SimOptics
    from cbm.synth.scene import make_scene
    from rig.sim.devices import SimCamera

    scene = make_scene(cfg.scene, size=cfg.size, seed=cfg.seed)
    # SimCamera renders whatever arm/projector it is given: a real arm's reported position works too
    return SimCamera(scene, arm, projector, optics=SimOptics(noise=cfg.noise), seed=cfg.seed)  # type: ignore[arg-type]


def recover_rig(rig: Rig, err: DeviceError) -> None:
    """The sequencer's recovery hook (`RetryPolicy.recover`) after a device fault.

    A camera fault (``err.device == "camera"``) reopens the camera only. Anything else recovers the arm
    (`GrblArm.recover`: reopen the link if it broke, hold, soft reset, then re-home or unlock and verify
    the position; other arms are closed and reconnected) and reconnects the camera; the projector is left
    as is (the sequencer shows the pattern again). Raises when recovery fails; the sequencer then stops
    cleanly.
    """
    from rig.drivers.grbl import GrblArm

    if err.device != "camera":
        if isinstance(rig.arm, GrblArm):
            rig.arm.recover()
        else:
            rig.arm.close()
            rig.arm.connect()
    rig.camera.close()
    rig.camera.connect()
