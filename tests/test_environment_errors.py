"""One error path for the environment (issue 13): disk full, read-only, permission and broken pipe become one
line that names the TARGET file (never a temporary beside it), says what to do and how to continue, exit 1;
`| head` exits quietly. Faults are injected at the writer (we run as root, so chmod alone proves nothing);
where this machine lets us mount, a real full tmpfs and a read-only bind are tried as well."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

import cbm.io.images as images
from cbm.cli import main as cbm_main
from cbm.data import make_fit_input
from cbm.errors import EnvironmentFailure
from cbm.fit import fit_model
from cbm.io.atomic import atomic_write_text
from cbm.io.modelfile import save_model
from rig.cli import main as rig_main


@pytest.fixture()
def model_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    l = rng.normal(size=(12, 3))
    l[:, 2] = np.abs(l[:, 2]) + 0.4
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    return save_model(fit_model(make_fit_input(l, rng.random((12, 3, 4, 3)).astype(np.float32)), "ptm"),
                      tmp_path / "m")


def _line(capsys: pytest.CaptureFixture[str], prog: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{prog}: error: cannot "), err
    return err[0]


def _no_temporaries(folder: Path) -> None:
    assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []


def _raise(code: int):  # noqa: ANN202
    def f(*args: object, **kwargs: object) -> None:
        raise OSError(code, os.strerror(code))
    return f


# --- the writers ---------------------------------------------------------------------------------------------
def test_atomic_write_on_a_full_disk_names_the_target_and_keeps_the_old_file(tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch
                                                                             ) -> None:
    target = tmp_path / "manifest.json"
    target.write_text("old")
    monkeypatch.setattr(os, "fsync", _raise(errno.ENOSPC))
    with pytest.raises(EnvironmentFailure) as e:
        atomic_write_text(target, "new")
    assert e.value.errno == errno.ENOSPC and e.value.target == str(target)
    assert str(e.value) == f"cannot write {target}: No space left on device"
    assert target.read_text() == "old"
    _no_temporaries(tmp_path)


def test_an_encoder_that_reports_success_on_a_short_file_is_caught(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    real = images._encode

    def short(tmp: str, a: np.ndarray, target: Path, compression: str | None) -> None:
        real(tmp, a, target, compression)
        with open(tmp, "r+b") as f:  # what a full disk left: the encoder said nothing
            f.truncate(os.path.getsize(tmp) // 2)

    monkeypatch.setattr(images, "_encode", short)
    for name in ("r.png", "r.exr", "r.tif"):
        with pytest.raises(EnvironmentFailure) as e:
            images.write_image(tmp_path / name, np.full((8, 9, 3), 0.5, np.float32))
        assert e.value.target == str(tmp_path / name)
        assert not (tmp_path / name).exists()
    _no_temporaries(tmp_path)


# --- the CLI: cbm render, cbm fit, rig capture ---------------------------------------------------------------
@pytest.mark.parametrize(("code", "fix"), [
    (errno.ENOSPC, "free some space"),
    (errno.EROFS, "choose a writable folder"),
    (errno.EACCES, "check the permissions"),
    (errno.EDQUOT, "free some space (disk quota exceeded)"),
])
def test_render_environment_errors_are_one_line_exit_1(model_dir: Path, tmp_path: Path, code: int, fix: str,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out" / "r.png"
    out.parent.mkdir()
    monkeypatch.setattr(images, "_encode", _raise(code))
    assert cbm_main(["render", str(model_dir), "--light", "0", "0", "1", "--out", str(out)]) == 1
    line = _line(capsys, "cbm")
    assert line == f"cbm: error: cannot write {out}: {os.strerror(code)}; {fix}, then run the command again"
    assert not out.exists()
    _no_temporaries(out.parent)


def test_read_only_folder_at_the_temporary_file(model_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "mkstemp", _raise(errno.EROFS))
    monkeypatch.setattr(tempfile, "mkdtemp", _raise(errno.EROFS))
    assert cbm_main(["render", str(model_dir), "--light", "0", "0", "1", "--out", str(tmp_path / "r.png")]) == 1
    assert f"cannot write {tmp_path / 'r.png'}: Read-only file system" in _line(capsys, "cbm")
    assert cbm_main(["fit", str(tmp_path / "nothing.lp"), "--out", str(tmp_path / "m2")]) == 2  # input first
    capsys.readouterr()


def test_fit_into_a_full_disk_names_the_model_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp

    rng = np.random.default_rng(2)
    l = rng.normal(size=(10, 3))
    l[:, 2] = np.abs(l[:, 2]) + 0.4
    names = [f"i{i}.png" for i in range(10)]
    for n in names:
        write_image(tmp_path / n, (rng.random((4, 5, 3)) * 200).astype(np.uint8))
    write_lp(tmp_path / "s.lp", names, l)
    monkeypatch.setattr(np, "save", _raise(errno.ENOSPC))
    assert cbm_main(["fit", str(tmp_path / "s.lp"), "--model", "ptm", "--out", str(tmp_path / "m")]) == 1
    assert _line(capsys, "cbm").startswith(f"cbm: error: cannot write {tmp_path / 'm'}: No space left on device")
    assert not (tmp_path / "m").exists()
    _no_temporaries(tmp_path)


def test_capture_into_a_full_disk_names_the_frame_and_the_resume_command(positions8: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch,
                                                                         capsys: pytest.CaptureFixture[str]
                                                                         ) -> None:
    real = images._encode
    calls = [0]

    def fills_up(tmp: str, a: np.ndarray, target: Path, compression: str | None) -> None:
        calls[0] += 1
        if calls[0] >= 6:  # frame 5 on: the disk is full, for the frame and for the manifest after it
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(tmp, a, target, compression)

    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if calls[0] >= 6:  # the manifest written while stopping meets the same full disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(images, "_encode", fills_up)
    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "S"
    assert rig_main(["capture", "--positions", str(positions8), "--out", str(out), "--size", "16",
                     "--no-progress"]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    frame = sorted(out.glob("frames/*/*.tif"))
    assert len(frame) == 5
    # the session writer's own words (cbm.io.session): the frame that failed, never a temporary beside it
    assert line.startswith(f"rig: error: {out}: could not store frame 5 (")
    assert "manifest" not in line and ".tif" in line and "/." not in line
    assert "No space left on device" in line
    assert line.endswith(f"then continue with: rig capture --resume {out}")
    monkeypatch.undo()
    assert rig_main(["capture", "--resume", str(out), "--no-progress"]) == 0  # space is back
    ref = tmp_path / "ref"
    assert rig_main(["capture", "--positions", str(positions8), "--out", str(ref), "--size", "16",
                     "--no-progress"]) == 0
    frames = sorted(p.relative_to(ref) for p in ref.glob("frames/*/*"))
    assert frames == sorted(p.relative_to(out) for p in out.glob("frames/*/*"))
    assert all((out / f).read_bytes() == (ref / f).read_bytes() for f in frames)  # byte-identical
    capsys.readouterr()


# --- broken pipe -------------------------------------------------------------------------------------------
class _ClosedPipe:
    def write(self, s: str) -> int:
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    def flush(self) -> None:
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")


@pytest.mark.parametrize("argv", [["rig", "positions", "hemisphere", "--count", "50"],
                                  ["cbm", "fit", "x", "--list"]])
def test_a_closed_stdout_exits_quietly(argv: list[str], monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    main = rig_main if argv[0] == "rig" else cbm_main
    capsys.readouterr()
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(argv[1:]) == 1
    monkeypatch.undo()
    assert capsys.readouterr().err == ""


def test_pipe_into_head_exits_quietly_in_a_real_process(positions8: Path) -> None:
    for argv in (["rig", "capture", "--positions", str(positions8), "--dry-run"],
                 ["rig", "positions", "hemisphere", "--count", "3000"]):
        env = {**os.environ}
        env.pop("CBM_RIG_DEBUG", None)
        p = subprocess.Popen([sys.executable, "-m", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             cwd=ROOT, env=env)
        assert p.stdout is not None and p.stderr is not None
        p.stdout.close()  # the reader is gone before the first line is written
        err = p.stderr.read().decode()
        p.stderr.close()
        assert p.wait(60) == 1, err
        assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err
        assert all(line.startswith(("rig: using", "# ")) for line in err.splitlines()), err


# --- a real full file system and a real read-only folder, where this machine allows mounting -------------
def _mount(args: list[str]) -> bool:
    return subprocess.run(["mount", *args], capture_output=True).returncode == 0


@pytest.fixture()
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or not _mount(["-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)]):
        pytest.skip("cannot mount a small tmpfs here")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_render_into_a_really_full_tmpfs(model_dir: Path, small_tmpfs: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with open(small_tmpfs / "fill", "wb") as f, pytest.raises(OSError):
        f.write(os.urandom(128 * 1024))  # fill it up
    for name in ("r.png", "r.exr"):
        out = small_tmpfs / name
        assert cbm_main(["render", str(model_dir), "--light", "0", "0", "1", "--out", str(out)]) == 1
        assert _line(capsys, "cbm") == (f"cbm: error: cannot write {out}: No space left on device; free some "
                                        "space, then run the command again")
        assert not out.exists()
    _no_temporaries(small_tmpfs)


def test_render_into_a_really_read_only_folder(model_dir: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0 or not _mount(["--bind", str(ro), str(ro)]):
        pytest.skip("cannot bind-mount here")
    try:
        if not _mount(["-o", "remount,ro,bind", str(ro)]):
            pytest.skip("cannot remount read-only here")
        out = ro / "r.png"
        assert cbm_main(["render", str(model_dir), "--light", "0", "0", "1", "--out", str(out)]) == 1
        assert _line(capsys, "cbm") == (f"cbm: error: cannot write {out}: Read-only file system; choose a "
                                        "writable folder, then run the command again")
    finally:
        subprocess.run(["umount", str(ro)], check=False)


def test_environment_failure_carries_its_hint_through_pickling_and_blocks() -> None:
    import pickle

    from cbm.errors import hint_on_error

    with pytest.raises(OSError) as e, hint_on_error("continue with: rig capture --resume S"):
        raise EnvironmentFailure("S/frames/p00/white.tif", OSError(errno.ENOSPC, "No space left on device"))
    back = pickle.loads(pickle.dumps(e.value))
    assert isinstance(back, EnvironmentFailure) and back.errno == errno.ENOSPC
    assert (str(back), back.hint) == ("cannot write S/frames/p00/white.tif: No space left on device",
                                      "continue with: rig capture --resume S")
