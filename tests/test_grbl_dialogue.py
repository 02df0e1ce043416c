"""The GRBL driver's exact traffic, pinned as byte dialogues [(sent, reply), ...] (fails on any leftover)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from rig.config import ArmTimeouts, AxisConfig, GrblArmConfig, RecoveryConfig
from rig.drivers.grbl import (
    ControllerReset,
    GrblAlarm,
    GrblArm,
    GrblError,
    LinkError,
    parse_status,
)
from rig.drivers.testing import Dialogue, DialogueError, FakeClock
from rig.errors import DeviceError, DeviceTimeout, LimitError, ProtocolError

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
INFO = (b"$I\n", b"[VER:1.1h.20190825:]\r\n[OPT:V,15,128]\r\nok\r\n")
IDLE0 = (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n")
CONNECT = [(None, BANNER), INFO, IDLE0]


def cfg(**kw: object) -> GrblArmConfig:
    base: dict[str, object] = {
        "driver": "grbl",
        "port": "dialogue://",
        "timeouts": ArmTimeouts(banner_s=1.0, reply_s=0.5, move_s=3.0),
    }
    base.update(kw)
    return GrblArmConfig.model_validate(base)


class Harness:
    def __init__(self) -> None:
        self.clock = FakeClock()
        self.dialogues: list[Dialogue] = []

    def arm(self, script: list[tuple[bytes | None, bytes]], **kw: object) -> tuple[GrblArm, Dialogue]:
        d = Dialogue(script, self.clock)
        self.dialogues.append(d)
        return GrblArm(d, cfg(**kw), clock=self.clock, sleep=self.clock.sleep), d


@pytest.fixture
def h() -> Iterator[Harness]:
    harness = Harness()
    yield harness
    for d in harness.dialogues:
        d.check()


def test_connect_with_banner_reads_build_info_and_status(h: Harness) -> None:
    arm, d = h.arm(CONNECT)
    arm.connect()
    assert arm.banner == "Grbl 1.1h ['$' for help]"
    assert arm.build_info == ["[VER:1.1h.20190825:]", "[OPT:V,15,128]"]
    assert d.opens == 1 and d.timeout == 0.02
    info = arm.info()
    assert info.kind == "arm" and info.driver == "grbl"
    assert info.identity == "Grbl 1.1h ['$' for help] [VER:1.1h.20190825:] on dialogue://"


def test_connect_twice_talks_once(h: Harness) -> None:
    arm, d = h.arm(CONNECT)
    arm.connect()
    arm.connect()
    assert d.opens == 1


def test_connect_without_banner_soft_resets_then_unlocks_alarm(h: Harness) -> None:
    t0 = h.clock.t
    arm, _ = h.arm(
        [
            (b"\x18", BANNER + b"[MSG:'$H'|'$X' to unlock]\r\n"),
            INFO,
            (b"?", b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
            (b"$X\n", b"[MSG:Caution: Unlocked]\r\nok\r\n"),
        ]
    )
    arm.connect()
    assert h.clock.t - t0 == pytest.approx(1.0, abs=0.03)  # waited banner_s before the reset
    assert arm.messages == ["[MSG:'$H'|'$X' to unlock]", "[MSG:Caution: Unlocked]"]


def test_connect_locked_alarm_without_unlock_is_an_error(h: Harness) -> None:
    arm, _ = h.arm(
        [(None, BANNER), INFO, (b"?", b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0>\r\n")], unlock_on_connect=False
    )
    with pytest.raises(DeviceError, match="locked in Alarm"):
        arm.connect()


def test_connect_homes_when_configured(h: Harness) -> None:
    arm, _ = h.arm(
        [(None, BANNER), INFO, (b"?", b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0>\r\n"), (b"$H\n", b"ok\r\n")],
        home_on_connect=True,
    )
    arm.connect()


def test_no_banner_even_after_reset_times_out(h: Harness) -> None:
    arm, _ = h.arm([(b"\x18", b"")])
    with pytest.raises(DeviceTimeout, match="no GRBL banner") as ei:
        arm.connect()
    assert ei.value.command == "0x18"


def test_move_sync_then_poll_exact_bytes(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 X30.000 Y45.000 F3000\n", b"ok\r\n"),
            (b"G4 P0.01\n", b"ok\r\n"),
            (b"?", b"<Idle|MPos:30.000,45.000,0.000|FS:0,0>\r\n"),
            (b"?", b"<Idle|MPos:30.000,45.000,0.000|FS:0,0>\r\n"),
        ]
    )
    arm.connect()
    arm.move_to(30, 45)
    assert arm.position() == (30.0, 45.0)


def test_move_poll_only_needs_consecutive_idle_reports(h: Harness) -> None:
    run = (b"?", b"<Run|MPos:10.000,20.000,0.000|FS:3000,0>\r\n")
    idle = (b"?", b"<Idle|MPos:30.000,45.000,0.000|FS:0,0>\r\n")
    arm, _ = h.arm(
        [*CONNECT, (b"G90 G1 X30.000 Y45.000 F3000\n", b"ok\r\n"), run, run, idle, run, idle, idle],
        completion="poll",
        idle_reports=2,
        poll_interval_s=0.05,
    )
    arm.connect()
    arm.move_to(30, 45)
    assert h.clock.sleeps == [0.05] * 5


def test_move_sync_only(h: Harness) -> None:
    arm, _ = h.arm(
        [*CONNECT, (b"G90 G1 X-12.500 Y0.000 F900\n", b"ok\r\n"), (b"G4 P0.01\n", b"ok\r\n")],
        completion="sync",
        feed_rate=900,
    )
    arm.connect()
    arm.move_to(-12.5, 0)


def test_axis_mapping_units_and_offsets(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 Y70.000 Z-45.000 F3000\n", b"ok\r\n"),
            (b"G4 P0.01\n", b"ok\r\n"),
            (b"?", b"<Idle|WPos:0.000,70.000,-45.000|FS:0,0>\r\n"),
            (b"?", b"<Idle|MPos:0.000,72.000,-40.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"),
        ],
        azimuth=AxisConfig(axis="Y", units_per_degree=2.0, offset=10.0, min_deg=0, max_deg=360),
        elevation=AxisConfig(axis="Z", units_per_degree=-1.0, min_deg=0, max_deg=90),
    )
    arm.connect()
    arm.move_to(30, 45)
    assert arm.position() == (31.0, 40.0)  # reported, not commanded: off the target


def test_work_position_uses_last_wco(h: Harness) -> None:
    arm, _ = h.arm(
        [
            (None, BANNER),
            INFO,
            (b"?", b"<Idle|MPos:5.000,5.000,0.000|FS:0,0|WCO:5.000,1.000,0.000>\r\n"),
            (b"?", b"<Idle|MPos:15.000,6.000,0.000|FS:0,0>\r\n"),
        ]
    )
    arm.connect()
    assert arm.position() == (10.0, 5.0)


@pytest.mark.parametrize(("az", "el"), [(0, -0.5), (0, 90.01), (361, 10), (float("nan"), 10), (0, float("inf"))])
def test_out_of_limits_is_refused_before_any_traffic(h: Harness, az: float, el: float) -> None:
    arm, d = h.arm(CONNECT)
    arm.connect()
    with pytest.raises(LimitError, match="outside soft limits"):
        arm.move_to(az, el)
    assert d.written == [b"$I\n", b"?"]


def test_error_reply_is_typed_with_code_meaning_command(h: Harness) -> None:
    arm, _ = h.arm([*CONNECT, (b"G90 G1 X1.000 Y2.000 F3000\n", b"error:9\r\n")])
    arm.connect()
    with pytest.raises(GrblError) as ei:
        arm.move_to(1, 2)
    e = ei.value
    assert (e.code, e.command, e.reply) == (9, "G90 G1 X1.000 Y2.000 F3000", "error:9")
    assert e.meaning.startswith("G-code lock")
    assert str(e) == (
        "arm: GRBL error:9 (G-code lock: G-code is locked out during alarm or jog state) "
        "for 'G90 G1 X1.000 Y2.000 F3000'"
    )


def test_alarm_mid_move_is_typed(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 X1.000 Y2.000 F3000\n", b"ok\r\n"),
            (b"G4 P0.01\n", b"ALARM:1\r\n[MSG:Reset to continue]\r\n"),
        ]
    )
    arm.connect()
    with pytest.raises(GrblAlarm) as ei:
        arm.move_to(1, 2)
    assert (ei.value.code, ei.value.command) == (1, "G4 P0.01")
    assert "hard limit" in ei.value.meaning


def test_lost_reply_times_out_after_reply_s(h: Harness) -> None:
    arm, _ = h.arm([*CONNECT, (b"G90 G1 X1.000 Y2.000 F3000\n", b"o")])
    arm.connect()
    t0 = h.clock.t
    with pytest.raises(DeviceTimeout) as ei:
        arm.move_to(1, 2)
    assert ei.value.command == "G90 G1 X1.000 Y2.000 F3000" and ei.value.reply == "o"
    assert h.clock.t - t0 == pytest.approx(0.5, abs=0.03)


def test_stalled_poll_times_out_after_move_s(h: Harness) -> None:
    run = (b"?", b"<Run|MPos:0.500,1.000,0.000|FS:3000,0>\r\n")
    arm, _ = h.arm(
        [*CONNECT, (b"G90 G1 X1.000 Y2.000 F3000\n", b"ok\r\n"), *[run] * 4],
        completion="poll",
        poll_interval_s=1.0,
    )
    arm.connect()
    with pytest.raises(DeviceTimeout, match="not complete within 3.0s"):
        arm.move_to(1, 2)


def test_idle_away_from_target_is_an_error(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 X1.000 Y2.000 F3000\n", b"ok\r\n"),
            (b"G4 P0.01\n", b"ok\r\n"),
            (b"?", b"<Idle|MPos:1.000,1.900,0.000|FS:0,0>\r\n"),
        ]
    )
    arm.connect()
    with pytest.raises(DeviceError, match="Idle away from the target"):
        arm.move_to(1, 2)


def test_garbage_reply_is_a_protocol_error(h: Harness) -> None:
    arm, _ = h.arm([*CONNECT, (b"G90 G1 X1.000 Y2.000 F3000\n", b"\x8f#~*\xffnoise\r\nok\r\n")])
    arm.connect()
    with pytest.raises(ProtocolError, match="unexpected reply") as ei:
        arm.move_to(1, 2)
    assert ei.value.reply == "\ufffd#~*\ufffdnoise"
    arm.transport.reset_input_buffer()


def test_unasked_banner_means_the_controller_reset(h: Harness) -> None:
    arm, _ = h.arm([*CONNECT, (b"G90 G1 X1.000 Y2.000 F3000\n", BANNER)])
    arm.connect()
    with pytest.raises(ControllerReset):
        arm.move_to(1, 2)


def test_write_failure_is_a_link_error(h: Harness) -> None:
    arm, d = h.arm(CONNECT)
    arm.connect()

    def boom(data: bytes) -> int:
        raise OSError(5, "Input/output error")

    d.write = boom  # type: ignore[method-assign]
    with pytest.raises(LinkError, match="write to dialogue:// failed"):
        arm.move_to(1, 2)


def test_recover_holds_resets_unlocks_and_verifies(h: Harness) -> None:
    pos = b"MPos:0.500,1.000,0.000|FS:0,0"
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 X1.000 Y2.000 F3000\n", b"ok\r\n"),
            (b"G4 P0.01\n", b""),
            (b"!", b""),
            (b"?", b"<Hold:0|" + pos + b">\r\n"),
            (b"\x18", BANNER + b"[MSG:'$H'|'$X' to unlock]\r\n"),
            (b"?", b"<Alarm|" + pos + b">\r\n"),
            (b"$X\n", b"ok\r\n"),
            (b"?", b"<Idle|" + pos + b">\r\n"),
        ]
    )
    arm.connect()
    with pytest.raises(DeviceTimeout):
        arm.move_to(1, 2)
    arm.recover()


def test_recover_refuses_when_position_changed(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"!", b""),
            (b"?", b"<Idle|MPos:1.000,1.000,0.000|FS:0,0>\r\n"),
            (b"\x18", BANNER),
            (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
            (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
        ]
    )
    arm.connect()
    with pytest.raises(DeviceError, match="position changed over the reset"):
        arm.recover()


def test_recover_after_position_losing_alarm_needs_rehome(h: Harness) -> None:
    arm, _ = h.arm(
        [
            *CONNECT,
            (b"G90 G1 X1.000 Y2.000 F3000\n", b"ALARM:1\r\n"),
            (b"!", b""),
            (b"?", b"<Alarm|MPos:0.500,1.000,0.000|FS:0,0>\r\n"),
            (b"\x18", BANNER),
        ]
    )
    arm.connect()
    with pytest.raises(GrblAlarm):
        arm.move_to(1, 2)
    with pytest.raises(DeviceError, match="lost"):
        arm.recover()


def test_recover_with_rehome_after_disconnect_reopens_the_port(h: Harness) -> None:
    arm, d = h.arm([*CONNECT, (b"\x18", BANNER), (b"$H\n", b"ok\r\n")], recovery=RecoveryConfig(rehome=True))
    arm.connect()
    real_write = d.write
    d.write = lambda data: (_ for _ in ()).throw(OSError(5, "EIO"))  # type: ignore[method-assign]
    with pytest.raises(LinkError):
        arm.move_to(1, 2)
    d.write = real_write  # type: ignore[method-assign]
    arm.recover()
    assert d.opens == 2


def test_close_is_idempotent_and_closes_the_port(h: Harness) -> None:
    arm, d = h.arm(CONNECT)
    arm.connect()
    arm.close()
    arm.close()
    assert not d.is_open


def test_dialogue_itself_fails_on_wrong_bytes() -> None:
    clock = FakeClock()
    d = Dialogue([(None, BANNER), (b"$I\n", b"ok\r\n")], clock)
    arm = GrblArm(d, cfg(), clock=clock, sleep=clock.sleep)
    d.script[1] = (b"$i\n", b"ok\r\n")
    with pytest.raises(DialogueError, match=r"driver sent b'\$I\\n', expected b'\$i\\n'"):
        arm.connect()
    with pytest.raises(DialogueError, match="left unused"):
        d.check()


# ------------------------------------------------------------------------------ status report parsing
@pytest.mark.parametrize("state", ["Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep"])
def test_parse_every_state(state: str) -> None:
    st = parse_status(f"<{state}|MPos:1.000,-2.500,3.000|FS:0,0>")
    assert st.state == state and st.mpos == (1.0, -2.5, 3.0) and st.wpos is None


def test_parse_all_fields() -> None:
    st = parse_status(
        "<Hold:1|WPos:1.000,2.000,3.000,4.000|Bf:15,128|Ln:99|FS:500,8000|WCO:0.100,0.200,0.300"
        "|Ov:100,90,110|Pn:XYP|A:SFM>"
    )
    assert (st.state, st.substate, st.wpos, st.buffer, st.line_number, st.feed, st.spindle) == (
        "Hold",
        1,
        (1.0, 2.0, 3.0, 4.0),
        (15, 128),
        99,
        500.0,
        8000.0,
    )
    assert (st.wco, st.overrides, st.pins, st.accessories) == ((0.1, 0.2, 0.3), (100, 90, 110), "XYP", "SFM")
    assert parse_status("<Idle|MPos:0.000,0.000,0.000|F:250>").feed == 250.0


@pytest.mark.parametrize(
    "raw",
    [
        "Idle|MPos:0,0,0",
        "<Walk|MPos:0,0,0>",
        "<Idle|MPos:0,x,0>",
        "<Idle|FS:0,0>",
        "<Idle|MPos:0,0,0|WPos:0,0,0>",
        "<Idle,MPos:0.000,0.000,0.000>",
        "<Hold:a|MPos:0,0,0>",
    ],
)
def test_parse_rejects_malformed(raw: str) -> None:
    with pytest.raises(ProtocolError):
        parse_status(raw)
