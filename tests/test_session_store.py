"""The session store defends itself: two writers, overwrites of what is being read, a full disk, damaged
frames, torn journals, symbolic links and unsafe names each end in a clear error or a repair, never in lost or
silently wrong data. Sessions here are 32x32, six positions: 61 frames."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import cbm.io.session
from cbm.io.session import SessionError, SessionLock, SessionWriter, read_session, verify_session
from tests.conftest import run_cli

ARGS = ["--size", "32", "--no-progress", "--seed", "5", "--scene", "cloth"]
FRAMES = 61
# Long enough that the second CLI starts (seconds under load) while the first still captures: 6 moves x 1.5 s.
SLOW_SETTLE_S = 1.5


def files_of(root: Path) -> dict[str, bytes]:
    out = {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "frames").rglob("*")) if p.is_file()}
    out["journal.jsonl"] = (root / "journal.jsonl").read_bytes()
    return out


def positions(d: Path, settle: float = 0.0) -> Path:
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml

    p = d / f"pos-{settle:g}.yaml"
    p.write_text(positions_yaml(hemisphere(6), settle_s=settle))
    return p


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("ref")
    r = run_cli("rig", "capture", "--positions", str(positions(d)), "--out", str(d / "S"), *ARGS)
    assert r.returncode == 0, r.stderr
    return d / "S"


@pytest.fixture
def copy(reference: Path, tmp_path: Path) -> Path:
    """A private copy of the complete reference session (without its lock file)."""
    s = tmp_path / "S"
    shutil.copytree(reference, s, ignore=shutil.ignore_patterns("session.lock"))
    return s


def one_line(stderr: str) -> str:
    lines = [x for x in stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def journal_entry(root: Path, i: int) -> dict[str, object]:
    return dict(json.loads((root / "journal.jsonl").read_text().splitlines()[i]))


def wait_for_lines(journal: Path, n: int, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= n:
            return
        time.sleep(0.005)
    raise AssertionError(f"journal never reached {n} lines (process ended: {proc.poll()})")


def rig_popen(*args: str) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k != "CBM_RIG_DEBUG"}
    return subprocess.Popen([sys.executable, "-m", "rig", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


# ------------------------------------------------------------------------------------------ data loss


def test_replay_onto_its_own_source_with_overwrite_refuses_and_keeps_the_recording(copy: Path) -> None:
    before = files_of(copy)
    r = run_cli("rig", "replay", str(copy), "--out", str(copy), "--overwrite", "--no-progress")
    assert r.returncode == 2
    assert "is the session being replayed" in one_line(r.stderr)
    assert files_of(copy) == before and (copy / "manifest.json").is_file()


def test_replay_onto_a_folder_holding_its_source_refuses(copy: Path, tmp_path: Path) -> None:
    inner = copy / "old"
    shutil.copytree(copy, inner, ignore=shutil.ignore_patterns("old", "session.lock"))
    before = files_of(inner)
    r = run_cli("rig", "replay", str(inner), "--out", str(copy), "--overwrite", "--no-progress")
    assert r.returncode == 2 and "refusing to overwrite the recording" in one_line(r.stderr)
    assert files_of(inner) == before


def test_overwrite_during_a_running_capture_is_refused_naming_the_writer(reference: Path, tmp_path: Path) -> None:
    slow = positions(tmp_path, settle=SLOW_SETTLE_S)
    out = tmp_path / "S"
    proc = rig_popen("capture", "--positions", str(slow), "--out", str(out), "--realtime", *ARGS)
    wait_for_lines(out / "journal.jsonl", 3, proc)
    r = run_cli("rig", "capture", "--positions", str(slow), "--out", str(out), "--overwrite", *ARGS)
    assert r.returncode == 1, r.stderr
    line = one_line(r.stderr)
    assert str(out) in line and f"pid {proc.pid} (capture)" in line
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert files_of(out) == files_of(reference)
    assert verify_session(out).ok


def test_two_concurrent_resumes_one_refused_no_frame_journaled_twice(reference: Path, tmp_path: Path) -> None:
    slow = positions(tmp_path, settle=SLOW_SETTLE_S)
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(slow), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": "before-frame:20"})
    assert r.returncode == -signal.SIGKILL
    first = rig_popen("capture", "--resume", str(out), "--realtime", "--no-progress")
    wait_for_lines(out / "journal.jsonl", 22, first)
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 1 and f"pid {first.pid} (resume)" in one_line(r.stderr)
    _, err = first.communicate(timeout=60)
    assert first.returncode == 0, err
    lines = (out / "journal.jsonl").read_text().splitlines()
    assert [json.loads(x)["i"] for x in lines] == list(range(FRAMES))
    assert files_of(out) == files_of(reference)


def test_overwrite_of_a_session_being_read_is_refused(copy: Path, tmp_path: Path) -> None:
    before = files_of(copy)
    s = read_session(copy)  # what `cbm fit` or a replay's source holds while it reads
    try:
        r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(copy), "--overwrite",
                    *ARGS)
        assert r.returncode == 1 and f"pid {os.getpid()} (reading it)" in one_line(r.stderr)
        assert files_of(copy) == before
    finally:
        s.close()


def test_a_reader_is_refused_while_a_writer_holds_the_session(copy: Path) -> None:
    lock = SessionLock.acquire(copy, exclusive=True, purpose="capture")
    try:
        r = run_cli("rig", "verify", str(copy))
        assert r.returncode == 1 and f"pid {os.getpid()} (capture)" in one_line(r.stderr)
    finally:
        lock.release()
    assert run_cli("rig", "verify", str(copy)).returncode == 0


def test_capture_onto_a_file_is_refused_and_the_file_kept(tmp_path: Path) -> None:
    f = tmp_path / "notes.txt"
    f.write_text("lab notes")
    r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(f), *ARGS)
    assert r.returncode == 2 and "not a folder" in one_line(r.stderr)
    assert f.read_text() == "lab notes"


# ------------------------------------------------------------------------------------ a disk that fills


class FullDisk:
    """The disk fills up at frame `at`. `mode`: 'silent' (the encoder leaves a cut-off file and reports
    success, as libtiff does on a full tmpfs), 'raise' (a cut-off file, then ENOSPC), 'flip' (the bytes on
    disk differ from the ones written), 'journal' (the frame fits, its journal line is cut off by ENOSPC)."""

    def __init__(self, at: int, mode: str) -> None:
        self.at, self.mode, self.calls = at, mode, 0

    def encode(self, path: Path, img: np.ndarray, compression: str | None = None, verify: bool = True) -> None:
        from cbm.io.images import write_image

        write_image(path, img, compression=compression)
        n, self.calls = self.calls, self.calls + 1
        if n != self.at or self.mode == "journal":
            return
        data = path.read_bytes()
        if self.mode == "flip":
            path.write_bytes(data[:-64] + bytes(b ^ 0xFF for b in data[-64:]))
            return
        path.write_bytes(data[: len(data) // 3])
        if self.mode == "raise":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def journal_write(self, fd: int, data: memoryview) -> int:
        if self.mode == "journal" and self.calls == self.at + 1:
            os.write(fd, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return os.write(fd, data)


@pytest.mark.parametrize("mode", ["silent", "raise", "flip", "journal"])
def test_disk_full_at_frame_n_then_resume_gives_the_identical_session(
        reference: Path, tmp_path: Path, mode: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    at = 23
    disk = FullDisk(at, mode)
    monkeypatch.setattr(SessionWriter, "encode", staticmethod(disk.encode))
    monkeypatch.setattr(SessionWriter, "journal_write", staticmethod(disk.journal_write))
    out = tmp_path / "S"
    rc = main(["capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS])
    line = one_line(capsys.readouterr().err)
    assert rc == 1
    assert line.startswith(f"rig: error: {out}: could not store frame {at} (frames/p02/checker_00.tif)")
    assert line.endswith(f"continue with: rig capture --resume {out}")
    assert ".staged" not in line and "/." not in line  # names the session and frame, not a temporary
    assert {"silent": "not a whole image", "raise": "No space left on device", "flip": "differs from what was "
            "captured", "journal": "No space left on device"}[mode] in line
    assert not (out / "frames/p02/checker_00.tif").exists()  # never at its final name
    assert not list(out.glob("frames/*/.*"))  # no temporaries left
    assert (out / "journal.jsonl").read_bytes().count(b"\n") == at  # nothing journaled for it, nothing torn
    assert (out / "journal.jsonl").read_bytes().endswith(b"\n")
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    monkeypatch.undo()  # space returns
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    v = run_cli("rig", "verify", str(out))
    assert v.returncode == 0 and f"{FRAMES} of {FRAMES} frames verified" in v.stdout
    assert files_of(out) == files_of(reference)


def test_disk_full_when_the_manifest_says_complete_then_resume_completes_it(
        reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    real = cbm.io.session.atomic_write_text

    def full_at_the_end(path: Path, text: str, encoding: str = "utf-8") -> Path:
        if '"status": "complete"' in text:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, text, encoding)

    monkeypatch.setattr(cbm.io.session, "atomic_write_text", full_at_the_end)
    out = tmp_path / "S"
    rc = main(["capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS])
    line = one_line(capsys.readouterr().err)
    assert rc == 1 and "could not record the session as complete in manifest.json (No space left" in line
    assert line.endswith(f"rig capture --resume {out}")
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    monkeypatch.undo()
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert files_of(out) == files_of(reference)


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.decode().strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_real_full_disk_then_resume_gives_the_identical_session(reference: Path, tmp_path: Path,
                                                                  small_tmpfs: Path) -> None:
    out = small_tmpfs / "S"
    r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS)
    assert r.returncode == 1, r.stderr
    line = one_line(r.stderr)
    assert "No space left on device" in line and f"rig capture --resume {out}" in line and "/." not in line
    n = (out / "journal.jsonl").read_bytes().count(b"\n")
    assert 0 < n < FRAMES
    frames = sorted(p.relative_to(out) for p in (out / "frames").rglob("*") if p.is_file())
    assert len(frames) == n  # each file at its final name is journaled, and whole
    assert verify_session(out).problems == [f"incomplete: {n} of {FRAMES} frames; finish with: "
                                            f"rig capture --resume {out}"]
    subprocess.run(["mount", "-o", "remount,size=8m", str(small_tmpfs)], check=True)  # space returns
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert run_cli("rig", "verify", str(out)).returncode == 0
    assert files_of(out) == files_of(reference)


# ---------------------------------------------------------------------------- damaged frames and journal


def damage(s: Path, kind: str) -> str:
    """Damage frame 30 (or the journal) of a complete session; returns what `rig verify` must name."""
    e = journal_entry(s, 30)
    f = s / str(e["file"])
    if kind == "flip":
        b = bytearray(f.read_bytes())
        for k in range(100):
            b[500 + 13 * k] ^= 0x5A
        f.write_bytes(bytes(b))
    elif kind == "delete":
        f.unlink()
    elif kind == "truncate":
        f.write_bytes(f.read_bytes()[:1000])
    elif kind == "torn-journal":
        j = s / "journal.jsonl"
        data = j.read_bytes()
        j.write_bytes(data[: len(data) - 40])
        return "journal.jsonl:61: torn"
    return str(e["file"])


def inodes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_ino for p in (root / "frames").rglob("*.tif")}


@pytest.mark.parametrize("kind", ["flip", "delete", "truncate", "torn-journal"])
def test_verify_names_the_damage_and_resume_repairs_it(reference: Path, copy: Path, kind: str) -> None:
    bad = damage(copy, kind)
    before = inodes(copy)
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 2 and bad in r.stderr and "Traceback" not in r.stderr
    r = run_cli("rig", "capture", "--resume", str(copy), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "already complete" not in r.stdout
    if kind != "torn-journal":  # a damaged frame before good ones: its position is retaken, one file replaced
        assert f"repaired {bad}" in r.stdout and "by retaking 10 frames" in r.stdout
    after = inodes(copy)
    rewritten = {k for k in after if before.get(k) != after[k]}
    assert rewritten == ({"frames/p05/checker_07.tif"} if kind == "torn-journal" else {bad})
    assert run_cli("rig", "verify", str(copy)).returncode == 0
    assert files_of(copy) == files_of(reference)


def test_resume_repairs_damage_in_two_positions_and_finishes_the_rest(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": "before-frame:45"})
    assert r.returncode == -signal.SIGKILL
    for i in (0, 12, 33):  # the ambient frame, p01, p03
        f = out / str(journal_entry(out, i)["file"])
        f.write_bytes(f.read_bytes()[::-1])
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "repairing 3 damaged frame(s)" in r.stdout and "by retaking 21 frames" in r.stdout
    assert "resuming" in r.stdout and "at frame 45 of 61" in r.stdout
    assert files_of(out) == files_of(reference)


def test_a_lost_journal_is_named_and_resume_retakes_every_frame(reference: Path, copy: Path) -> None:
    (copy / "journal.jsonl").unlink()
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 2 and "journal.jsonl: missing" in r.stderr
    r = run_cli("rig", "capture", "--resume", str(copy), "--no-progress")
    assert r.returncode == 0 and "journal.jsonl missing; retaking every frame" in r.stderr
    assert files_of(copy) == files_of(reference)


def test_a_kill_during_a_repair_leaves_it_repairable(reference: Path, copy: Path) -> None:
    f = copy / str(journal_entry(copy, 12)["file"])
    f.write_bytes(b"\0" * f.stat().st_size)
    r = run_cli("rig", "capture", "--resume", str(copy), "--no-progress", env={"CBM_RIG_CRASH_AT": "mid-frame:12"})
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert json.loads((copy / "manifest.json").read_text())["status"] == "incomplete"
    assert list(copy.glob("frames/p01/.*"))  # the killed write's temporary
    r = run_cli("rig", "capture", "--resume", str(copy), "--no-progress")
    assert r.returncode == 0 and "repaired frames/p01/black.tif" in r.stdout, r.stderr
    assert run_cli("rig", "verify", str(copy)).returncode == 0
    assert files_of(copy) == files_of(reference)


def test_flipped_bytes_are_refused_by_replay_and_fit(copy: Path, tmp_path: Path) -> None:
    bad = damage(copy, "flip")
    r = run_cli("rig", "replay", str(copy), "--out", str(tmp_path / "R"), "--no-progress")
    assert r.returncode == 2 and bad in one_line(r.stderr) and "rig verify" in r.stderr
    assert not (tmp_path / "R").exists()  # refused before anything was written
    r = run_cli("cbm", "fit", str(copy), "--model", "ptm", "--out", str(tmp_path / "m.cbm"), "--no-progress")
    assert r.returncode == 2 and bad in one_line(r.stderr) and "SHA-256" in r.stderr
    assert not (tmp_path / "m.cbm").exists()


def test_an_unjournaled_file_among_the_frames_is_named(copy: Path) -> None:
    (copy / "frames" / "p00" / "stray.tif").write_bytes(b"x")
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 2 and "frames/p00/stray.tif: not in the journal" in r.stderr


def test_a_good_session_verifies_with_a_one_line_summary(copy: Path) -> None:
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 0 and r.stderr == ""
    assert r.stdout.strip() == (f"rig: {copy}: {FRAMES} of {FRAMES} frames verified (size and SHA-256 match the "
                                "journal); session complete")


def test_a_corrupt_manifest_is_one_line_and_changes_nothing(copy: Path) -> None:
    (copy / "manifest.json").write_text('{"schema": "cbm-rig.session/1", "positions": [')
    before = files_of(copy)
    for args in (["capture", "--resume", str(copy)], ["verify", str(copy)], ["replay", str(copy)]):
        r = run_cli("rig", *args)
        assert r.returncode == 2 and "manifest.json" in one_line(r.stderr), args
    assert files_of(copy) == before


def test_a_journal_line_pointing_outside_the_session_is_refused(copy: Path, tmp_path: Path) -> None:
    outside = tmp_path / "secret.tif"
    outside.write_bytes(b"not yours")
    j = copy / "journal.jsonl"
    lines = j.read_text().splitlines()
    e = json.loads(lines[5])
    e["file"] = "../secret.tif"
    lines[5] = json.dumps(e)
    j.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match="journal.jsonl:6: journal line does not match the plan"):
        read_session(copy)
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 2 and "journal.jsonl:6: does not match the plan" in r.stderr


def test_resume_with_a_frame_truncated_mid_session(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": "before-frame:30"})
    assert r.returncode == -signal.SIGKILL
    f = out / str(journal_entry(out, 12)["file"])
    f.write_bytes(f.read_bytes()[:100])
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0 and f"frame {journal_entry(reference, 12)['file']} has 100 bytes" in r.stderr
    assert files_of(out) == files_of(reference)


# ------------------------------------------------------------------------------------------- symlinks


def test_resume_refuses_a_symlinked_position_folder_and_writes_nothing_through_it(tmp_path: Path) -> None:
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(positions(tmp_path)), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": "before-frame:25"})
    assert r.returncode == -signal.SIGKILL
    elsewhere = tmp_path / "elsewhere"
    shutil.move(out / "frames" / "p02", elsewhere)
    (out / "frames" / "p02").symlink_to(elsewhere, target_is_directory=True)
    (tmp_path / "empty").mkdir()
    (out / "frames" / "p03").symlink_to(tmp_path / "empty", target_is_directory=True)
    before = {p.name: p.read_bytes() for p in elsewhere.iterdir()}
    journal = (out / "journal.jsonl").read_bytes()
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 2
    assert "frames/p02 is a symbolic link (and 1 more)" in one_line(r.stderr)
    assert {p.name: p.read_bytes() for p in elsewhere.iterdir()} == before
    assert not list((tmp_path / "empty").iterdir())
    assert (out / "journal.jsonl").read_bytes() == journal


def test_a_symlinked_frame_is_refused_by_readers_and_named_by_verify(copy: Path, tmp_path: Path) -> None:
    rel = str(journal_entry(copy, 30)["file"])
    target = tmp_path / "target.tif"
    shutil.move(copy / rel, target)
    (copy / rel).symlink_to(target)
    with pytest.raises(SessionError, match=f"{rel} is a symbolic link"):
        read_session(copy)
    r = run_cli("rig", "verify", str(copy))
    assert r.returncode == 2 and f"{rel}: symbolic link" in r.stderr and f"{rel}: is a symbolic link" in r.stderr


# ------------------------------------------------------------------------------------------ unsafe names


@pytest.mark.parametrize(("names", "message"), [
    (["p" * 300, "q"], "position name 'pppp"),
    (["P00", "p00"], "differ only in case"),
    (["-rf", "q"], "starting with a letter or digit"),
])
def test_unsafe_position_names_are_refused_before_anything_is_written(tmp_path: Path, names: list[str],
                                                                      message: str) -> None:
    from cbm.patterns import PatternConfig
    from cbm.plan import Plan
    from rig.positions import ResolvedPosition

    pos = tuple(ResolvedPosition(index=i, name=n, azimuth=60.0 * i, elevation=45.0, settle_s=0.0)
                for i, n in enumerate(names))
    with pytest.raises(SessionError, match=message):
        SessionWriter.create(tmp_path / "S", Plan(pos, PatternConfig()), {"simulation": None})
    assert not (tmp_path / "S").exists()


def test_a_300_character_position_name_is_one_line_before_the_capture(tmp_path: Path) -> None:
    p = tmp_path / "pos.yaml"
    names = ["a" * 300, "b", "c", "d", "e", "f"]
    p.write_text("positions:\n" + "".join(f"- {{name: {n}, azimuth: {50 * i}, elevation: {20 + 10 * i}}}\n"
                                          for i, n in enumerate(names)))
    r = run_cli("rig", "capture", "--positions", str(p), "--out", str(tmp_path / "S"), *ARGS)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "name" in one_line(r.stderr)
    assert not (tmp_path / "S").exists()
