"""Light-position files (`.lp`, RTIBuilder / Relight / PTMfitter).

Format: an optional first line with the count N, then one row per image, ``filename x y z``, the vector
pointing from the surface to the light (x right, y up, z toward the camera). Filenames are relative to the
``.lp``'s folder.

The reader is tolerant of what is found in the wild: no count line, decimal commas (``0,5``), non-unit
vectors (normalized), more rows than the count (the first N are used), ``#`` comments and blank lines,
Windows paths (backslashes, drive letters: the base name is looked up beside the ``.lp``), CRLF and a UTF-8
BOM. A DiLiGenT-style ``light_intensities.txt`` beside the ``.lp`` (one ``r g b`` row per image) is read as
the per-light intensities; `apply_intensities` divides a stack by them.

Anything else that is wrong (a row that does not end in three numbers, a zero or non-finite vector, fewer
rows than the count, a count that is absurd) is an `InputError` naming the file and the line.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath

import numpy as np

from cbm.errors import InputError
from cbm.io.atomic import atomic_write_text
from cbm.io.bounded import read_bytes_bounded

INTENSITIES_NAME = "light_intensities.txt"
MAX_LIGHTS = 100_000  # more rows than any capture; a bigger count is a corrupt file, not a capture
MAX_FILE_BYTES = 64 * 1024 * 1024

_NUMBER = re.compile(r"^[+-]?(\d+([.,]\d*)?|[.,]\d+)([eE][+-]?\d+)?$")


@dataclass(frozen=True)
class LightPositions:
    """The content of a `.lp` file.

    Attributes
    ----------
    names : tuple of str
        The filenames as written in the file (after stripping).
    paths : tuple of Path
        The image paths resolved against the `.lp`'s folder.
    directions : (N, 3) float64 array
        Unit vectors from the surface to the light (x right, y up, z toward the camera).
    intensities : (N, 3) float64 array or None
        Per-light RGB intensities from a `light_intensities.txt` beside the file, else None.
    source : Path or None
        The file that was read.
    """

    names: tuple[str, ...]
    paths: tuple[Path, ...]
    directions: np.ndarray
    intensities: np.ndarray | None = None
    source: Path | None = None

    def __len__(self) -> int:
        return len(self.names)


def _parse_number(tok: str) -> float | None:
    if not _NUMBER.match(tok):
        return None
    return float(tok.replace(",", "."))


def _read_text(path: Path) -> list[str]:
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; expected a light-position file")
    raw = read_bytes_bounded(path, MAX_FILE_BYTES, "light-position file")
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    if b"\x00" in raw:
        raise InputError(f"{path}: binary data (NUL bytes) in a text file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")  # old Windows tools write cp1252 names; keep going, names stay readable
    return text.splitlines()


def _content_lines(lines: Sequence[str]) -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of lines that are neither blank nor comments."""
    out = []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if s and not s.startswith("#"):
            out.append((i, s))
    return out


def _resolve(folder: Path, name: str) -> Path:
    if "\\" in name or PureWindowsPath(name).drive:
        win = PureWindowsPath(name)
        if win.is_absolute() or win.drive:
            return folder / win.name  # RTIBuilder writes absolute Windows paths: the image is beside the .lp
        return folder.joinpath(*win.parts)
    p = Path(name)
    return p if p.is_absolute() else folder / p


def _unit_rows(vecs: np.ndarray, path: Path, linenos: Sequence[int]) -> np.ndarray:
    if not len(vecs):
        return vecs.reshape(0, 3)
    for k in range(len(vecs)):
        if not np.all(np.isfinite(vecs[k])):
            raise InputError(f"{path}:{linenos[k]}: light direction is not finite")
    # scale each row by its largest component first: 1e200 or 1e-200 must not overflow/underflow the norm
    big = np.abs(vecs).max(axis=1)
    zero = np.flatnonzero(big < 1e-300)
    if zero.size:
        raise InputError(f"{path}:{linenos[int(zero[0])]}: light direction is the zero vector")
    u = vecs / big[:, None]
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def read_lp(path: str | os.PathLike[str], *, intensities: bool = True) -> LightPositions:
    """Read a `.lp` file (see the module docstring for what is tolerated).

    Parameters
    ----------
    path : path of the `.lp` file.
    intensities : read a `light_intensities.txt` beside it when there is one.

    Returns
    -------
    LightPositions with unit `directions` of shape (N, 3).
    """
    p = Path(path)
    rows = _content_lines(_read_text(p))
    if not rows:
        raise InputError(f"{p}: no light positions (empty file)")
    count: int | None = None
    first_no, first = rows[0]
    toks = first.split()
    if len(toks) == 1 and re.fullmatch(r"\+?\d+", toks[0]):
        count = int(toks[0])
        if count <= 0 or count > MAX_LIGHTS:
            raise InputError(f"{p}:{first_no}: light count {count} is outside 1..{MAX_LIGHTS}")
        rows = rows[1:]
        if len(rows) < count:
            raise InputError(f"{p}: the count line says {count} lights but {len(rows)} rows follow")
        rows = rows[:count]  # surplus rows after the declared count are ignored, as RTIBuilder does
    elif len(rows) > MAX_LIGHTS:
        raise InputError(f"{p}: {len(rows)} rows is more than {MAX_LIGHTS} lights")
    names: list[str] = []
    vecs = np.empty((len(rows), 3), np.float64)
    linenos = []
    for k, (no, s) in enumerate(rows):
        toks = s.split()
        nums = [_parse_number(t) for t in toks[-3:]]
        if len(toks) < 4 or any(v is None for v in nums):
            raise InputError(f"{p}:{no}: expected 'filename x y z', got {s[:80]!r}")
        names.append(" ".join(toks[:-3]))  # a name may contain spaces: all before the last three numbers
        vecs[k] = [float(v) for v in nums]  # type: ignore[arg-type]
        linenos.append(no)
    dirs = _unit_rows(vecs, p, linenos)
    folder = p.parent
    paths = tuple(_resolve(folder, n) for n in names)
    inten = None
    ipath = folder / INTENSITIES_NAME
    if intensities and ipath.is_file():
        inten = read_intensities(ipath, len(names))
    return LightPositions(tuple(names), paths, dirs, inten, p)


def read_intensities(path: str | os.PathLike[str], n: int | None = None) -> np.ndarray:
    """Read DiLiGenT-style per-light intensities: one row ``r g b`` (or one value, grey) per light.

    Returns (N, 3) float64; `n`, when given, is the number of lights it must match.
    """
    p = Path(path)
    rows = _content_lines(_read_text(p))
    if n is not None and len(rows) < n:
        raise InputError(f"{p}: {len(rows)} intensity rows for {n} lights")
    if n is not None:
        rows = rows[:n]
    if len(rows) > MAX_LIGHTS:
        raise InputError(f"{p}: {len(rows)} rows is more than {MAX_LIGHTS} lights")
    out = np.empty((len(rows), 3), np.float64)
    for k, (no, s) in enumerate(rows):
        vals = [_parse_number(t) for t in s.replace(";", " ").split()]
        if len(vals) not in (1, 3) or any(v is None for v in vals):
            raise InputError(f"{p}:{no}: expected 'r g b' intensities, got {s[:80]!r}")
        v = np.array(vals, np.float64)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise InputError(f"{p}:{no}: intensities must be finite and positive, got {s[:80]!r}")
        out[k] = np.broadcast_to(v, 3)
    return out


def apply_intensities(stack: np.ndarray, intensities: np.ndarray | None) -> np.ndarray:
    """Divide a stack (N, H, W, C) by per-light intensities (N, 3) (C = 3, or C = 1 with their mean).

    Returns float32; with `intensities` None the stack is returned as float32 unchanged.
    """
    s = np.asarray(stack, np.float32)
    if intensities is None:
        return s
    inten = np.asarray(intensities, np.float32)
    if s.ndim != 4 or inten.shape != (s.shape[0], 3):
        raise ValueError(f"stack {s.shape} and intensities {inten.shape} do not match: "
                         "want (N, H, W, C) and (N, 3)")
    if s.shape[3] == 3:
        return s / inten[:, None, None, :]
    return s / inten.mean(axis=1)[:, None, None, None]


def write_lp(path: str | os.PathLike[str], names: Sequence[str], directions: np.ndarray) -> None:
    """Write a `.lp`: the count line, then ``name x y z`` rows with `.` decimals.

    Names must be ASCII without whitespace (RTIBuilder and older tools split on spaces); directions are
    normalized. The file is written atomically.
    """
    p = Path(path)
    d = np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] != len(names):
        raise ValueError(f"directions {d.shape} must be (N, 3) with N = {len(names)} names")
    if len(names) == 0:
        raise ValueError("no lights to write")
    for n in names:
        if not n or not n.isascii() or any(c.isspace() for c in n) or n.startswith("#"):
            raise InputError(f"{p}: image name {n!r} must be ASCII without spaces for a .lp file")
    norms = np.linalg.norm(d, axis=1)
    if not np.all(np.isfinite(norms)) or np.any(norms < 1e-9):
        raise ValueError("light directions must be finite and non-zero")
    d = d / norms[:, None]
    rows = [f"{n} {x:.9f} {y:.9f} {z:.9f}" for n, (x, y, z) in zip(names, d, strict=True)]
    lines = [str(len(names)), *rows]
    atomic_write_text(p, "\n".join(lines) + "\n", encoding="ascii")
