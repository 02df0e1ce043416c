"""A capture through the real GRBL driver talking to the emulator on a pty (simulated camera and projector)
equals the all-simulated capture frame for frame; with each injected fault it either completes identically
or stops cleanly and then resumes to the identical session."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from cbm.io.session import SessionWriter, read_manifest
from cbm.lights import hemisphere
from cbm.patterns import PatternConfig
from cbm.plan import Plan
from cbm.synth.capture import SimOptics
from cbm.synth.scene import make_scene
from rig.capture import no_sleep, run_capture
from rig.config import ArmTimeouts, AxisConfig, GrblArmConfig, RecoveryConfig
from rig.devices import Rig
from rig.drivers import recover_rig
from rig.drivers.grbl import GrblArm, open_transport
from rig.drivers.grbl_emulator import GrblEmulator, parse_faults
from rig.drivers.pty_link import PtyLink
from rig.errors import DeviceTimeout
from rig.positions import parse_positions, positions_yaml
from rig.sequencer import CaptureAborted, RetryPolicy
from rig.sim.devices import SimCamera, SimProjector, sim_rig

RATE = 600000.0
SCENE = make_scene("stone", (16, 16), seed=3)
OPTICS = SimOptics()
PLAN = Plan(tuple(parse_positions(positions_yaml(hemisphere(6), settle_s=0.0))), PatternConfig(square=2, step=1))


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "frames").rglob("*")) if p.is_file()}


def capture(rig: Rig, root: Path, retry: RetryPolicy | None = None) -> None:
    writer = SessionWriter.create(root, PLAN, {"simulation": None})
    run_capture(rig, writer, fit=None, sleep=no_sleep, progress=False, retry=retry)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("ref") / "S"
    capture(sim_rig(SCENE, optics=OPTICS, seed=3), root)
    files = files_of(root)
    assert len(files) == len(PLAN.frames()) == 61
    return files


@contextmanager
def grbl_rig(faults: str = "", homing: bool = False, rehome: bool = False) -> Iterator[tuple[Rig, GrblEmulator]]:
    emu = GrblEmulator(max_rate=RATE, homing=homing, faults=parse_faults(faults))
    with PtyLink(emu) as link:
        # the zenith is machine zero (where homing ends), so a fresh controller starts where the simulated
        # arm does, parked at (0, 90): the ambient frame is rendered from the same light direction
        cfg = GrblArmConfig(driver="grbl", port=link.path, feed_rate=RATE, home_on_connect=homing,
                            elevation=AxisConfig(axis="Y", units_per_degree=-1.0, offset=90.0, min_deg=0, max_deg=90),
                            timeouts=ArmTimeouts(banner_s=0.15, reply_s=0.3, move_s=0.4, home_s=1.0),
                            recovery=RecoveryConfig(rehome=rehome))
        arm = GrblArm(open_transport(link.path), cfg)
        proj = SimProjector()
        cam = SimCamera(SCENE, arm, proj, optics=OPTICS, seed=3)  # type: ignore[arg-type]
        yield Rig(arm, proj, cam, description="grbl on a pty"), emu


def test_capture_through_grbl_on_a_pty_equals_the_simulated_capture(reference: dict[str, bytes],
                                                                     tmp_path: Path) -> None:
    with grbl_rig() as (rig, emu):
        capture(rig, tmp_path / "S")
    assert files_of(tmp_path / "S") == reference
    assert read_manifest(tmp_path / "S")["status"] == "complete"
    moves = [line for line in emu.log if line.startswith("G90 G1")]
    assert len(moves) == 7 and moves[-1] == "G90 G1 X0.000 Y0.000 F600000"  # six positions, then park


@pytest.mark.parametrize(("faults", "homing"), [
    ("lost_reply@move2", False), ("garbage@move3", False), ("error:20@move2", False), ("stall@move4", False),
    ("lost_reply@line6", False), ("alarm:1@move2", True), ("disconnect@move3", True),
])
def test_each_fault_is_recovered_and_the_session_is_identical(reference: dict[str, bytes], tmp_path: Path,
                                                               faults: str, homing: bool) -> None:
    with grbl_rig(faults, homing=homing, rehome=homing) as (rig, emu):
        capture(rig, tmp_path / "S", RetryPolicy(max_retries=2, recover=recover_rig))
    assert all(f.fired for f in emu.faults)
    assert files_of(tmp_path / "S") == reference
    assert read_manifest(tmp_path / "S")["status"] == "complete"


@pytest.mark.parametrize("faults", ["alarm:1@move3", "disconnect@move2"])
def test_unrecoverable_fault_stops_cleanly_then_resumes_identically(reference: dict[str, bytes], tmp_path: Path,
                                                                    faults: str) -> None:
    root = tmp_path / "S"
    with grbl_rig(faults) as (rig, _), pytest.raises(CaptureAborted, match="arm: "):
        capture(rig, root, RetryPolicy(max_retries=2, recover=recover_rig))  # no homing: position unknown
    assert read_manifest(root)["status"] == "incomplete"
    assert isinstance(rig.projector, SimProjector) and rig.projector.current() is None  # dark, then closed
    done = files_of(root)
    assert 0 < len(done) < len(reference) and all(reference[k] == v for k, v in done.items())
    writer, notes = SessionWriter.open_for_resume(root)
    assert notes == [] and writer.done == len(done)
    with grbl_rig() as (rig2, _):
        run_capture(rig2, writer, fit=None, sleep=no_sleep, progress=False)
    assert files_of(root) == reference
    assert read_manifest(root)["status"] == "complete"


class FlakyCamera:
    """The simulated camera failing its reads `fail_at` (1-based capture numbers), like a V4L2 stall."""

    def __init__(self, inner: SimCamera, fail_at: set[int]) -> None:
        self.inner = inner
        self.fail_at = fail_at
        self.calls = 0
        self.reconnects = 0
        self.bit_depth = inner.bit_depth

    def connect(self) -> None:
        self.reconnects += 1
        self.inner.connect()

    def flush(self, n: int) -> None:
        self.inner.flush(n)

    def capture(self, average: int = 1):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls in self.fail_at:
            raise DeviceTimeout("camera /dev/video0: failed to read 4 times in a row (bound read_retries=3)")
        return self.inner.capture(average)

    def info(self):  # type: ignore[no-untyped-def]
        return self.inner.info()

    def close(self) -> None:
        self.inner.close()


@pytest.mark.parametrize(("fail_at", "completes"), [({5, 20}, True), (set(range(30, 40)), False)])
def test_camera_faults_retry_then_stop_cleanly_and_resume(reference: dict[str, bytes], tmp_path: Path,
                                                          fail_at: set[int], completes: bool) -> None:
    root = tmp_path / "S"
    with grbl_rig() as (rig, emu):
        assert isinstance(rig.camera, SimCamera)
        flaky = FlakyCamera(rig.camera, fail_at)
        rig = Rig(rig.arm, rig.projector, flaky)  # type: ignore[arg-type]
        if completes:
            capture(rig, root, RetryPolicy(max_retries=2, recover=recover_rig))
            assert flaky.reconnects == 1 + 2  # connect, then one reopen per fault
            assert sum(line == "$I" for line in emu.log) == 1  # camera faults leave the arm alone
        else:
            with pytest.raises(CaptureAborted, match="camera /dev/video0: failed to read"):
                capture(rig, root, RetryPolicy(max_retries=2, recover=recover_rig))
            writer, _ = SessionWriter.open_for_resume(root)
            assert writer.done == 29
            with grbl_rig() as (rig2, _):
                run_capture(rig2, writer, fit=None, sleep=no_sleep, progress=False)
    assert files_of(root) == reference
