"""Image files through OpenImageIO: lossless 16-bit PNG/TIFF for frames, float EXR for components.

Writes are atomic (temporary file in the same folder, fsync, rename), so a crash never leaves a half
image under the final name.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError, as_environment_failure
from cbm.io.atomic import make_public


def _oiio():  # imported lazily: `import cbm` must stay light
    import OpenImageIO as oiio

    return oiio


@contextlib.contextmanager
def _native_stderr_held() -> Iterator[None]:
    """Hold what the native decoders print on file descriptor 2 (libpng's "libpng error: ..." lines) while
    the block runs; print it afterwards, unless the block raises InputError, whose one line says it all."""
    with _STDERR_LOCK:  # fd 2 is one per process: threads swap it one at a time
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):  # no fd 2 to hold
            saved = -1
        if saved < 0:
            yield
            return
        with _held_into(saved):
            yield


_STDERR_LOCK = threading.RLock()


@contextlib.contextmanager
def _held_into(saved: int) -> Iterator[None]:
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        failed = False
        try:
            yield
        except InputError:
            failed = True
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if not failed and os.fstat(held.fileno()).st_size:
                held.seek(0)
                with contextlib.suppress(OSError):
                    os.write(2, held.read())


def _first_line(text: str) -> str:
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as (H, W, C) in its stored dtype (uint8, uint16 or float32)."""
    with _native_stderr_held():
        return read_image_unheld(path)[0]


def read_image_unheld(path: str | os.PathLike[str],
                      rows: tuple[int, int] | None = None) -> tuple[np.ndarray, str]:
    """One open of ``path``: its pixels as :func:`read_image` gives them and its :func:`image_encoding`.

    Safe to call from several threads at once (the decoders release the GIL); unlike :func:`read_image` it
    does not hold the native decoders' stderr lines, so a caller reading many files holds them once around
    the whole batch (``with _native_stderr_held(): ...``). ``rows=(y0, y1)`` reads only those scanlines
    (a band of a tiled fit), ``(y1 - y0, W, C)``.
    """
    oiio = _oiio()
    p = str(path)
    if not os.path.isfile(p):
        raise InputError(f"{p}: no such image file")
    inp = oiio.ImageInput.open(p)
    if inp is None:
        raise InputError(f"{p}: not a readable image ({_first_line(oiio.geterror()) or 'unknown format'})")
    try:
        spec = inp.spec()
        enc = _spec_encoding(oiio, spec)
        fmt = {oiio.UINT8: "uint8", oiio.UINT16: "uint16"}.get(spec.format.basetype, "float")
        if rows is None:
            arr = inp.read_image(0, 0, 0, spec.nchannels, fmt)
        else:
            arr = inp.read_scanlines(0, 0, spec.y + int(rows[0]), spec.y + int(rows[1]), 0, 0, spec.nchannels, fmt)
        if arr is None:
            raise InputError(f"{p}: truncated or corrupt image ({_first_line(inp.geterror())})")
    finally:
        inp.close()
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.dtype == np.float64:
        arr = arr.astype(np.float32)
    return arr, enc


def _spec_encoding(oiio: Any, spec: Any) -> str:
    cs = str(spec.get_string_attribute("oiio:ColorSpace", "")).lower()
    if "linear" in cs:
        return "linear"
    return "srgb" if spec.format.basetype == oiio.UINT8 else "linear"


def image_encoding(path: str | os.PathLike[str]) -> str:
    """'srgb' for 8-bit JPEG/PNG that declare (or default to) sRGB, else 'linear'."""
    oiio = _oiio()
    with _native_stderr_held():
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise InputError(f"{path}: not a readable image ({_first_line(oiio.geterror()) or 'unknown format'})")
        try:
            return _spec_encoding(oiio, inp.spec())
        finally:
            inp.close()


def write_image(path: str | os.PathLike[str], img: np.ndarray, *, fsync: bool = True,
                compression: str | None = None, verify: bool = True) -> None:
    """Write (H, W[, C]) uint8/uint16/float32 atomically. The format comes from the extension.

    compression: e.g. "none" (TIFF: fastest), "zip", "lzw"; None = the format's default (EXR: zip).
    verify: read the temporary file back before renaming it into place (the same size; the same pixels where
    the format stores the array's type losslessly): an encoder that hits a full disk may report success and
    leave a short file.
    Files carry no timestamp, so the same pixels always give the same bytes.

    Raises
    ------
    EnvironmentFailure
        The file could not be written (disk full, read-only folder, no permission); names ``path``, never
        the temporary file.
    """
    p = Path(path)
    a = np.ascontiguousarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.dtype not in (np.uint8, np.uint16, np.float32, np.float16):
        a = a.astype(np.float32)
    if p.is_dir():
        raise InputError(f"{p}: is a folder; expected an image file name")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=p.suffix, dir=p.parent)
        os.close(fd)
    except OSError as exc:
        raise as_environment_failure(p, exc) from exc
    try:
        _encode(tmp, a, p, compression)
        if verify:
            _verify(tmp, a, p)
        make_public(tmp)
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, p)
    except OSError as exc:
        raise as_environment_failure(p, exc) from exc
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _disk_error(folder: Path, what: str) -> OSError:
    """An encoder's failure as an OSError: ENOSPC when the folder's file system is full, else EIO."""
    try:
        st = os.statvfs(folder)
        full = st.f_bavail * st.f_frsize < (1 << 16) or (st.f_files > 0 and st.f_favail == 0)
    except OSError:
        full = False
    code = errno.ENOSPC if full else errno.EIO
    # a full disk says it all; else the encoder's words help (its temporary's name does not)
    what = "" if full else re.sub(r"\S*\.[^/\s]+\.[a-z0-9_]{8}\.[A-Za-z0-9]+\S*", "the temporary file", what)
    return OSError(code, f"{os.strerror(code)} ({what})" if what else os.strerror(code))


def _encode(tmp: str, a: np.ndarray, target: Path, compression: str | None) -> None:
    """Encode ``a`` into the file ``tmp`` with the writer of ``target``'s extension; every result checked."""
    oiio = _oiio()
    fmt = {np.dtype(np.uint8): oiio.UINT8, np.dtype(np.uint16): oiio.UINT16,
           np.dtype(np.float16): oiio.HALF}.get(a.dtype, oiio.FLOAT)
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise InputError(f"{target}: no image writer for '{target.suffix}'")
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], fmt)
    if compression is not None:
        spec.attribute("compression", compression)
    elif target.suffix.lower() == ".exr":
        spec.attribute("compression", "zip")
    spec.attribute("DateTime", "")
    spec.attribute("Software", "cbm-rig")
    if not out.open(tmp, spec):
        raise _disk_error(target.parent, out.geterror().strip())
    ok = bool(out.write_image(a))
    ok = bool(out.close()) and ok
    if not ok:
        raise _disk_error(target.parent, out.geterror().strip())


def _verify(tmp: str, a: np.ndarray, target: Path) -> None:
    oiio = _oiio()
    inp = oiio.ImageInput.open(tmp)
    back = None
    if inp is not None:
        try:
            spec = inp.spec()
            fmt = {oiio.UINT8: "uint8", oiio.UINT16: "uint16"}.get(spec.format.basetype, "float")
            back = inp.read_image(0, 0, 0, spec.nchannels, fmt)
        finally:
            inp.close()
    if back is None:
        oiio.geterror()  # clear it: OIIO prints errors left unread at exit
        raise _disk_error(target.parent, "the file written does not read back")
    back = np.asarray(back)
    if back.size != a.size:
        raise _disk_error(target.parent, "the file written reads back short")
    # pixel for pixel where the format stores the array's own type (a float written to PNG is quantized)
    native = back.dtype == a.dtype and target.suffix.lower() not in (".jpg", ".jpeg")
    if native and not np.array_equal(back.reshape(a.shape), a, equal_nan=True):
        raise _disk_error(target.parent, "the file written reads back different")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding of values in [0, 1]."""
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding; input clipped to [0, 1]."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def to_float(img: np.ndarray) -> np.ndarray:
    """Integer images to float32 with full scale = 1.0; float images unchanged."""
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32, copy=False)
