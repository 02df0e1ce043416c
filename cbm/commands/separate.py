"""`cbm separate INPUT --out DIR [--black-level B] [--method maxmin|lstsq|auto]`: direct/global separation.

INPUT is a session folder (`rig capture`) or an RTIBuilder-style ``.lp`` whose entries are folders, one per
light, each holding that light's shifted-checkerboard frames in any order and file names, plus optional
``white.*``, ``black.*`` and ``off.*`` (or ``ambient.*``) frames. Writes, per light ``<name>``:

    DIR/direct/<name>.exr, DIR/global/<name>.exr   float32, full scale 1.0
    DIR/mask/<name>.png                            uint8 reason bits (0 = valid; see cbm.separation.REASONS)
    DIR/direct.lp, DIR/global.lp                   the same light directions, pointing at the EXRs
    DIR/summary.json                               method, black level, mask fraction, warnings per light

Reading the next light's frames and writing the last one's components run on worker threads while the
current light is separated, so the command costs little more than reading its input.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError

IMAGE_EXT = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")
SPECIAL = {"white": "white", "black": "black", "off": "ambient", "ambient": "ambient"}
log = logging.getLogger("cbm")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("separate", help="separate pattern frames into direct and global components")
    p.add_argument("input", help="a session folder, or an .lp whose entries are folders of pattern frames")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--black-level", type=float, default=None,
                   help="projector black level b in [0, 1) (default: measured from white/black frames)")
    p.add_argument("--method", choices=("auto", "maxmin", "lstsq"), default="auto",
                   help="auto = lstsq where the lit fractions are known (simulated sessions), else maxmin")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.black_level is not None and not 0.0 <= args.black_level < 1.0:
        raise InputError(f"--black-level {args.black_level}: expected a value in [0, 1)")
    lights = plan_input(Path(args.input), args.method)
    summary = separate_to_folder(lights, Path(args.out), method=args.method, black_level=args.black_level,
                                 source=str(args.input), progress=sys.stderr.isatty())
    for w in summary["warnings"]:
        log.warning("%s (%d of %d lights)", w["text"], w["lights"], summary["lights"])
    print(Path(args.out) / "summary.json")
    return 0


# ---- input ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Light:
    """One light position to separate: its name, direction and a loader for its frames."""

    name: str
    light_dir: np.ndarray
    load: Callable[[], dict[str, Any]]  # -> stack, white, black, ambient, lit_fraction (None if absent), notes


def plan_input(path: Path, method: str = "auto") -> list[Light]:
    """The lights of a session folder or an .lp of pattern folders (nothing is read yet but the index)."""
    if path.is_dir():
        return _session_lights(path, method)
    if path.is_file():
        return _lp_lights(path)
    raise InputError(f"{path}: no such .lp file or session folder")


def _read_float(p: Path) -> tuple[np.ndarray, bool]:
    from cbm.io.images import image_encoding, read_image, srgb_to_linear, to_float

    img = to_float(read_image(p))
    if image_encoding(p) == "srgb":
        return srgb_to_linear(img), True
    return img, False


def _folder_loader(folder: Path) -> Callable[[], dict[str, Any]]:
    def load() -> dict[str, Any]:
        files = sorted(q for q in folder.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXT
                       and not q.name.startswith("."))
        special = {SPECIAL[q.stem.lower()]: q for q in files if q.stem.lower() in SPECIAL}
        checkers = [q for q in files if q.stem.lower() not in SPECIAL]
        if len(checkers) < 2:
            raise InputError(f"{folder}: a pattern folder needs at least 2 checkerboard frames, "
                             f"found {len(checkers)}")
        out: dict[str, Any] = {"notes": []}
        frames: list[np.ndarray] = []
        srgb = False
        for q in checkers:
            img, enc = _read_float(q)
            if frames and img.shape != frames[0].shape:
                raise InputError(f"{q}: image is {img.shape}, {checkers[0].name} was {frames[0].shape}")
            frames.append(img)
            srgb |= enc
        out["stack"] = np.stack(frames)
        for key in ("white", "black", "ambient"):
            if key in special:
                img, enc = _read_float(special[key])
                if img.shape != frames[0].shape:
                    raise InputError(f"{special[key]}: image is {img.shape}, the pattern frames are "
                                     f"{frames[0].shape}")
                out[key] = img
                srgb |= enc
        if srgb:
            out["notes"].append(("srgb_linearized", "8-bit sRGB frames were decoded to linear before "
                                 "separation (prefer 16-bit linear frames: 8 bits quantize the dark levels)"))
        return out

    return load


def _safe_name(name: str, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name.replace("\\", "/")).name).strip("._") or "light"
    cand, i = base, 1
    while cand in used:
        i += 1
        cand = f"{base}_{i}"
    used.add(cand)
    return cand


def _lp_lights(path: Path) -> list[Light]:
    from cbm.io.lp import read_lp

    lp = read_lp(path)
    used: set[str] = set()
    lights = []
    for name, p, d in zip(lp.names, lp.paths, lp.directions, strict=True):
        if not p.is_dir():
            what = "a file" if p.is_file() else "missing"
            raise InputError(f"{path}: entry {name!r} is {what}, expected a folder of that light's pattern "
                             "frames (plain RTI images need no separation: use cbm fit)")
        lights.append(Light(_safe_name(name, used), d, _folder_loader(p)))
    return lights


def _session_lights(root: Path, method: str) -> list[Light]:
    """A session's positions through the one owner of session -> corrected frames (the recorded dark, flat
    field and response curve applied, the simulated rig's lit fractions when known)."""
    from cbm.io.session import read_session
    from cbm.io.session_components import SessionFrames

    src = SessionFrames(read_session(root, require_complete=True), method)
    used: set[str] = set()
    lights = []
    for i, name in enumerate(src.names):
        def load(i: int = i) -> dict[str, Any]:
            p = src.position(i)
            return {"stack": p.stack, "white": p.white, "black": p.black, "ambient": p.ambient,
                    "lit_fraction": p.lit_fraction, "notes": []}

        lights.append(Light(_safe_name(name, used), np.asarray(src.light_dirs[i], np.float64), load))
    return lights


# ---- separation and output ---------------------------------------------------------------------------------
def _prefetch(pool: ThreadPoolExecutor, lights: list[Light], depth: int = 2) -> Iterator[dict[str, Any]]:
    futures: list[Future[dict[str, Any]]] = [pool.submit(li.load) for li in lights[:depth]]
    for i in range(len(lights)):
        data = futures[i].result()
        if i + depth < len(lights):
            futures.append(pool.submit(lights[i + depth].load))
        yield data


def _write_components(out: Path, name: str, direct: np.ndarray, global_: np.ndarray,
                      reasons: np.ndarray) -> None:
    from cbm.io.images import write_image

    write_image(out / "direct" / f"{name}.exr", direct, fsync=False)
    write_image(out / "global" / f"{name}.exr", global_, fsync=False)
    write_image(out / "mask" / f"{name}.png", reasons.astype(np.uint8), fsync=False)


def separate_to_folder(lights: list[Light], out: Path, *, method: str = "auto",
                       black_level: float | None = None, source: str = "", progress: bool = False
                       ) -> dict[str, Any]:
    """Separate every light, write the components, the two .lp files and summary.json; returns the summary."""
    from cbm.io.lp import write_lp
    from cbm.separation import REASONS, separate

    if not lights:
        raise InputError(f"{source}: no lights to separate")
    out.mkdir(parents=True, exist_ok=True)
    per: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    t_sep = 0.0
    bar = _Bar(progress, len(lights))
    with ThreadPoolExecutor(max_workers=3, thread_name_prefix="separate-io") as pool:
        writes: list[Future[None]] = []
        for li, data in zip(lights, _prefetch(pool, lights), strict=True):
            t1 = time.perf_counter()
            if method == "lstsq" and data.get("lit_fraction") is None:
                raise InputError(f"{li.name}: --method lstsq needs the lit fraction of each pattern, which "
                                 "only simulated sessions provide; use --method maxmin")
            r = separate(data["stack"], white=data.get("white"), black=data.get("black"),
                         ambient=data.get("ambient"), black_level=black_level,
                         lit_fraction=data.get("lit_fraction"), method=method)
            t_sep += time.perf_counter() - t1
            writes.append(pool.submit(_write_components, out, li.name, r.direct, r.global_, r.reasons))
            per.append({"name": li.name, "light_dir": [float(v) for v in li.light_dir],
                        "method": r.info["method"], "method_fallback": r.info.get("method_fallback"),
                        "K": r.info["K"], "black_level": round(r.info["black_level"], 6),
                        "black_level_source": r.info["black_level_source"],
                        "noise_sigma": r.info["noise_sigma"], "mask_fraction": round(r.info["mask_fraction"], 6),
                        "reason_counts": r.info["reason_counts"],
                        "warning_codes": [*r.info["warning_codes"], *(c for c, _ in data["notes"])],
                        "warnings": [*r.warnings, *(t for _, t in data["notes"])]})
            bar.advance(li.name)
        for f in writes:
            f.result()
    bar.close()
    names = [p["name"] for p in per]
    dirs = np.asarray([p["light_dir"] for p in per])
    write_lp(out / "direct.lp", [f"direct/{n}.exr" for n in names], dirs)
    write_lp(out / "global.lp", [f"global/{n}.exr" for n in names], dirs)
    counts: dict[str, int] = {}
    texts: dict[str, str] = {}
    for p in per:
        for code, text in zip(p["warning_codes"], p["warnings"], strict=True):
            counts[code] = counts.get(code, 0) + 1
            texts.setdefault(code, text)
    summary = {
        "source": source, "lights": len(per), "method": method,
        "mask_fraction": float(np.mean([p["mask_fraction"] for p in per])),
        "warnings": [{"code": c, "lights": n, "text": texts.get(c, c)} for c, n in sorted(counts.items())],
        "reason_bits": {str(bit): name for bit, name in REASONS.items()},
        "seconds": {"total": round(time.perf_counter() - t0, 3), "separate": round(t_sep, 3)},
        "per_light": per,
    }
    _atomic_json(out / "summary.json", summary)
    return summary


def _atomic_json(path: Path, obj: Any) -> None:
    from cbm.io.atomic import atomic_write_text

    text = json.dumps(obj, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    atomic_write_text(path, text + "\n")


class _Bar:
    """A rich progress bar on a terminal, nothing otherwise."""

    def __init__(self, enabled: bool, total: int) -> None:
        self._p: Any = None
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._p = Progress(TextColumn("separate {task.description}"), BarColumn(), MofNCompleteColumn(),
                               TimeRemainingColumn(), transient=True)
            self._p.start()
            self._t = self._p.add_task("", total=total)

    def advance(self, name: str) -> None:
        if self._p is not None:
            self._p.update(self._t, advance=1, description=name)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
