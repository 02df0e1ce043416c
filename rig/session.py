"""Sessions on disk: one folder per capture, crash-safe.

    SESSION/
      manifest.json    schema, software, rig snapshot, positions, patterns, plan, simulation; status
      journal.jsonl    append-only, one line per frame: index, position, pattern, file, sha256, bytes
      frames/<position>/<pattern>.tif   lossless 16-bit TIFF or PNG (ambient frame: frames/ambient/off.tif)

Every frame file and the manifest are written atomically (temporary file, fsync, rename); a journal line is
appended and fsynced only after its frame is in place. After a crash at any instant, `open_for_resume`
keeps the longest prefix of journal lines whose frames exist with matching checksums, truncates the rest,
and the capture continues at the first missing frame. Frames are deterministic, so the finished session is
identical to an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbm.io.atomic import atomic_write_text
from cbm.io.images import read_image, to_float, write_image
from cbm.io.jsondoc import read_json_object
from rig import __version__
from rig.errors import SessionError
from rig.patterns import PatternConfig
from rig.plan import FrameSpec, Plan
from rig.positions import ResolvedPosition

SCHEMA = "cbm-rig.session/1"
MANIFEST = "manifest.json"
JOURNAL = "journal.jsonl"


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


class SessionWriter:
    """Writes one session. Create with `create` (new) or `open_for_resume` (continue)."""

    def __init__(self, root: Path, manifest: dict[str, Any], plan: Plan, done: int) -> None:
        self.root = root
        self.manifest = manifest
        self.plan = plan
        self.done = done  # frames already in place; the next frame to capture
        self._journal = open(root / JOURNAL, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())

    @classmethod
    def create(cls, root: str | Path, plan: Plan, extra: dict[str, Any],
               overwrite: bool = False) -> SessionWriter:
        r = Path(root)
        if r.exists() and any(r.iterdir()):
            if not overwrite:
                raise SessionError(f"{r}: folder exists and is not empty (use --resume to continue it, or "
                                   "--overwrite to replace it)")
            if not (r / MANIFEST).is_file():
                raise SessionError(f"{r}: refusing to overwrite a folder that is not a session")
            import shutil

            shutil.rmtree(r)
        r.mkdir(parents=True, exist_ok=True)
        manifest = {"schema": SCHEMA, "software": f"cbm-rig {__version__}", "status": "incomplete",
                    **plan_to_manifest(plan), **extra}
        atomic_write_text(r / MANIFEST, json.dumps(manifest, indent=1))
        (r / JOURNAL).touch()
        return cls(r, manifest, plan, 0)

    @classmethod
    def open_for_resume(cls, root: str | Path) -> tuple[SessionWriter, list[str]]:
        """Verify what is there; returns the writer positioned at the first missing frame, and notes on
        what was dropped (torn journal lines, missing or corrupt frames)."""
        r = Path(root)
        m = read_manifest(r)
        plan = plan_from_manifest(m, str(r))
        frames = plan.frames()
        notes: list[str] = []
        good: list[str] = []
        jpath = r / JOURNAL
        lines = jpath.read_text(encoding="utf-8").splitlines(keepends=True) if jpath.exists() else []
        for raw in lines:
            i = len(good)
            if not raw.endswith("\n"):
                notes.append(f"journal line {i + 1} torn (crash while writing it); dropped")
                break
            try:
                e = json.loads(raw)
            except json.JSONDecodeError:
                notes.append(f"journal line {i + 1} unreadable; dropped with all after it")
                break
            if i >= len(frames) or e.get("i") != i or e.get("file") != frames[i].file:
                notes.append(f"journal line {i + 1} does not match the plan; dropped with all after it")
                break
            f = r / e["file"]
            if not f.is_file() or f.stat().st_size != e.get("bytes") or sha256_file(f) != e.get("sha256"):
                notes.append(f"frame {e['file']} missing or corrupt (checksum); retaking it")
                break
            good.append(raw)
        if len(good) != len(lines):
            atomic_write_text(jpath, "".join(good))
        for stray in r.glob("frames/*/.*"):  # temporaries of a write cut short
            stray.unlink(missing_ok=True)
        w = cls(r, m, plan, len(good))
        return w, notes

    def write_frame(self, spec: FrameSpec, img: np.ndarray) -> None:
        if spec.index != self.done:
            raise SessionError(f"{self.root}: frame {spec.index} written out of order (expected {self.done})")
        _crash_point("before-frame", spec.index)
        path = self.root / spec.file
        if os.environ.get("CBM_RIG_CRASH_AT") == f"mid-frame:{spec.index}":
            # what a kill in the middle of encoding leaves: a partial temporary next to the frame
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path.parent / f".{path.stem}.partial{path.suffix}", "wb") as f:
                f.write(img.tobytes()[: img.nbytes // 2])
                f.flush()
                os.fsync(f.fileno())
            _crash_point("mid-frame", spec.index)
        write_image(path, img, compression="none" if path.suffix == ".tif" else None)
        _crash_point("after-frame", spec.index)
        entry = {"i": spec.index, "position": spec.key[0], "pattern": spec.key[1], "file": spec.file,
                 "sha256": sha256_file(path), "bytes": path.stat().st_size,
                 "shape": list(img.shape), "dtype": str(img.dtype)}
        line = json.dumps(entry, separators=(",", ":")) + "\n"
        if os.environ.get("CBM_RIG_CRASH_AT") == f"mid-journal:{spec.index}":
            self._journal.write(line[: len(line) // 2])
            self._journal.flush()
            os.fsync(self._journal.fileno())
            _crash_point("mid-journal", spec.index)
        self._journal.write(line)
        self._journal.flush()
        os.fsync(self._journal.fileno())
        self.done += 1

    def set_status(self, status: str, **extra: Any) -> None:
        # re-read first: a calibration recorded into the manifest meanwhile must not be lost
        with contextlib.suppress(SessionError):
            on_disk = read_manifest(self.root)
            for key, value in on_disk.items():
                if key == "calibration" or key not in self.manifest:
                    self.manifest[key] = value
        self.manifest["status"] = status
        self.manifest.update(extra)
        atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1))

    def close(self) -> None:
        if not self._journal.closed:
            self._journal.close()


def read_manifest(root: str | Path) -> dict[str, Any]:
    r = Path(root)
    mp = r / MANIFEST
    if not r.is_dir():
        raise SessionError(f"{r}: no such session folder")
    if not mp.is_file():
        raise SessionError(f"{r}: not a session (no {MANIFEST})")
    m = read_json_object(mp, SessionError)
    if m.get("schema") != SCHEMA:
        raise SessionError(f"{mp}: schema: expected {SCHEMA!r}, got {m.get('schema')!r}")
    return m


def merge_exposures(raw: dict[str, np.ndarray], pattern_ids: list[str], exposures: tuple[float, ...]
                    ) -> dict[str, np.ndarray]:
    """Frames by frame id -> float32 frames by pattern id (full scale 1, in units of exposure 1): a plain
    conversion without brackets, else each bracket merged into one linear frame (clipped exposures left out;
    where every exposure clipped, the pixel stays at full scale so separation masks it as saturated)."""
    if len(exposures) <= 1:
        return {p: to_float(raw[p]) for p in pattern_ids if p in raw}
    from calib.radiometry import merge_brackets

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
        """One recorded frame as stored (a bracketed frame's id names its exposure: checker_03_x4)."""
        return read_image(self.frame_path(position, frame_id))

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


def read_session(root: str | Path, require_complete: bool = False) -> SessionData:
    r = Path(root)
    m = read_manifest(r)
    plan = plan_from_manifest(m, str(r))
    entries: dict[tuple[str, str], dict[str, Any]] = {}
    jpath = r / JOURNAL
    if not jpath.is_file():
        raise SessionError(f"{r}: no {JOURNAL}")
    lines = jpath.read_text(encoding="utf-8", errors="replace").splitlines()  # bad bytes: a bad line below
    for n, raw in enumerate(lines):
        try:
            e = json.loads(raw)
            entries[(e["position"], e["pattern"])] = e
        except (json.JSONDecodeError, KeyError, TypeError):
            if n + 1 == len(lines):
                break  # a torn last line: the session is incomplete
            raise SessionError(f"{jpath}:{n + 1}: unreadable journal line") from None
    if require_complete and m.get("status") != "complete":
        raise SessionError(f"{r}: session is {m.get('status')} ({len(entries)} of "
                           f"{len(plan.frames())} frames); finish it with: rig capture --resume {r}")
    return SessionData(r, m, plan, entries)
