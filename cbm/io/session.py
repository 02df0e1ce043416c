"""Sessions on disk: one folder per capture, crash-safe.

    SESSION/
      manifest.json    schema, software, rig snapshot, positions, patterns, plan, simulation; status
      journal.jsonl    append-only, one line per frame: index, position, pattern, file, sha256, bytes
      frames/<position>/<pattern>.tif   lossless 16-bit TIFF or PNG (ambient frame: frames/ambient/off.tif)

      session.lock     the flock that writers hold exclusively and readers shared (pid of the writer inside)

Every frame file and the manifest are written atomically (temporary file, fsync, rename); a frame is read
back and compared with what was captured before it gets its final name, and its journal line is appended and
fsynced only after it is in place. After a crash at any instant, `open_for_resume` keeps the journal lines
whose frames exist with matching checksums, truncates after the last good one, and the capture continues
there; damaged frames before it are retaken by revisiting their positions (`SessionWriter.repairer`).
Frames are deterministic, so the finished session is identical to an uninterrupted one. Readers check each
frame's size and SHA-256 against the journal as they load it. Symbolic links inside a session are refused.
docs/decisions/session.md gives the fsync discipline.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import stat
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cbm import __version__
from cbm.errors import InputError, SessionError
from cbm.io.atomic import atomic_write_bytes, atomic_write_text, fsync_dir
from cbm.io.images import read_image, to_float, write_image
from cbm.io.jsondoc import read_json_object
from cbm.lights import ResolvedPosition, name_problem
from cbm.patterns import PatternConfig
from cbm.plan import FrameSpec, Plan

SCHEMA = "cbm-rig.session/1"
MANIFEST = "manifest.json"
JOURNAL = "journal.jsonl"
LOCK = "session.lock"


def _crash_point(name: str, index: int) -> None:
    """Test hook: CBM_RIG_CRASH_AT="<point>:<frame>" kills the process with SIGKILL there."""
    spec = os.environ.get("CBM_RIG_CRASH_AT")
    if spec and spec == f"{name}:{index}":
        os.kill(os.getpid(), signal.SIGKILL)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def plan_to_manifest(plan: Plan) -> dict[str, Any]:
    return {
        "positions": [{"name": p.name, "azimuth": p.azimuth, "elevation": p.elevation, "settle_s": p.settle_s,
                       "light_dir": [round(float(v), 9) for v in p.light_dir]} for p in plan.positions],
        "patterns": {"square": plan.patterns.square, "step": plan.patterns.step_px,
                     "ids": [p.id for p in plan.position_patterns()],
                     "shifts": [[p.shift_x, p.shift_y] for p in plan.patterns.patterns()]},
        "plan": plan.describe(),
    }


def plan_from_manifest(m: dict[str, Any], where: str) -> Plan:
    try:
        pos = tuple(ResolvedPosition(index=i, name=p["name"], azimuth=p["azimuth"], elevation=p["elevation"],
                                     settle_s=p["settle_s"]) for i, p in enumerate(m["positions"]))
        pc = PatternConfig(square=m["patterns"]["square"], step=m["patterns"]["step"])
        pl = m["plan"]
        fmt = pl.get("frame_format", "tif")
        if fmt not in ("tif", "png"):
            raise ValueError(f"plan.frame_format: expected 'tif' or 'png', got {fmt!r}")
        ex = tuple(float(e) for e in pl.get("exposures", [1.0]))
        return Plan(pos, pc, flush=int(pl["flush"]), average=int(pl["average"]), ambient=bool(pl["ambient"]),
                    frame_format=fmt, exposures=ex)
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionError(f"{where}: manifest does not describe a plan ({exc})") from None


class SessionBusy(SessionError):
    """Another process holds the session (a writer, or a reader when a writer asks). Exit 1: wait and retry."""

    exit_code = 1


class SessionWriteError(SessionError):
    """The disk would not take a frame, the journal or the manifest (full, read-only, failing). Exit 1: the
    session is intact up to its last journal line; free space and resume."""

    exit_code = 1


# ---------------------------------------------------------------------------------------------- locking


def _folder_key(root: Path) -> tuple[int, int]:
    try:
        st = os.stat(root)
    except OSError:
        return (-1, -1)
    return (st.st_dev, st.st_ino)


def _lock_holders(fd: int) -> list[tuple[int, str]]:
    """(pid, "WRITE"|"READ") of the processes holding a flock on the file open as `fd` (Linux: /proc/locks)."""
    st = os.fstat(fd)
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    out: list[tuple[int, str]] = []
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK" and f[5] == dev and f[4].isdigit():
            out.append((int(f[4]), f[3]))
    return out


_HELD: dict[tuple[int, int], int] = {}  # session folders (device, inode) this process holds exclusively


class SessionLock:
    """An advisory lock on a session folder: `LOCK` (session.lock) in the folder, held with flock for as
    long as the object lives (or until `release`). Writers (capture, resume, replay --out, --overwrite) hold
    it exclusively, readers (replay's source, fit, verify) shared, so an overwrite cannot delete a session
    being read and two writers never interleave. The writer records its pid and purpose in the file."""

    def __init__(self, root: Path, fd: int | None, exclusive: bool) -> None:
        self.root, self._fd, self.exclusive = root, fd, exclusive
        self._key: tuple[int, int] | None = None

    @classmethod
    def acquire(cls, root: str | Path, *, exclusive: bool, purpose: str) -> SessionLock:
        """Take the session's lock without waiting.

        Parameters
        ----------
        root : str or Path
            The session folder (it must exist).
        exclusive : bool
            True for a writer, False for a reader.
        purpose : str
            What the writer does (capture, resume, replay), recorded for the message another process gets.

        Returns
        -------
        SessionLock

        Raises
        ------
        SessionBusy
            Someone holds a conflicting lock; the message names the session and the holders' pids.
        """
        r = Path(root)
        path = r / LOCK
        key = _folder_key(r)
        if not exclusive and key in _HELD:  # this process writes it (the report after a capture reads it)
            return cls(r, None, False)
        if path.is_symlink():
            raise SessionError(f"{r}: {LOCK} is a symbolic link; a session keeps its files inside its own "
                               "folder")
        flags = os.O_CLOEXEC | os.O_NOFOLLOW
        try:
            fd = os.open(path, flags | os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            if exclusive or not path.exists():
                if not exclusive:  # a reader of a read-only session: nobody can write it either
                    return cls(r, None, False)
                raise SessionWriteError(f"{r}: cannot lock the session for writing ({exc.strerror})") from None
            fd = os.open(path, flags | os.O_RDONLY)  # a reader on a read-only copy
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            who = cls._describe_holders(fd)
            os.close(fd)
            what = "write to" if exclusive else "read"
            raise SessionBusy(f"{r}: cannot {what} the session: it is in use by {who}; wait for it to finish "
                              "(or stop it) and try again") from None
        lock = cls(r, fd, exclusive)
        if exclusive:
            with contextlib.suppress(OSError):  # who holds it, for the message above; best effort on a full disk
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()} {purpose}\n".encode(), 0)
            lock._key = key
            _HELD[key] = _HELD.get(key, 0) + 1
        return lock

    @staticmethod
    def _describe_holders(fd: int) -> str:
        try:
            recorded = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
        except OSError:
            recorded = []
        holders = [(pid, kind) for pid, kind in _lock_holders(fd) if pid != os.getpid()]
        if not holders and recorded:
            return f"pid {recorded[0]} ({' '.join(recorded[1:]) or 'writer'})"
        if not holders:
            return "this process" if _lock_holders(fd) else "another process"
        parts = []
        for pid, kind in holders:
            if kind == "WRITE":
                purpose = " ".join(recorded[1:]) if recorded and recorded[0] == str(pid) else "writer"
                parts.append(f"pid {pid} ({purpose})")
            else:
                parts.append(f"pid {pid} (reading it)")
        return ", ".join(parts)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None
        if self._key is not None:
            _HELD[self._key] -= 1
            if not _HELD[self._key]:
                del _HELD[self._key]
            self._key = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.release()


@contextlib.contextmanager
def _unlock_on_error(lock: SessionLock, what: str) -> Iterator[None]:
    """Release `lock` if the block fails; an OSError becomes a `SessionWriteError` saying `what` failed."""
    try:
        yield
    except OSError as exc:
        lock.release()
        raise SessionWriteError(f"{lock.root}: {what} ({exc.strerror})") from None
    except BaseException:
        lock.release()
        raise


# --------------------------------------------------------------------------------- names and symlinks


def check_position_names(plan: Plan, where: str) -> None:
    """Position names become folder names: refuse what is not a safe, portable folder name (also two names
    that differ only in case, which collide on case-insensitive file systems)."""
    seen: dict[str, str] = {}
    for p in plan.positions:
        problem = name_problem(p.name)
        if problem is not None:
            raise SessionError(f"{where}: position name {p.name[:80]!r}: {problem}")
        low = p.name.lower()
        if low in seen:
            raise SessionError(f"{where}: position names {seen[low]!r} and {p.name!r} differ only in case "
                               "(one folder on a case-insensitive disk)")
        seen[low] = p.name


def session_symlinks(root: Path) -> list[str]:
    """Paths (relative to `root`) of the symbolic links among a session's own files (manifest, journal, lock,
    frames/ and everything in it); none are allowed. What else lies in the folder (a model, a report) is
    not the store's."""
    links = [name for name in (MANIFEST, JOURNAL, LOCK, "frames") if (root / name).is_symlink()]
    frames = root / "frames"
    if frames.is_dir() and not frames.is_symlink():
        for dirpath, dirnames, filenames in os.walk(frames):  # never follows links into other folders
            for name in (*dirnames, *filenames):
                full = Path(dirpath) / name
                if full.is_symlink():
                    links.append(str(full.relative_to(root)))
    return sorted(links)


def _refuse_symlinks(root: Path, resume_hint: str | None = None) -> None:
    links = session_symlinks(root)
    if links:
        more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
        then = f", then {resume_hint}" if resume_hint else ""
        raise SessionError(f"{root}: {links[0]} is a symbolic link{more}; a session keeps its files inside its "
                           f"own folder (replace the link with a real folder or file{then})")


def check_frame(root: Path, rel: str, size: Any, sha: Any) -> str | None:
    """What is wrong with a journaled frame file (None when it is in place with its size and SHA-256)."""
    p = root
    parts = Path(rel).parts
    if not parts or ".." in parts or Path(rel).is_absolute():
        return "is not a path inside the session"
    for i, part in enumerate(parts):
        p = p / part
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return "is missing"
        except OSError as exc:
            return f"cannot be read ({exc.strerror})"
        if stat.S_ISLNK(st.st_mode):
            return "is a symbolic link" if i == len(parts) - 1 else f"lies under a symbolic link ({part})"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file"
    if st.st_size != size:
        return f"has {st.st_size} bytes, the journal says {size}"
    try:
        digest = sha256_file(p)
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if digest != sha:
        return "does not match its SHA-256 in the journal"
    return None


def _journal_entry(raw: bytes, n: int, frames: list[FrameSpec]) -> tuple[dict[str, Any] | None, str | None]:
    """Parse journal line `n` (0-based) against the plan: (entry, None) or (None, what is wrong)."""
    try:
        e = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None, "is unreadable"
    if not isinstance(e, dict):
        return None, "is not a JSON object"
    if n >= len(frames):
        return None, f"is beyond the plan's {len(frames)} frames"
    f = frames[n]
    if (e.get("i") != n or e.get("file") != f.file or e.get("position") != f.key[0]
            or e.get("pattern") != f.key[1]):
        return None, f"does not match the plan (frame {n} is {f.file})"
    if not isinstance(e.get("bytes"), int) or not isinstance(e.get("sha256"), str):
        return None, "lacks the frame's size or checksum"
    return e, None


def _checked_lines(root: Path, lines: list[bytes], frames: list[FrameSpec]
                   ) -> Iterator[tuple[int, str | None, str | None]]:
    """(line index, frame file or None when the line itself is bad, what is wrong or None) per journal line."""
    for n, raw in enumerate(lines):
        e, why = _journal_entry(raw, n, frames)
        if e is None:
            yield n, None, why
        else:
            yield n, e["file"], check_frame(root, e["file"], e["bytes"], e["sha256"])


def _journal_lines(jpath: Path) -> tuple[list[bytes], bool]:
    """The journal's complete lines, and whether a torn (unterminated) last line followed them."""
    data = jpath.read_bytes() if jpath.is_file() else b""
    lines = data.split(b"\n")
    torn = lines.pop() != b""
    return lines, torn


# -------------------------------------------------------------------------------------------- writing


class SessionWriter:
    """Writes one session, holding its exclusive lock. Create with `create` (new) or `open_for_resume`
    (continue or repair). `close` ends the journal; `release` (or the end of the process) frees the lock.

    Each frame is encoded to a staging file next to its final name, fsynced, read back and decoded; only
    when the decoded pixels equal the captured ones is it renamed to its final name, the folder fsynced,
    and its journal line (SHA-256 and size of the bytes read back) appended and fsynced. Any failure
    removes the staging file, leaves the journal as it was, and raises `SessionWriteError`.
    """

    # the frame encoder and the journal's write(2): seams for fault-injection tests (a disk that fills up)
    encode: Callable[..., None] = staticmethod(write_image)
    journal_write: Callable[[int, memoryview], int] = staticmethod(os.write)

    def __init__(self, root: Path, manifest: dict[str, Any], plan: Plan, done: int,
                 lock: SessionLock | None = None, resume_hint: str | None = None) -> None:
        self.root = root
        self.manifest = manifest
        self.plan = plan
        self.done = done  # frames already in place; the next frame to capture
        self.lock = lock
        self.resume_hint = resume_hint or f"rig capture --resume {root}"
        self.failed: BaseException | None = None
        self.holes: list[int] = []  # journaled frames found damaged, before good ones: `repairer` retakes them
        try:
            self._journal: int | None = os.open(root / JOURNAL, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW
                                                | os.O_CLOEXEC)
            self._journal_size = os.fstat(self._journal).st_size
        except OSError as exc:
            raise SessionWriteError(f"{root}: cannot open {JOURNAL} for writing ({exc.strerror})") from None

    @classmethod
    def create(cls, root: str | Path, plan: Plan, extra: dict[str, Any], overwrite: bool = False,
               source: str | Path | None = None, purpose: str = "capture",
               resume_hint: str | None = None) -> SessionWriter:
        """A new session at `root` (with `overwrite`, replacing the session there). `source`: a session
        this one is made from (replay), which an overwrite must never delete."""
        r = Path(root)
        check_position_names(plan, str(r))
        if r.is_symlink():
            raise SessionError(f"{r}: is a symbolic link; give the session folder itself")
        if r.exists() and not r.is_dir():
            raise SessionError(f"{r}: exists and is not a folder; choose another --out")
        if source is not None and _contains(r, Path(source)):
            raise SessionError(f"{r}: is the session being replayed (or holds it); refusing to overwrite the "
                               "recording: choose another --out")
        cls._check_replaceable(r, overwrite)  # before the lock file: never litter a folder that is not ours
        try:
            r.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SessionWriteError(f"{r}: cannot create the session folder ({exc.strerror})") from None
        lock = SessionLock.acquire(r, exclusive=True, purpose=purpose)
        with _unlock_on_error(lock, "cannot start the session"):
            cls._check_replaceable(r, overwrite)  # again, now that no one else can change it
            if overwrite:
                for child in r.iterdir():
                    if child.name == LOCK:
                        continue
                    if child.is_dir() and not child.is_symlink():
                        shutil.rmtree(child)
                    else:
                        child.unlink()
            manifest = {"schema": SCHEMA, "software": f"cbm-rig {__version__}", "status": "incomplete",
                        **plan_to_manifest(plan), **extra}
            atomic_write_text(r / MANIFEST, json.dumps(manifest, indent=1))
            fd = os.open(r / JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o666)
            os.fsync(fd)
            os.close(fd)
            fsync_dir(r)
            fsync_dir(r.parent)
            return cls(r, manifest, plan, 0, lock, resume_hint)

    @staticmethod
    def _check_replaceable(r: Path, overwrite: bool) -> None:
        if not r.is_dir():
            return
        if not any(c.name != LOCK for c in r.iterdir()):
            return
        if not overwrite:
            raise SessionError(f"{r}: folder exists and is not empty (use --resume to continue it, or "
                               "--overwrite to replace it)")
        if not (r / MANIFEST).is_file() or (r / MANIFEST).is_symlink():
            raise SessionError(f"{r}: refusing to overwrite a folder that is not a session")

    @classmethod
    def open_for_resume(cls, root: str | Path, resume_hint: str | None = None) -> tuple[SessionWriter, list[str]]:
        """Lock the session and verify every journaled frame; returns the writer positioned after the last
        good journaled frame (the end, when all are good), with `holes`: the damaged frames before it, which
        `repairer` retakes; and notes on what was dropped or found (torn journal lines, missing or corrupt
        frames). A complete session with a damaged frame becomes incomplete until it is repaired."""
        r = Path(root)
        read_manifest(r)  # a clear error for a folder that is not a session, before a lock file appears
        lock = SessionLock.acquire(r, exclusive=True, purpose="resume")
        with _unlock_on_error(lock, "cannot prepare the session for resuming"):
            hint = resume_hint or f"rig capture --resume {r}"
            _refuse_symlinks(r, f"resume with: {hint}")
            m = read_manifest(r)
            plan = plan_from_manifest(m, str(r))
            check_position_names(plan, str(r / MANIFEST))
            frames = plan.frames()
            notes: list[str] = []
            jpath = r / JOURNAL
            lines, torn = _journal_lines(jpath)
            good, bad = 0, []
            for n, file, why in _checked_lines(r, lines, frames):
                if file is None:
                    notes.append(f"journal line {n + 1} {why}; dropped with all after it")
                    break
                good += 1
                if why is not None:
                    bad.append(n)
                    notes.append(f"frame {file} {why} (missing or corrupt); retaking it")
            else:
                if torn:
                    notes.append(f"journal line {len(lines) + 1} torn (crash while writing it); dropped")
            while bad and bad[-1] == good - 1:  # damage at the end: dropped, the capture retakes it in order
                bad.pop()
                good -= 1
            if (good < len(frames) or bad) and m.get("status") == "complete":
                m["status"] = "incomplete"
                atomic_write_text(r / MANIFEST, json.dumps(m, indent=1))
                notes.append(f"the session was marked complete but {len(bad) + len(frames) - good} frame(s) "
                             "need retaking; repairing it")
            if not jpath.is_file():
                notes.append(f"{JOURNAL} missing; retaking every frame")
            if good != len(lines) or torn or not jpath.is_file():
                kept = b"".join(raw + b"\n" for raw in lines[:good])
                atomic_write_bytes(jpath, kept)
            frames_dir = r / "frames"
            for stray in frames_dir.glob("*/.*") if frames_dir.is_dir() else ():  # temporaries cut short
                if stray.is_file():
                    stray.unlink(missing_ok=True)
            w = cls(r, m, plan, good, lock, resume_hint)
            w.holes = bad
            return w, notes

    def _frame_folder(self, folder: Path) -> None:
        """Make frames/<position>/ (fsyncing each new directory entry), refusing symbolic links."""
        here = self.root
        for part in folder.relative_to(self.root).parts:
            parent, here = here, here / part
            if here.is_symlink():
                raise SessionError(f"{self.root}: {here.relative_to(self.root)} is a symbolic link; a session "
                                   f"keeps its frames inside its own folder (replace the link, then "
                                   f"{self.resume_hint})")
            if not here.is_dir():
                here.mkdir()
                fsync_dir(parent)

    def write_frame(self, spec: FrameSpec, img: np.ndarray) -> None:
        if spec.index != self.done:
            raise SessionError(f"{self.root}: frame {spec.index} written out of order (expected {self.done})")
        _crash_point("before-frame", spec.index)
        path, line = self._put(spec, img)
        _crash_point("after-frame", spec.index)
        if os.environ.get("CBM_RIG_CRASH_AT") == f"mid-journal:{spec.index}":
            assert self._journal is not None
            os.write(self._journal, line[: len(line) // 2])
            os.fsync(self._journal)
            _crash_point("mid-journal", spec.index)
        try:
            self._append(line)
        except OSError as exc:
            with contextlib.suppress(OSError):  # whole, but not journaled: resume retakes it anyway
                path.unlink()
            self.failed = exc
            raise SessionWriteError(self._failure(spec, exc)) from None
        self.done += 1

    def _put(self, spec: FrameSpec, img: np.ndarray) -> tuple[Path, bytes]:
        """Store one frame at its final name, verified; returns its path and its journal line."""
        if self.failed is not None:
            raise SessionError(f"{self.root}: frame {spec.index} after a failed write") from self.failed
        path = self.root / spec.file
        staged = path.with_name(f".{path.stem}.staged{path.suffix}")
        try:
            self._frame_folder(path.parent)
            if os.environ.get("CBM_RIG_CRASH_AT") == f"mid-frame:{spec.index}":
                # what a kill in the middle of encoding leaves: a partial temporary next to the frame
                with open(path.parent / f".{path.stem}.partial{path.suffix}", "wb") as f:
                    f.write(img.tobytes()[: img.nbytes // 2])
                    f.flush()
                    os.fsync(f.fileno())
                _crash_point("mid-frame", spec.index)
            if path.is_symlink():
                raise SessionError(f"{self.root}: {spec.file} is a symbolic link; refusing to write through it")
            digest, size = self._store(staged, img)
            os.replace(staged, path)
            fsync_dir(path.parent)
        except (OSError, InputError, _ReadBackError) as exc:
            self._discard(staged)
            self.failed = exc
            raise SessionWriteError(self._failure(spec, exc, img.nbytes)) from None
        except BaseException:
            self._discard(staged)
            raise
        entry = {"i": spec.index, "position": spec.key[0], "pattern": spec.key[1], "file": spec.file,
                 "sha256": digest, "bytes": size, "shape": list(img.shape), "dtype": str(img.dtype)}
        return path, (json.dumps(entry, separators=(",", ":")) + "\n").encode()

    def repairer(self) -> _Repair:
        """A writer for the sequencer that retakes the positions holding `holes` and replaces just those
        frames and their journal lines (the position's other frames are captured again and dropped)."""
        return _Repair(self)

    def _replace_line(self, spec: FrameSpec, img: np.ndarray) -> None:
        """Retake one journaled frame: store it verified, then rewrite the journal with its new line."""
        _, line = self._put(spec, img)
        jpath = self.root / JOURNAL
        try:
            lines = jpath.read_bytes().split(b"\n")
            lines[spec.index] = line.rstrip(b"\n")
            atomic_write_bytes(jpath, b"\n".join(lines))
            if self._journal is not None:  # the rewrite is a new file: append to that one from now on
                os.close(self._journal)
            self._journal = os.open(jpath, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC)
            self._journal_size = os.fstat(self._journal).st_size
        except OSError as exc:
            self.failed = exc
            raise SessionWriteError(self._failure(spec, exc)) from None
        self.holes.remove(spec.index)

    def _store(self, staged: Path, img: np.ndarray) -> tuple[str, int]:
        """Encode `img` to `staged`, fsynced, then read it back: the SHA-256 and size of the bytes on disk,
        once they decode to exactly `img`."""
        # verify=False: the read-back below decodes the staged bytes once, for the size, checksum and pixels
        self.encode(staged, img, compression="none" if staged.suffix == ".tif" else None, verify=False)
        with open(staged, "rb") as f:
            data = f.read()
            if len(data) != os.fstat(f.fileno()).st_size:
                raise _ReadBackError("short read")
        try:
            back = read_image(staged)
        except InputError:
            raise _ReadBackError("the frame read back is not a whole image") from None
        want = np.ascontiguousarray(img)
        if back.size != want.size or back.dtype != want.dtype or not np.array_equal(back.reshape(want.shape),
                                                                                      want):
            raise _ReadBackError("the frame read back differs from what was captured")
        return hashlib.sha256(data).hexdigest(), len(data)

    def _append(self, line: bytes) -> None:
        """Append one journal line and fsync it; on any failure cut the journal back to what it was."""
        fd = self._journal
        if fd is None:
            raise OSError(errno.EBADF, "journal closed")
        try:
            view = memoryview(line)
            while view:
                n = self.journal_write(fd, view)
                if n <= 0:
                    raise OSError(errno.EIO, "journal write made no progress")
                view = view[n:]
            os.fsync(fd)
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self._journal_size)
                os.fsync(fd)
            raise
        self._journal_size += len(line)

    @staticmethod
    def _discard(staged: Path) -> None:
        for p in (staged, *staged.parent.glob(f".{staged.stem}.*")):
            with contextlib.suppress(OSError):
                p.unlink()

    def _failure(self, spec: FrameSpec, exc: BaseException, nbytes: int = 0) -> str:
        if isinstance(exc, OSError) and exc.errno is not None:
            reason = os.strerror(exc.errno)
        else:
            reason = str(exc) if isinstance(exc, _ReadBackError) else "the image writer failed"
            with contextlib.suppress(OSError):
                if shutil.disk_usage(self.root).free < max(1 << 20, 4 * nbytes):
                    reason = f"{os.strerror(errno.ENOSPC)} ({reason})"
        kept = f"the session is intact up to frame {self.done - 1}" if self.done else "no frame is stored yet"
        return (f"{self.root}: could not store frame {spec.index} ({spec.file}): {reason}; nothing of it was "
                f"kept and {kept}. Free space (or fix the disk), then continue with: {self.resume_hint}")

    def set_status(self, status: str, **extra: Any) -> None:
        # re-read first: a calibration recorded into the manifest meanwhile must not be lost
        with contextlib.suppress(SessionError):
            on_disk = read_manifest(self.root)
            for key, value in on_disk.items():
                if key == "calibration" or key not in self.manifest:
                    self.manifest[key] = value
            if on_disk == {**self.manifest, "status": status, **extra}:
                return  # nothing to change (an incomplete session after a failed write stays so)
        self.manifest["status"] = status
        self.manifest.update(extra)
        try:
            atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1))
        except OSError as exc:
            if self.failed is not None:
                return  # the first failure is the one to report; the manifest already says incomplete
            self.failed = exc
            raise SessionWriteError(f"{self.root}: could not record the session as {status} in {MANIFEST} "
                                    f"({exc.strerror}); free space, then: {self.resume_hint}") from None

    def close(self) -> None:
        """End the journal (the lock stays until `release`: a fit after capture still owns the folder)."""
        if self._journal is not None:
            fd, self._journal = self._journal, None
            try:
                os.close(fd)
            except OSError as exc:
                if self.failed is None:
                    self.failed = exc
                    raise SessionWriteError(f"{self.root}: closing {JOURNAL} failed ({exc.strerror}); "
                                            f"check with: rig verify {self.root}") from None

    def release(self) -> None:
        """Close the journal and free the session's lock."""
        with contextlib.suppress(SessionError):
            self.close()
        if self.lock is not None:
            self.lock.release()


class _Repair(SessionWriter):
    """The sequencer's writer while `SessionWriter.repairer` retakes damaged frames: its plan holds only the
    positions (and the ambient frame) with holes; the status, journal and lock stay the main writer's."""

    def __init__(self, main: SessionWriter) -> None:  # no journal of its own, so no super().__init__
        frames = main.plan.frames()
        holes = [frames[i] for i in main.holes]
        names = {f.position.name for f in holes if f.position is not None}
        self.main = main
        self.root, self.manifest, self.resume_hint = main.root, main.manifest, main.resume_hint
        self.plan = replace(main.plan, positions=tuple(p for p in main.plan.positions if p.name in names),
                            ambient=any(f.position is None for f in holes))
        self.done, self.lock, self.failed, self.holes = 0, None, None, []
        self._journal = None
        self._by_key = {f.key: f for f in frames}
        self.repaired: list[str] = []

    def write_frame(self, spec: FrameSpec, img: np.ndarray) -> None:
        if spec.index != self.done:
            raise SessionError(f"{self.root}: frame {spec.index} written out of order (expected {self.done})")
        orig = self._by_key[spec.key]
        if orig.index in self.main.holes:
            self.main._replace_line(orig, img)
            self.repaired.append(orig.file)
        self.done += 1

    def set_status(self, status: str, **extra: Any) -> None:
        """The main writer decides the status once the rest is captured."""

    def close(self) -> None:
        """The journal is the main writer's."""

    def release(self) -> None:
        """The lock is the main writer's."""


class _ReadBackError(Exception):
    """A frame read back from disk is not what was written."""


def _contains(outer: Path, inner: Path) -> bool:
    """Whether `inner` is `outer` or lies inside it (symbolic links resolved)."""
    try:
        o, i = outer.resolve(), inner.resolve()
    except OSError:
        return False
    return i == o or o in i.parents


def read_manifest(root: str | Path) -> dict[str, Any]:
    r = Path(root)
    mp = r / MANIFEST
    if not r.is_dir():
        if r.exists():
            raise SessionError(f"{r}: not a session folder (it is a file)")
        raise SessionError(f"{r}: no such session folder")
    if mp.is_symlink():
        raise SessionError(f"{mp}: is a symbolic link; a session keeps its files inside its own folder")
    if not mp.is_file():
        raise SessionError(f"{r}: not a session (no {MANIFEST})")
    m = read_json_object(mp, SessionError)
    if m.get("schema") != SCHEMA:
        raise SessionError(f"{mp}: schema: expected {SCHEMA!r}, got {m.get('schema')!r}")
    return m


# ------------------------------------------------------------------------------------------ verifying


@dataclass
class Verification:
    """What `verify_session` found: the plan's frame count, the frames in place, and each problem."""

    root: Path
    frames_total: int
    frames_ok: int
    status: str
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_session(root: str | Path, lock: bool = True) -> Verification:
    """Check every frame of a session against its journal.

    Parameters
    ----------
    root : str or Path
        The session folder.
    lock : bool
        Hold the session's shared lock while checking (False when the caller already holds a lock).

    Returns
    -------
    Verification
        The problems found, one line each: frames missing, of the wrong size or SHA-256; journal lines torn,
        unreadable, duplicated, out of order or not matching the plan; files in frames/ the journal does not
        name; symbolic links; frames of the plan not journaled (or, for an incomplete session, how to
        finish it).
    """
    r = Path(root)
    m = read_manifest(r)
    plan = plan_from_manifest(m, str(r))
    held = SessionLock.acquire(r, exclusive=False, purpose="verify") if lock else None
    try:
        frames = plan.frames()
        problems = [f"{link}: symbolic link (not allowed in a session)" for link in session_symlinks(r)]
        lines, torn = _journal_lines(r / JOURNAL)
        if not (r / JOURNAL).is_file():
            problems.append(f"{JOURNAL}: missing")
        journaled: set[str] = set()
        ok = 0
        for n, file, bad in _checked_lines(r, lines, frames):
            if file is not None:
                journaled.add(file)
            if bad is None:
                ok += 1
            else:
                problems.append(f"{JOURNAL}:{n + 1}: {bad}" if file is None else f"{file}: {bad}")
        if torn:
            problems.append(f"{JOURNAL}:{len(lines) + 1}: torn (a write cut short)")
        missing = [f.file for f in frames[len(lines):]]
        status = str(m.get("status"))
        if missing:
            if status == "complete":
                problems.append(f"{len(missing)} frame(s) of the plan not journaled: "
                                f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
            else:
                problems.append(f"incomplete: {len(lines)} of {len(frames)} frames; finish with: "
                                f"rig capture --resume {r}")
        fdir = r / "frames"
        if fdir.is_dir():
            for dirpath, _, filenames in os.walk(fdir):
                for name in filenames:
                    rel = str((Path(dirpath) / name).relative_to(r))
                    if rel not in journaled and not (Path(dirpath) / name).is_symlink():
                        problems.append(f"{rel}: not in the journal")
        return Verification(r, len(frames), ok, status, problems)
    finally:
        if held is not None:
            held.release()


def merge_exposures(raw: dict[str, np.ndarray], pattern_ids: list[str], exposures: tuple[float, ...]
                    ) -> dict[str, np.ndarray]:
    """Frames by frame id -> float32 frames by pattern id (full scale 1, in units of exposure 1): a plain
    conversion without brackets, else each bracket merged into one linear frame (clipped exposures left out;
    where every exposure clipped, the pixel stays at full scale so separation masks it as saturated)."""
    if len(exposures) <= 1:
        return {p: to_float(raw[p]) for p in pattern_ids if p in raw}
    from cbm.radiometry import merge_brackets

    out: dict[str, np.ndarray] = {}
    for p in pattern_ids:
        ids = [f"{p}_x{e:g}" for e in exposures]
        if all(i in raw for i in ids):
            merged, ok = merge_brackets(np.stack([to_float(raw[i]) for i in ids]), np.asarray(exposures))
            out[p] = np.where(ok[..., None], merged, np.float32(1.0)).astype(np.float32)
    return out


@dataclass
class SessionData:
    """A session read back for fitting and replay. Frames are loaded lazily, as float32 full scale 1."""

    root: Path
    manifest: dict[str, Any]
    plan: Plan
    entries: dict[tuple[str, str], dict[str, Any]]
    verify: bool = True  # check each frame's size and SHA-256 against the journal as it is read
    lock: SessionLock | None = field(default=None, repr=False)
    _verified: set[str] = field(default_factory=set, repr=False)

    @property
    def complete(self) -> bool:
        return self.manifest.get("status") == "complete"

    @property
    def position_names(self) -> list[str]:
        return [p.name for p in self.plan.positions]

    @property
    def light_dirs(self) -> np.ndarray:
        """(N, 3) light directions: calibrated ones when the manifest has them, else nominal."""
        cal = self.manifest.get("calibration", {}).get("light_dirs")
        if cal is not None:
            return np.asarray(cal, np.float64)
        return np.asarray([p.light_dir for p in self.plan.positions])

    def has(self, position: str, pattern: str) -> bool:
        if len(self.plan.exposures) > 1:
            return all((position, f"{pattern}_x{e:g}") in self.entries for e in self.plan.exposures)
        return (position, pattern) in self.entries

    def frame_path(self, position: str, pattern: str) -> Path:
        e = self.entries.get((position, pattern))
        if e is None:
            raise SessionError(f"{self.root}: no frame for position {position!r}, pattern {pattern!r}")
        return self.root / e["file"]

    def raw_frame(self, position: str, frame_id: str) -> np.ndarray:
        """One recorded frame as stored (a bracketed frame's id names its exposure: checker_03_x4), checked
        against its journal entry first (size, SHA-256) unless the session was read with verify=False."""
        path = self.frame_path(position, frame_id)
        e = self.entries[(position, frame_id)]
        if self.verify and e["file"] not in self._verified:
            bad = check_frame(self.root, e["file"], e["bytes"], e["sha256"])
            if bad is not None:
                raise SessionError(f"{self.root}: frame {e['file']} {bad}; the recording is damaged (list the "
                                   f"damage with: rig verify {self.root}; retake it with: rig capture "
                                   f"--resume {self.root})")
            self._verified.add(e["file"])
        return read_image(path)

    def close(self) -> None:
        """Free the shared lock (also freed when the process ends)."""
        if self.lock is not None:
            self.lock.release()

    def frame(self, position: str, pattern: str) -> np.ndarray:
        """The linear float frame of a pattern (an exposure bracket merged into one)."""
        ex = self.plan.exposures
        if len(ex) <= 1:
            return to_float(self.raw_frame(position, pattern))
        raw = {f"{pattern}_x{e:g}": self.raw_frame(position, f"{pattern}_x{e:g}") for e in ex}
        return merge_exposures(raw, [pattern], ex)[pattern]

    def checker_ids(self) -> list[str]:
        return [p.id for p in self.plan.patterns.patterns()]

    def stack(self, position: str) -> np.ndarray:
        """(K, H, W, C) float32 checkerboard frames of one position."""
        return np.stack([self.frame(position, pid) for pid in self.checker_ids()])

    def ambient(self) -> np.ndarray | None:
        return self.frame("", "off") if self.has("", "off") else None

    def position_frames(self, position: str) -> dict[str, np.ndarray]:
        """Float frames by pattern id (checkers, white, black) of one position, brackets merged."""
        ids = [*self.checker_ids(), "white", "black"]
        return {p: self.frame(position, p) for p in ids}


def read_session(root: str | Path, require_complete: bool = False, verify: bool = True,
                 lock: bool = True) -> SessionData:
    """Read a session's manifest and journal (frames load lazily).

    Parameters
    ----------
    root : str or Path
        The session folder.
    require_complete : bool
        Refuse an incomplete session (with the command that finishes it).
    verify : bool
        Refuse symbolic links in the session, and check every frame against its journal entry (size and
        SHA-256) when it is read, so a damaged frame is an error naming it, never a silent misfit.
    lock : bool
        Hold the session's shared lock while the returned object lives (or until its ``close``), so no
        writer or ``--overwrite`` changes it meanwhile.

    Returns
    -------
    SessionData
    """
    r = Path(root)
    m = read_manifest(r)
    plan = plan_from_manifest(m, str(r))
    held = SessionLock.acquire(r, exclusive=False, purpose="read") if lock else None
    try:
        if verify:
            _refuse_symlinks(r)
        jpath = r / JOURNAL
        if not jpath.is_file() or jpath.is_symlink():
            raise SessionError(f"{r}: no {JOURNAL}")
        frames = plan.frames()
        entries: dict[tuple[str, str], dict[str, Any]] = {}
        lines, _torn = _journal_lines(jpath)  # a torn last line: the session is incomplete
        for n, raw in enumerate(lines):
            e, why = _journal_entry(raw, n, frames)
            if e is None:
                raise SessionError(f"{jpath}:{n + 1}: journal line {why} (see: rig verify {r})")
            entries[(e["position"], e["pattern"])] = e
        if require_complete and m.get("status") != "complete":
            raise SessionError(f"{r}: session is {m.get('status')} ({len(entries)} of "
                               f"{len(frames)} frames); finish it with: rig capture --resume {r}")
    except BaseException:
        if held is not None:
            held.release()
        raise
    return SessionData(r, m, plan, entries, verify=verify, lock=held)
