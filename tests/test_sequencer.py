"""The sequencer does what the plan says, step for step; device capabilities are checked before anything moves;
faults name their device; closing a rig closes every device; `settle_frames: null` is measured at connect."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbm.io.session import SessionWriter
from cbm.lights import hemisphere
from cbm.patterns import Pattern, PatternConfig
from cbm.plan import Plan
from cbm.synth.scene import make_scene
from rig.capture import no_sleep
from rig.cli import main as rig_main
from rig.config import ArmTimeouts, AxisConfig, FramebufferProjectorConfig, GrblArmConfig, RigConfig, V4l2CameraConfig
from rig.devices import DeviceInfo, Rig, check_capabilities
from rig.drivers import recover_rig
from rig.drivers.framebuffer import FramebufferProjector
from rig.drivers.grbl import GrblArm, open_transport
from rig.drivers.grbl_emulator import GrblEmulator
from rig.drivers.pty_link import PtyLink
from rig.drivers.testing import FakeVideoCapture
from rig.drivers.v4l2 import V4l2Camera
from rig.errors import CapabilityError, DeviceError
from rig.positions import parse_positions, positions_yaml
from rig.sequencer import RetryPolicy, Sequencer
from rig.sim.devices import SimArm, SimCamera, SimProjector

SCENE = make_scene("stone", (8, 8), seed=1)
POSITIONS = tuple(parse_positions(positions_yaml(hemisphere(6), settle_s=0.25)))


def plan(**kw: Any) -> Plan:
    return Plan(POSITIONS, PatternConfig(square=2, step=1), **kw)


class Log:
    """One list that every recording device appends to, in call order."""

    def __init__(self) -> None:
        self.calls: list[str] = []


class RecArm(SimArm):
    def __init__(self, log: Log) -> None:
        super().__init__()
        self.log = log

    def move_to(self, azimuth_deg: float, elevation_deg: float) -> None:
        self.log.calls.append("move")
        super().move_to(azimuth_deg, elevation_deg)


class RecProjector(SimProjector):
    def __init__(self, log: Log) -> None:
        super().__init__()
        self.log = log

    def show(self, pattern: Pattern) -> None:
        self.log.calls.append("show")
        super().show(pattern)


class RecCamera(SimCamera):
    """The simulated camera, recording its calls; `fail_at` holds capture numbers (1-based) that fail with a
    DeviceError that names no device and whose text starts like an arm error."""

    def __init__(self, log: Log, arm: SimArm, projector: SimProjector, fail_at: set[int] = frozenset()) -> None:
        super().__init__(SCENE, arm, projector, seed=1)
        self.log = log
        self.fail_at = set(fail_at)
        self.calls_made = 0

    def flush(self, n: int) -> None:
        self.log.calls.append("flush")

    def set_exposure_scale(self, scale: float) -> None:
        self.log.calls.append(f"exposure {scale:g}")
        super().set_exposure_scale(scale)

    def capture(self, average: int = 1) -> np.ndarray:
        self.calls_made += 1
        if self.calls_made in self.fail_at:
            raise DeviceError("arm-like text: the camera stalled")  # no device: the sequencer attributes it
        self.log.calls.append("capture")
        return super().capture(average)


def recording_rig(fail_at: set[int] = frozenset()) -> tuple[Rig, Log]:
    log = Log()
    arm, proj = RecArm(log), RecProjector(log)
    return Rig(arm, proj, RecCamera(log, arm, proj, fail_at)), log


def expected_calls(p: Plan, start: int = 0) -> list[str]:
    """What the devices must see for the plan's steps (settle is a sleep, exposure part of capture)."""
    out: list[str] = []
    for step, _ in p.steps(start):
        if step.kind == "settle":
            out.append("sleep")
            continue
        if step.kind == "capture" and "exposure" in step.args:
            out.append(f"exposure {step.args['exposure']:g}")
        out.append(step.kind)
    return out


def run(rig: Rig, p: Plan, root: Path, log: Log, retry: RetryPolicy | None = None) -> Sequencer:
    writer = SessionWriter.create(root, p, {"simulation": None})
    rig.connect()
    seq = Sequencer(rig, writer, sleep=lambda s: log.calls.append("sleep"), progress=False, retry=retry)
    seq.run()
    return seq


@pytest.mark.parametrize("kw", [{}, {"flush": 2, "exposures": (1.0, 0.25)}, {"flush": 1, "ambient": False}])
def test_the_devices_see_exactly_the_plans_steps(tmp_path: Path, kw: dict[str, Any]) -> None:
    p = plan(**kw)
    rig, log = recording_rig()
    run(rig, p, tmp_path / "S", log)
    # after the plan: dark (a black show) and park (a move), the sequencer's safe stop, not plan steps
    assert log.calls[:-2] == expected_calls(p) and log.calls[-2:] == ["show", "move"]
    assert log.calls.count("capture") == len(p.frames())
    if len(p.exposures) > 1:  # a bracket shares one pattern change
        assert log.calls[:-2].count("show") == len(p.frames()) // 2


def test_a_fault_retries_its_group_and_shows_the_pattern_again(tmp_path: Path) -> None:
    p = plan(flush=1, exposures=(1.0, 4.0), ambient=False)
    frames = p.frames()
    bad = 4  # 1-based capture number: the second exposure of the second pattern at the first position
    assert frames[bad - 1].exposure == 4.0
    rig, log = recording_rig(fail_at={bad})
    seen: list[DeviceError] = []

    def recover(r: Rig, err: DeviceError) -> None:
        seen.append(err)
        log.calls.append("recover")

    run(rig, p, tmp_path / "S", log, RetryPolicy(max_retries=1, recover=recover))
    assert [e.device for e in seen] == ["camera"]  # from the failing step, not from the message text
    calls = log.calls
    i = calls.index("recover")
    # back to the frame's position, then the group's retry steps: show, flush, exposure, capture
    assert calls[i + 1: i + 6] == ["move", "show", "flush", "exposure 4", "capture"]
    assert calls[:i] == expected_calls(p)[: len(calls[:i])]
    assert len(list((tmp_path / "S" / "frames").rglob("*.tif"))) == len(frames)


def test_a_resume_mid_bracket_shows_the_pattern_first() -> None:
    p = plan(flush=2, exposures=(1.0, 0.5), ambient=False)
    start = 3  # the second exposure of the second pattern
    kinds = [s.kind for s, _ in p.steps(start)][:5]
    assert kinds == ["move", "settle", "show", "flush", "capture"]
    assert [s.kind for s, _ in p.steps(0)][5:7] == ["capture", "show"]  # no show inside a bracket otherwise
    groups = list(p.groups(start))
    assert all(g.retry_steps[0].kind == "show" for g in groups if g.frame is not None)


class NoExposureCamera:
    """A camera without exposure control (no set_exposure_scale)."""

    bit_depth = 16

    def __init__(self, inner: SimCamera) -> None:
        self.inner = inner

    def connect(self) -> None: ...
    def flush(self, n: int) -> None: ...

    def capture(self, average: int = 1) -> np.ndarray:
        return self.inner.capture(average)

    def info(self) -> DeviceInfo:
        return self.inner.info()

    def close(self) -> None: ...


def test_brackets_on_a_camera_without_exposure_control_fail_before_the_arm_moves(tmp_path: Path) -> None:
    arm, proj = SimArm(), SimProjector()
    rig = Rig(arm, proj, NoExposureCamera(SimCamera(SCENE, arm, proj)))  # type: ignore[arg-type]
    bracketed = plan(exposures=(1.0, 0.25))
    assert bracketed.requires() == {"exposure_control"} and plan().requires() == frozenset()
    check_capabilities(rig, plan().requires())  # no bracket: nothing needed
    with pytest.raises(CapabilityError, match=r"the camera \(NoExposureCamera\) has no exposure control"):
        check_capabilities(rig, bracketed.requires())
    writer = SessionWriter.create(tmp_path / "S", bracketed, {"simulation": None})
    rig.connect()
    start = arm.position()
    try:
        with pytest.raises(CapabilityError):
            Sequencer(rig, writer, sleep=no_sleep, progress=False)
    finally:
        writer.close()
    assert arm.position() == start and writer.done == 0
    with pytest.raises(ValueError, match="unknown capability 'teleport'"):
        check_capabilities(rig, ["teleport"])


def test_a_v4l2_camera_changes_its_exposure_only_with_a_manual_exposure() -> None:
    def v4l2_rig(**camera: Any) -> Rig:
        arm, proj = SimArm(), SimProjector()
        cfg = V4l2CameraConfig.model_validate({"driver": "v4l2", **camera})
        return Rig(arm, proj, V4l2Camera(cfg, open_capture=lambda d: pytest.fail("no I/O in a check")))

    needs = plan(exposures=(1.0, 4.0)).requires()
    with pytest.raises(CapabilityError, match=r"no exposure control as configured \(set camera.exposure_us"):
        check_capabilities(v4l2_rig(), needs)
    check_capabilities(v4l2_rig(exposure_us=10000), needs)


# ---------------------------------------------------------------------------------------- GRBL on a pty
RATE = 600000.0


@contextmanager
def grbl_arm() -> Iterator[tuple[GrblArm, GrblEmulator]]:
    emu = GrblEmulator(max_rate=RATE)
    with PtyLink(emu) as link:
        cfg = GrblArmConfig(driver="grbl", port=link.path, feed_rate=RATE,
                            elevation=AxisConfig(axis="Y", units_per_degree=-1.0, offset=90.0, min_deg=0, max_deg=90),
                            timeouts=ArmTimeouts(banner_s=0.15, reply_s=0.3, move_s=0.4, home_s=1.0))
        yield GrblArm(open_transport(link.path), cfg), emu


class BrokenProjector(SimProjector):
    def close(self) -> None:
        super().close()
        raise DeviceError("projector: write to /dev/fb0 failed: No such device", device="projector")


class ClosingCamera(SimCamera):
    closed = 0

    def close(self) -> None:
        self.closed += 1
        raise DeviceError("camera: release failed", device="camera")


def test_close_closes_every_device_even_when_one_raises() -> None:
    with grbl_arm() as (arm, _):
        proj = BrokenProjector()
        cam = ClosingCamera(SCENE, arm, proj)  # type: ignore[arg-type]
        rig = Rig(arm, proj, cam)
        rig.connect()
        assert arm.transport.is_open
        with pytest.raises(DeviceError, match="projector: write to /dev/fb0 failed") as exc:
            rig.close()
        # the projector closes first and its error is raised; the camera's is kept as a note
        assert exc.value.__notes__ == ["also while closing the rig: camera: release failed"]
        assert not arm.transport.is_open  # the arm's port was closed in between
        assert cam.closed == 1


def test_recovery_reads_the_device_field_not_the_message() -> None:
    with grbl_arm() as (arm, emu):
        proj = SimProjector()
        log = Log()
        cam = RecCamera(log, arm, proj)  # type: ignore[arg-type]
        rig = Rig(arm, proj, cam)
        rig.connect()
        try:
            arm.move_to(30.0, 60.0)
            lines = len(emu.log)
            recoveries: list[int] = []
            real_recover = arm.recover
            arm.recover = lambda: (recoveries.append(1), real_recover())[1]  # type: ignore[method-assign]
            recover_rig(rig, DeviceError("arm: the text says arm", device="camera"))
            assert recoveries == [] and len(emu.log) == lines  # a camera fault leaves the arm alone
            recover_rig(rig, DeviceError("camera: the text says camera", device="arm"))
            assert recoveries == [1]  # an arm fault recovers the arm (real-time bytes only: an idle arm)
            assert arm.position() == pytest.approx((30.0, 60.0), abs=1e-3)
        finally:
            rig.close()


# --------------------------------------------------------------------- projector latency, measured at connect
W, H, STRIDE = 8, 4, 32


def fake_fb(tmp_path: Path) -> tuple[Path, Path]:
    sysfs = tmp_path / "sys" / "fb1"
    sysfs.mkdir(parents=True)
    (sysfs / "virtual_size").write_text(f"{W},{H}\n")
    (sysfs / "bits_per_pixel").write_text("32\n")
    (sysfs / "stride").write_text(f"{STRIDE}\n")
    dev = tmp_path / "fb1"
    dev.write_bytes(b"\x00" * (STRIDE * H))
    return dev, sysfs


def camera_on(dev: Path, lag: int) -> FakeVideoCapture:
    """A camera that sees the framebuffer file (BGRX bytes) `lag` frames late."""

    def source() -> np.ndarray:
        px = np.frombuffer(dev.read_bytes(), np.uint8).reshape(H, STRIDE)[:, : W * 4].reshape(H, W, 4)
        return px[..., :3].copy()

    return FakeVideoCapture(source, lag=lag)


@pytest.mark.parametrize("lag", [0, 3])
def test_discard_frames_measures_the_latency_when_settle_frames_is_null(tmp_path: Path, lag: int) -> None:
    from rig.config import discard_frames

    dev, sysfs = fake_fb(tmp_path)
    cfg = RigConfig.model_validate({"arm": {"driver": "sim"},
                                    "camera": {"driver": "v4l2", "device": "/dev/video42", "discard": 1},
                                    "projector": {"driver": "framebuffer", "device": str(dev),
                                                  "sysfs": str(sysfs)}})
    assert isinstance(cfg.camera, V4l2CameraConfig) and isinstance(cfg.projector, FramebufferProjectorConfig)
    fake = camera_on(dev, lag)
    rig = Rig(SimArm(), FramebufferProjector(cfg.projector), V4l2Camera(cfg.camera, open_capture=lambda d: fake))
    rig.connect()
    try:
        assert discard_frames(rig, cfg) == max(1, lag)
    finally:
        rig.close()


@pytest.mark.parametrize(("settle_frames", "fresh"), [(None, True), (0, False)])
def test_rig_capture_measures_projector_latency_at_connect(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           settle_frames: int | None, fresh: bool) -> None:
    """`rig capture --rig` with `settle_frames: null` measures the latency (3 frames, more than `discard`) on
    the framebuffer projector and V4L2 camera, and discards that many frames: every frame shows its own
    pattern. With `settle_frames: 0` the two frames of `discard` are too few: frames are stale."""
    import rig.drivers.v4l2 as v4l2

    lag = 3
    dev, sysfs = fake_fb(tmp_path)
    monkeypatch.setattr(v4l2, "_open_cv2", lambda device: camera_on(dev, lag))
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text(json.dumps({
        "arm": {"driver": "sim", "settle_s": 0},
        "camera": {"driver": "v4l2", "device": "/dev/video42", "discard": 2},
        "projector": {"driver": "framebuffer", "device": str(dev), "sysfs": str(sysfs),
                      "settle_frames": settle_frames}}))
    pos = tmp_path / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(6), settle_s=0.0))
    out = tmp_path / "S"
    assert rig_main(["capture", "--positions", str(pos), "--rig", str(rig_yaml), "--out", str(out), "--square",
                     "2", "--step", "1", "--no-ambient", "--no-progress"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["plan"]["flush"] == (lag if fresh else 2)
    from cbm.io.images import read_image

    p = plan(ambient=False)
    stale = 0
    for f in p.frames():
        got = read_image(out / f.file)
        want = f.pattern.image(W, H)
        stale += not np.array_equal(got[..., 0], want)
    assert (stale == 0) == fresh


class InterruptingCamera(SimCamera):
    """Ctrl-C during capture number `at` (1-based)."""

    def __init__(self, scene: Any, arm: SimArm, projector: SimProjector, at: int) -> None:
        super().__init__(scene, arm, projector, seed=1)
        self.at, self.calls_made = at, 0

    def capture(self, average: int = 1) -> np.ndarray:
        self.calls_made += 1
        if self.calls_made == self.at:
            raise KeyboardInterrupt
        return super().capture(average)


def test_a_capture_interrupted_mid_bracket_resumes_to_the_identical_session(tmp_path: Path) -> None:
    """The resumed plan starts at the second exposure of a bracket, on a fresh rig whose projector shows
    nothing: the plan's first group shows the pattern, so the frames equal an uninterrupted capture's."""
    from rig.sim.devices import sim_rig

    p = plan(flush=1, exposures=(1.0, 0.5))
    files = lambda root: {str(f.relative_to(root)): f.read_bytes()  # noqa: E731
                          for f in sorted((root / "frames").rglob("*.tif"))}
    ref = tmp_path / "ref"
    rig = sim_rig(SCENE, seed=1)
    rig.connect()
    Sequencer(rig, SessionWriter.create(ref, p, {"simulation": None}), sleep=no_sleep, progress=False).run()
    arm, proj = SimArm(), SimProjector()
    at = 6  # the ambient bracket (2), white (2), then the second exposure of black
    assert p.frames()[at - 1].exposure == 0.5 and p.frames()[at - 1].pattern.id == "black"
    rig = Rig(arm, proj, InterruptingCamera(SCENE, arm, proj, at))
    rig.connect()
    root = tmp_path / "S"
    first = SessionWriter.create(root, p, {"simulation": None})
    with pytest.raises(KeyboardInterrupt):
        Sequencer(rig, first, sleep=no_sleep, progress=False).run()
    first.release()  # the session's lock, as the capture command frees it on exit
    writer, notes = SessionWriter.open_for_resume(root)
    assert notes == [] and writer.done == at - 1
    fresh = sim_rig(SCENE, seed=1)
    fresh.connect()
    assert fresh.projector.current() is None
    # no retries: a missing show would fail at once instead of being repaired by a retry's show
    Sequencer(fresh, writer, sleep=no_sleep, progress=False, retry=RetryPolicy(max_retries=0)).run()
    assert files(root) == files(ref) and len(files(ref)) == len(p.frames())
