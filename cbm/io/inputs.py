"""Reading what `cbm fit` and `cbm eval` take as INPUT into a `cbm.data.FitInput`:

- an ``.lp`` of ordinary images (plain RTI: no separation, ``global_`` None). 8-bit sRGB images (JPEG,
  untagged PNG) are decoded to linear and the FitInput records ``encoding="srgb"``; a DiLiGenT-style
  ``light_intensities.txt`` beside the ``.lp`` divides each image by its light's intensity;
- an ``.lp`` whose entries are *folders* of pattern frames (``white.*``, ``black.*``, optional ``off.*``
  and the shifted checkerboards, all other images in the folder): each folder is separated with
  ``cbm.separation.separate``;
- a session folder (``rig`` capture): read with ``cbm.io.session.read_session`` and separated per position
  by ``cbm.io.session_components.session_components`` (the recorded dark, flat and response applied);
- the output folder of ``cbm separate`` (``direct.lp``, ``global.lp``, ``mask/<name>.png`` reason bits,
  0 = valid): the components as they were separated.

Saturated samples (>= 0.998 full scale in integer inputs) are marked invalid.
"""

from __future__ import annotations

import functools
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from cbm.data import FitInput, all_below, make_fit_input
from cbm.errors import InputError
from cbm.fitspace import lookup
from cbm.io.images import read_image, srgb_to_linear, to_float
from cbm.lightcheck import pixel_warnings

IMAGE_EXT = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")
SATURATION = 0.998


def read_stack(paths: list[Path], workers: int | None = None,
               rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Images -> (N, H, W, C) linear float32, saturation mask (N, H, W) True = valid, encoding.

    ``rows=(y0, y1)``: only those scanlines of every image (a band of a distributed fit), decoded the same.

    Each file is opened once and decoded straight into its slot of one preallocated stack, on ``workers``
    threads (default: one per available CPU; the decoders release the GIL). 8-bit values go through a
    256-entry table (sRGB -> linear), 16-bit ones are scaled: the values are bitwise those of
    ``srgb_to_linear(to_float(raw))`` / ``to_float(raw)``. The first bad file in ``paths`` order is the one
    named in the error.
    """
    stack, valid, enc, _ = read_stack_stored(paths, workers, rows, keep=False)
    return stack, valid, enc


def read_stack_stored(paths: list[Path], workers: int | None = None, rows: tuple[int, int] | None = None, *,
                      keep: bool = True) -> tuple[np.ndarray, np.ndarray, str, np.ndarray | None]:
    """:func:`read_stack`, and the 8-bit codes the files stored (N, H, W, C) uint8 when they are 8-bit
    and ``keep`` (else None): the stack is ``_table8(encoding)[0][codes]``, bitwise."""
    from cbm.direct_base import available_cpus
    from cbm.io.images import _native_stderr_held, read_image_unheld

    if not paths:
        raise InputError("no images to read")
    with _native_stderr_held():
        first, enc = read_image_unheld(paths[0], rows)
    stack = np.empty((len(paths), *first.shape), np.float32)
    valid = np.empty((len(paths), *first.shape[:2]), bool)
    codes = np.empty(stack.shape, np.uint8) if keep and first.dtype == np.uint8 else None
    warned: list[list[str]] = [[] for _ in paths]
    mixed = [False]

    def one(i: int) -> None:
        p = paths[i]
        raw, e = (first, enc) if i == 0 else read_image_unheld(p, rows)
        warned[i] = check_frame(p, raw, e, paths[0].name, first.shape, enc)
        _to_linear_into(raw, enc, stack[i], valid[i])
        if codes is not None:
            if raw.dtype == np.uint8:
                codes[i] = raw
            else:
                mixed[0] = True  # one file of more than 8 bits: no set of codes decodes to the stack

    n_workers = max(1, min(len(paths), available_cpus() if workers is None else workers))
    with _native_stderr_held():
        if n_workers == 1:
            for i in range(len(paths)):
                one(i)
        else:
            with ThreadPoolExecutor(n_workers) as ex:
                for _ in ex.map(one, range(len(paths))):  # in order: the first failure is re-raised
                    pass
    for w in (w for ws in warned for w in ws):
        logging.getLogger("cbm").warning("warning: %s", w)
    return stack, valid, enc, None if mixed[0] else codes


def check_frame(p: Path, raw: np.ndarray, enc: str, first_name: str, shape: tuple[int, ...],
                first_enc: str) -> list[str]:
    """One decoded image of a capture against its first one (``first_name``: ``shape``, ``first_enc``): an
    InputError naming ``p`` for another encoding or shape; else its pixel warnings."""
    if enc != first_enc:  # refused, not guessed: see docs/decisions/inputs.md
        raise InputError(f"{p}: {enc}-encoded, but {first_name} is {first_enc}: one capture's "
                         "images must share one encoding (convert them alike)")
    warned = pixel_warnings(p.name, raw)
    if raw.shape != shape:
        raise InputError(f"{p}: image is {raw.shape}, the first one was {tuple(shape)}")
    return warned


@functools.cache
def _table8(enc: str) -> tuple[np.ndarray, int]:
    """The 256 float32 values of 8-bit codes in ``enc`` and the first saturated code."""
    f = to_float(np.arange(256, dtype=np.uint8))
    lut = srgb_to_linear(f) if enc == "srgb" else f
    return lut, int(np.argmax(f >= SATURATION))


def _to_linear_into(raw: np.ndarray, enc: str, out: np.ndarray, valid: np.ndarray) -> None:
    """One decoded image -> linear float32 in ``out`` and its saturation mask in ``valid`` (in place)."""
    if raw.dtype == np.uint8:
        lut, sat = _table8(enc)
        lookup(raw, lut, out=out)  # a table copy, several times np.take's speed
        all_below(raw, sat, out=valid)
        return
    if raw.dtype == np.uint16 and enc != "srgb":
        np.divide(raw, np.float32(65535.0), out=out)  # what to_float does, without its temporary
        all_below(raw, _SAT16, out=valid)
        return
    f = to_float(raw)
    integer = raw.dtype in (np.uint8, np.uint16)
    valid[...] = np.asarray(~(f >= SATURATION).any(axis=-1)) if integer else True
    out[...] = srgb_to_linear(f) if enc == "srgb" else f


_SAT16 = int(np.argmax(to_float(np.arange(65536, dtype=np.uint16)) >= SATURATION))


def _folder_frames(folder: Path) -> dict[str, Path]:
    return {q.stem.lower(): q for q in sorted(folder.iterdir()) if q.suffix.lower() in IMAGE_EXT}


def _separate_folder(folder: Path, black_level: float | None) -> tuple[np.ndarray, ...]:
    from cbm.separation import separate

    frames = _folder_frames(folder)
    special = {k: frames.pop(k) for k in ("white", "black", "off", "ambient") if k in frames}
    if len(frames) < 2:
        raise InputError(f"{folder}: a pattern folder needs at least 2 checkerboard frames, "
                         f"found {len(frames)}")

    def rd(p: Path | None) -> np.ndarray | None:
        return None if p is None else to_float(read_image(p))

    stack = np.stack([to_float(read_image(p)) for p in frames.values()])
    sep = separate(stack, white=rd(special.get("white")), black=rd(special.get("black")),
                   ambient=rd(special.get("off", special.get("ambient"))), black_level=black_level)
    return sep.direct, sep.global_, sep.valid, sep.reasons


def read_lp_input(lp_path: str | os.PathLike[str], black_level: float | None = None) -> FitInput:
    """A FitInput from an ``.lp`` of images or of pattern folders."""
    from cbm.io.lp import apply_intensities, read_lp

    lp = read_lp(lp_path)
    folders = [p.is_dir() for p in lp.paths]
    if all(folders):
        parts = [_separate_folder(p, black_level) for p in lp.paths]
        d = np.stack([x[0] for x in parts])
        g = np.stack([x[1] for x in parts])
        v = np.stack([x[2] for x in parts])
        r = np.stack([x[3] for x in parts])
        d, g = apply_intensities(d, lp.intensities), apply_intensities(g, lp.intensities)
        return make_fit_input(lp.directions, d, g, v, "linear", lp.names, r)
    if any(folders):
        raise InputError(f"{lp_path}: mixes image files and pattern folders")
    for p in lp.paths:
        if not p.is_file():
            raise InputError(f"{lp_path}: image {p} listed but not found")
    stack, valid, enc, codes = read_stack_stored(list(lp.paths), keep=lp.intensities is None)
    if codes is not None:  # 8-bit files, nothing divided: the codes are what an encoded-space fit takes
        inp = make_fit_input(lp.directions, stack, None, valid, enc, lp.names, finite=True)
        return inp.with_stored(codes, _table8(enc)[0])
    stack = apply_intensities(stack, lp.intensities)
    return make_fit_input(lp.directions, stack, None, valid, enc, lp.names)


def read_session_input(root: str | os.PathLike[str], black_level: float | None = None) -> FitInput:
    """A FitInput from a rig session folder, separated per position."""
    from cbm.io.session import read_session
    from cbm.io.session_components import session_components

    session = read_session(Path(root), require_complete=True)
    inp = session_components(session, black_level=black_level).fit_input()
    return make_fit_input(inp.light_dirs, inp.direct, inp.global_, inp.valid, inp.encoding, inp.names,
                          inp.reasons)


def read_separated_input(folder: str | os.PathLike[str]) -> FitInput:
    """A FitInput from the output folder of ``cbm separate``."""
    from cbm.io.lp import read_lp

    f = Path(folder)
    dl, gl = read_lp(f / "direct.lp", intensities=False), read_lp(f / "global.lp", intensities=False)
    if len(dl) != len(gl) or not np.allclose(dl.directions, gl.directions, atol=1e-6):
        raise InputError(f"{f}: direct.lp and global.lp list different lights")
    d, _, _ = read_stack(list(dl.paths))
    g, _, _ = read_stack(list(gl.paths))
    reasons = np.zeros(d.shape[:3], np.uint8)
    for i, p in enumerate(dl.paths):
        mp = f / "mask" / f"{p.stem}.png"
        if mp.is_file():
            m = read_image(mp)
            if m.shape[:2] != d.shape[1:3]:
                raise InputError(f"{mp}: mask is {m.shape[:2]}, the components are {d.shape[1:3]}")
            reasons[i] = m[..., 0]
    names = tuple(Path(n).stem for n in dl.names)
    return make_fit_input(dl.directions, d, g, reasons == 0, "linear", names, reasons)


def read_input(path: str | os.PathLike[str], black_level: float | None = None) -> FitInput:
    """Dispatch on what ``path`` is: an ``.lp`` file, a ``cbm separate`` output or a session folder."""
    p = Path(path)
    if p.is_dir() and (p / "direct.lp").is_file() and (p / "global.lp").is_file():
        return read_separated_input(p)
    if p.is_dir():
        return read_session_input(p, black_level)
    if p.exists():  # a file, or a device or pipe that the .lp reader refuses in one line
        return read_lp_input(p, black_level)
    raise InputError(f"{p}: no such .lp file or session folder")
