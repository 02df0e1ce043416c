"""The GRBL emulator on its own: bytes in, bytes out, time from a fake clock."""

from __future__ import annotations

import pytest

from rig.drivers.grbl_emulator import BANNER, GARBAGE, Fault, GrblEmulator, parse_faults
from rig.drivers.testing import FakeClock

BOOT = f"\r\n{BANNER}\r\n".encode()
UNLOCK = b"[MSG:'$H'|'$X' to unlock]\r\n"


def emu(**kw: object) -> tuple[GrblEmulator, FakeClock]:
    clock = FakeClock(0.0)
    e = GrblEmulator(clock=clock, **kw)  # type: ignore[arg-type]
    return e, clock


def test_banner_at_power_on_and_alarm_lock_with_homing() -> None:
    e, _ = emu()
    assert e.step() == BOOT
    e, _ = emu(homing=True)
    assert e.step() == BOOT + UNLOCK
    assert e.step(b"G1X1F100\n") == b"error:9\r\n"
    assert e.step(b"$X\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"


def test_timed_motion_sync_and_status() -> None:
    e, c = emu(max_rate=6000.0)
    e.step()
    # 3-4-5 triangle: 5 units at F300 = 1 s
    assert e.step(b"G90 G1 X3 Y4 F300\nG4 P0.5\n") == b"ok\r\n"
    assert e.step(b"?") == b"<Run|MPos:0.000,0.000,0.000|FS:300,0|WCO:0.000,0.000,0.000>\r\n"
    c.advance(0.5)
    assert e.step(b"?") == b"<Run|MPos:1.500,2.000,0.000|FS:300,0>\r\n"
    c.advance(0.75)  # t = 1.25: move done, dwell until 1.5
    assert e.step(b"$I\n?") == b"<Run|MPos:3.000,4.000,0.000|FS:0,0>\r\n"  # $I waits behind the dwell
    c.advance(0.25)
    # the real-time '?' is answered before the main loop reaches the queued $I, as in GRBL
    assert (
        e.step(b"?") == b"ok\r\n<Idle|MPos:3.000,4.000,0.000|FS:0,0>\r\n"
        b"[VER:1.1h.20190825:]\r\n[OPT:V,15,128]\r\nok\r\n"
    )


def test_max_rate_caps_each_axis_and_g0_uses_it() -> None:
    e, c = emu(max_rate=60.0)  # 1 unit/s per axis
    e.step()
    assert e.step(b"G1 X2 F6000\nG4 P0\n") == b"ok\r\n"
    c.advance(1.9)
    assert e.step() == b""
    c.advance(0.1)
    assert e.step() == b"ok\r\n"
    assert e.step(b"G91 G0 Y-3\nG4P0\n") == b"ok\r\n"
    c.advance(3.0)
    assert e.step(b"?") == b"ok\r\n<Idle|MPos:2.000,-3.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"G1 X1\n", b"error:22\r\n"),
        (b"G7 X1\n", b"error:20\r\n"),
        (b"G1 X1 X2 F10\n", b"error:25\r\n"),
        (b"G1 X F10\n", b"error:2\r\n"),
        (b"G4\n", b"error:28\r\n"),
        (b"$Q\n", b"error:3\r\n"),
        (b"$999=1\n", b"error:3\r\n"),
        (b"$H\n", b"error:5\r\n"),
        (b"G1 X#\n", b"error:1\r\n"),
        (b"G1 X" + b"1" * 90 + b"\n", b"error:11\r\n"),
        (b"\n", b"ok\r\n"),
        (b"$110=250\n", b"ok\r\n"),
    ],
)
def test_errors(line: bytes, reply: bytes) -> None:
    e, _ = emu()
    e.step()
    assert e.step(line) == reply


def test_soft_limit_alarm_locks_until_reset() -> None:
    e, _ = emu(soft_limits=True, travel=((-10.0, 10.0), (0.0, 90.0), (-1.0, 1.0)))
    e.step()
    assert e.step(b"G1 Y95 F100\n") == b"ALARM:2\r\n[MSG:Reset to continue]\r\n"
    assert e.step(b"$X\n") == b""  # critical event: nothing but ? and reset
    assert e.step(b"?") == b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    assert e.step(b"\x18") == BOOT + UNLOCK
    assert e.step(b"$X\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"


def test_homing_cycle_blocks_and_zeroes() -> None:
    e, c = emu(homing=True, max_rate=6000.0)
    e.step()
    assert e.step(b"$X\nG1 X5 F6000\nG4P0\n") == b"[MSG:Caution: Unlocked]\r\nok\r\nok\r\n"
    c.advance(1.0)
    assert e.step(b"$H\n") == b"ok\r\n"  # the G4's
    assert e.step(b"?") == b"<Home|MPos:5.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    c.advance(5 / 500 * 60 + 0.05)
    assert e.step(b"?") == b"ok\r\n<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"
    assert e.homed


def test_soft_reset_in_motion_raises_alarm_3_and_hold_keeps_position() -> None:
    e, c = emu(max_rate=6000.0)
    e.step()
    e.step(b"G1 X10 F600\n")
    c.advance(0.5)
    assert e.step(b"\x18") == b"ALARM:3\r\n" + BOOT + UNLOCK
    e, c = emu(max_rate=6000.0)
    e.step()
    e.step(b"G1 X10 F600\n")
    c.advance(0.5)
    assert e.step(b"!?") == b"<Hold:0|MPos:5.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    c.advance(5.0)
    assert (
        e.step(b"?\x18?")
        == b"<Hold:0|MPos:5.000,0.000,0.000|FS:0,0>\r\n"
        + BOOT
        + b"<Idle|MPos:5.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    )


def test_hold_and_resume_finishes_the_move() -> None:
    e, c = emu(max_rate=6000.0)
    e.step()
    e.step(b"G1 X10 F600\nG4 P0\n")
    c.advance(0.4)
    e.step(b"!")
    c.advance(3.0)
    e.step(b"~")
    c.advance(0.59)
    assert e.step() == b""
    c.advance(0.02)
    assert e.step(b"?") == b"ok\r\n<Idle|MPos:10.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"


def test_fault_spec_parsing() -> None:
    assert parse_faults("alarm:1@move3, lost_reply@line5") == [
        Fault("alarm", 3, "move", 1),
        Fault("lost_reply", 5, "line", 0),
    ]
    for bad in ("alarm@move1", "melt@move1", "stall@step2", "stall"):
        with pytest.raises(ValueError, match="bad fault"):
            Fault.parse(bad)


def test_fault_lost_reply_and_garbage_and_error() -> None:
    e, _ = emu(faults=parse_faults("lost_reply@line1,garbage@line2,error:33@move2"))
    e.step()
    assert e.step(b"G1 X0.001 F6000\n") == b""
    assert e.step(b"$I\n") == GARBAGE + b"\r\n[VER:1.1h.20190825:]\r\n[OPT:V,15,128]\r\nok\r\n"
    assert e.step(b"G1 X1 F6000\n") == b"error:33\r\n"
    assert e.step(b"G1 X1 F6000\n") == b"ok\r\n"
    assert e.log == ["G1 X0.001 F6000", "$I", "G1 X1 F6000", "G1 X1 F6000"]


def test_fault_alarm_mid_move() -> None:
    e, c = emu(max_rate=6000.0, faults=[Fault("alarm", 1, "move", 1)])
    e.step()
    assert e.step(b"G1 X10 F600\nG4 P0.01\n") == b"ok\r\n"
    c.advance(0.49)
    assert e.step() == b""
    c.advance(0.02)
    assert (
        e.step(b"?") == b"ALARM:1\r\n[MSG:Reset to continue]\r\n"
        b"<Alarm|MPos:5.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    )


def test_fault_stall_never_completes() -> None:
    e, c = emu(max_rate=6000.0, faults=[Fault("stall", 1, "move")])
    e.step()
    e.step(b"G1 X10 F600\nG4 P0.01\n")
    c.advance(100.0)
    assert e.step(b"?") == b"<Run|MPos:5.000,0.000,0.000|FS:600,0|WCO:0.000,0.000,0.000>\r\n"


def test_fault_disconnect_and_reconnect_reboots() -> None:
    e, c = emu(max_rate=6000.0, faults=[Fault("disconnect", 2, "move")])
    e.step()
    e.step(b"G1 X10 F6000\nG4P0\n")
    c.advance(1.0)
    assert e.step() == b"ok\r\n"
    assert e.step(b"G1 X20 F6000\n") == b"" and e.disconnected
    assert e.step(b"?") == b""
    e.reconnect()
    assert e.step(b"?") == BOOT + b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    assert e.power_cycles == 2
