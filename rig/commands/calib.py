"""`rig calib`: light directions from a mirror sphere, arm kinematics, radiometry; results recorded in the
session manifest under "calibration" (which `SessionData.light_dirs`, hence `cbm fit`, prefers).

    rig calib lights FRAMES --out lights.lp      FRAMES: a session, a folder of images, or an .lp
    rig calib arm SESSION --out arm.json         fit the arm's offsets to the sphere's directions
    rig calib apply SESSION --arm arm.json       record the arm model's directions in a session
    rig calib positions IN.yaml --arm arm.json --out OUT.yaml   light directions -> arm commands
    rig calib radiometry SESSION                 black level b, ambient, clipped pixels per frame
    rig calib flat WHITE --dark DARK --out DIR   flat field (+ dark frame) from white-target frames
    rig calib linearity SERIES --exposures 1,2,4 --out response.json   linearity check, response curve
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ConfigError, SessionError

log = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("calib", help="calibrate light directions, arm kinematics, radiometry",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="calib_command", required=True, parser_class=type(p))

    def sphere_opts(q: argparse.ArgumentParser) -> None:
        q.add_argument("--sphere", action="append", metavar="CX,CY,R",
                       help="manual sphere outline in pixels (repeat for several); default: found automatically")
        q.add_argument("--no-refine", action="store_true", help="use --sphere outlines as given")
        q.add_argument("--spheres", type=int, default=None, help="number of spheres to find (default 1)")
        q.add_argument("--intrinsics", metavar="FX,FY,CX,CY",
                       help="camera intrinsics (pixels) for the perspective correction")
        q.add_argument("--pattern", default="white", help="session frame to use per position (default white)")
        q.add_argument("--json", type=Path, help="lights report (default: beside --out, .json)")

    q = sub.add_parser("lights", help="light directions from a mirror sphere")
    q.add_argument("frames", type=Path, help="a session folder, a folder of images, or an .lp file")
    q.add_argument("--out", type=Path, required=True, help="output .lp with the measured directions")
    q.add_argument("--no-manifest", action="store_true", help="do not record the result in the session")
    q.add_argument("--force", action="store_true", help="record in a session that is not complete")
    sphere_opts(q)
    q.set_defaults(handler=_lights)

    q = sub.add_parser("arm", help="fit the arm's offsets from a sphere capture session")
    q.add_argument("session", type=Path)
    q.add_argument("--out", type=Path, required=True, help="arm model JSON")
    q.add_argument("--distance", choices=("auto", "fit", "inf"), default="auto",
                   help="projector distance: fit when spheres are off the sample centre (auto), always, never")
    q.add_argument("--no-tilt", action="store_true", help="do not fit the turntable axis tilt")
    q.add_argument("--no-manifest", action="store_true")
    q.add_argument("--force", action="store_true")
    sphere_opts(q)
    q.set_defaults(handler=_arm)

    q = sub.add_parser("apply", help="record an arm model's light directions in a session")
    q.add_argument("session", type=Path)
    q.add_argument("--arm", type=Path, required=True, help="arm model JSON from `rig calib arm`")
    q.add_argument("--force", action="store_true")
    q.set_defaults(handler=_apply)

    q = sub.add_parser("positions", help="convert a positions file in light-direction terms to arm commands")
    q.add_argument("positions", type=Path)
    q.add_argument("--arm", type=Path, required=True)
    q.add_argument("--out", type=Path, required=True)
    q.set_defaults(handler=_positions)

    q = sub.add_parser("radiometry", help="measure black level, ambient and clipping of a session")
    q.add_argument("session", type=Path)
    q.add_argument("--no-manifest", action="store_true")
    q.add_argument("--force", action="store_true")
    q.set_defaults(handler=_radiometry)

    q = sub.add_parser("flat", help="flat field from frames of a uniform white target (and a dark frame)")
    q.add_argument("white", type=Path, help="folder (or .lp) of white-target frames")
    q.add_argument("--dark", type=Path, help="folder (or .lp) of dark frames (lens capped / projector off)")
    q.add_argument("--out", type=Path, required=True, help="folder for flat.exr (and dark.exr)")
    q.add_argument("--session", type=Path, help="record the files in this session's manifest")
    q.add_argument("--force", action="store_true")
    q.set_defaults(handler=_flat)

    q = sub.add_parser("linearity", help="check the camera response over an exposure series; fit a curve")
    q.add_argument("series", type=Path, help="folder (or .lp) of frames of one static view, in exposure order")
    q.add_argument("--exposures", required=True, help="relative exposures, comma-separated, one per frame")
    q.add_argument("--dark", type=Path, help="folder (or .lp) of dark frames")
    q.add_argument("--out", type=Path, required=True, help="response JSON (linearity report + curve)")
    q.add_argument("--session", type=Path, help="record the result in this session's manifest")
    q.add_argument("--force", action="store_true")
    q.set_defaults(handler=_linearity)


# ---- handlers --------------------------------------------------------------------------------------------
def _lights(args: argparse.Namespace) -> int:
    res = _measure_lights(args)
    n = _write_lights(args, res)
    if res.session is not None and not args.no_manifest:
        rec: dict[str, Any] = {"light_dirs": res.light_dirs(), "light_dirs_source": res.sources(),
                               "lights": res.summary()}
        if res.near is not None:
            rec["light_positions"] = [np.round(nl.position, 4).tolist() if nl.ok else None for nl in res.near]
        _record(res.session, rec, args.force)
    print(f"rig calib lights: {n} of {len(res.cal.frames)} lights measured -> {args.out}"
          + (f"; {len(res.cal.frames) - n} rejected (see {res.json_path})" if n < len(res.cal.frames) else ""))
    return 0


def _arm(args: argparse.Namespace) -> int:
    from calib.io import ARM_SCHEMA, write_json

    if args.json is None:  # the lights report beside the arm model, not over it
        args.json = args.out.with_name(args.out.stem + "-lights.json")
    res = _measure_lights(args)
    fit, pts = _fit_session_arm(res, args)
    write_json(args.out, {"schema": ARM_SCHEMA, "session": str(args.session), "sphere_points": pts.round(4).tolist(),
                          "positions": res.session.position_names, **fit.to_dict()})
    res.arm = fit.model
    if not args.no_manifest:
        _record(res.session, {"light_dirs": res.light_dirs(), "light_dirs_source": res.sources(),
                              "lights": res.summary(), "arm": {"file": str(args.out), **fit.to_dict()}}, args.force)
    m = fit.model
    dist = "inf" if not math.isfinite(m.distance) else f"{m.distance:.1f}"
    print(f"rig calib arm: az0 {m.az0_deg:+.3f} el0 {m.el0_deg:+.3f} tilt ({m.tilt_x_deg:+.3f}, {m.tilt_y_deg:+.3f}) "
          f"deg, distance {dist}; residual rms {fit.rms_deg:.3f} max {fit.max_deg:.3f} deg -> {args.out}")
    return 0


def _fit_session_arm(res: _Measured, args: argparse.Namespace) -> tuple[Any, np.ndarray]:
    """The arm model fitted to every sphere's directions (each seen from its own centre)."""
    from calib.kinematics import fit_arm

    if res.session is None:
        raise ConfigError(f"{args.session}: `rig calib arm` needs a session (commanded positions)")
    if not res.cal.ok.any():
        raise SessionError(f"{args.session}: no light measured in any frame ({res.cal.frames[0].reason})")
    cmd = np.array([[p.azimuth, p.elevation] for p in res.session.plan.positions])
    pts = np.array([_sphere_point(o, res.shape) for o in res.cal.outlines])
    meas = np.stack([[f.sphere_dirs[k] for f in res.cal.frames] for k in range(len(pts))])
    fd = {"auto": None, "fit": True, "inf": False}[args.distance]
    fit = fit_arm(cmd, meas, valid=np.linalg.norm(meas, axis=-1) > 0.5, points=pts, fit_tilt=not args.no_tilt,
                  fit_distance=fd)
    return fit, pts


def _apply(args: argparse.Namespace) -> int:
    from calib.io import ARM_SCHEMA, read_json
    from calib.kinematics import ArmModel
    from cbm.io.session import read_session

    model = ArmModel.from_dict(read_json(args.arm, ARM_SCHEMA)["model"])
    s = read_session(args.session)
    cmd = np.array([[p.azimuth, p.elevation] for p in s.plan.positions])
    dirs = model.light_dirs(cmd)
    _record(s, {"light_dirs": dirs.round(9).tolist(), "light_dirs_source": ["arm_model"] * len(dirs),
                "arm": {"file": str(args.arm), "model": model.to_dict()}}, args.force)
    print(f"rig calib apply: {len(dirs)} calibrated directions recorded in {args.session}")
    return 0


def _positions(args: argparse.Namespace) -> int:
    from calib.io import ARM_SCHEMA, read_json
    from calib.kinematics import ArmModel
    from rig.positions import load_positions

    model = ArmModel.from_dict(read_json(args.arm, ARM_SCHEMA)["model"])
    pos = load_positions(args.positions)
    cmd = model.commands(np.array([p.light_dir for p in pos]))
    bad = [p.name for p, (_, el) in zip(pos, cmd, strict=True) if not (0 < el <= 90)]
    if bad:
        raise ConfigError(f"{args.positions}: positions {', '.join(bad)} need an arm elevation outside (0, 90]")
    import yaml

    doc = {"settle_s": pos[0].settle_s,
           "positions": [{"name": p.name, "azimuth": round(float(a), 4), "elevation": round(float(e), 4),
                          "settle_s": p.settle_s} for p, (a, e) in zip(pos, cmd, strict=True)]}
    head = f"# arm commands for the light directions of {args.positions} (arm model {args.arm})\n"
    from cbm.io.session import atomic_write_text

    atomic_write_text(Path(args.out), head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    print(f"rig calib positions: {len(pos)} arm commands -> {args.out}")
    return 0


def _radiometry(args: argparse.Namespace) -> int:
    from cbm.io.session import read_session

    rad = _session_radiometry(read_session(args.session))
    if not args.no_manifest:
        _record_radiometry(args.session, rad, args.force)
    print(f"rig calib radiometry: black level b = {rad['black_level']:.4f}"
          + (f", ambient mean {rad['ambient']['mean']:.4f}" if "ambient" in rad else "")
          + f", max clipped {max(rad['white_clipped_fraction'].values()):.2%} of a white frame")
    return 0


def _session_radiometry(s: Any) -> dict[str, Any]:
    """Black level b (median over positions), ambient level, clipped fraction of each white frame."""
    from calib.radiometry import ambient_stats, black_level, saturation
    from cbm.errors import InputError

    amb = s.ambient()
    bs, sat = [], {}
    for name in s.position_names:
        if not (s.has(name, "white") and s.has(name, "black")):
            continue
        w, b = s.frame(name, "white"), s.frame(name, "black")
        try:
            bs.append(black_level(w, b, amb)[0])
        except InputError as exc:  # a dark position gives no estimate; logged, not fatal
            log.info("black level at %s: %s", name, exc)
        sat[name] = round(saturation(w).fraction, 6)
    if not bs:
        raise SessionError(f"{s.root}: no position with enough light for the black level")
    rad: dict[str, Any] = {"black_level": round(float(np.median(bs)), 6),
                           "black_level_spread": round(float(np.ptp(bs)), 6), "white_clipped_fraction": sat}
    if amb is not None:
        rad["ambient"] = {k: round(v, 6) for k, v in ambient_stats(amb, s.frame(s.position_names[0], "white")).items()}
    return rad


def _flat(args: argparse.Namespace) -> int:
    from calib.io import list_frames, read_stack, write_float_image
    from calib.radiometry import dark_frame, flat_field

    dark = dark_frame(read_stack(list_frames(args.dark))) if args.dark else None
    flat = flat_field(read_stack(list_frames(args.white)), dark)
    args.out.mkdir(parents=True, exist_ok=True)
    write_float_image(args.out / "flat.exr", flat)
    files = {"flat": str((args.out / "flat.exr").resolve())}
    if dark is not None:
        write_float_image(args.out / "dark.exr", dark)
        files["dark"] = str((args.out / "dark.exr").resolve())
    if args.session:
        _record_radiometry(args.session, files, args.force)
    print(f"rig calib flat: gain {float(flat.min()):.3f}..{float(flat.max()):.3f} -> {args.out}/flat.exr")
    return 0


def _linearity(args: argparse.Namespace) -> int:
    from calib.io import list_frames, read_stack, write_json
    from calib.radiometry import dark_frame, fit_response, linearity

    series = read_stack(list_frames(args.series))
    t = _parse_floats(args.exposures, len(series), "--exposures")
    dark = dark_frame(read_stack(list_frames(args.dark))) if args.dark else None
    rep = linearity(series, np.array(t), dark=dark)
    doc: dict[str, Any] = {"schema": "cbm-rig.calib-response/1", "exposures": t, "linear": rep.linear,
                           "exponent": round(rep.exponent, 5), "max_rel_dev": round(rep.max_rel_dev, 5),
                           "pixels": rep.pixels, "message": rep.message()}
    if not rep.linear:
        log.warning("%s", rep.message())
        doc["response"] = fit_response(series, np.array(t), dark=dark).to_dict()
    write_json(args.out, doc)
    if args.session:
        _record_radiometry(args.session, {"linearity": {k: v for k, v in doc.items() if k != "schema"},
                                          "response_file": str(args.out.resolve())}, args.force)
    print(f"rig calib linearity: {rep.message()} -> {args.out}")
    return 0


def _record_radiometry(session_root: Path, values: dict[str, Any], force: bool) -> None:
    from cbm.io.session import read_session

    s = read_session(session_root)
    rad = dict(s.manifest.get("calibration", {}).get("radiometry") or {})
    rad.update(values)
    _record(s, {"radiometry": rad}, force)


# ---- shared ----------------------------------------------------------------------------------------------
class _Measured:
    def __init__(self, cal: Any, frames: Any, session: Any, shape: tuple[int, int], json_path: Path | None,
                 errors: list[str]) -> None:
        self.cal, self.frames, self.session, self.shape = cal, frames, session, shape
        self.json_path, self.errors = json_path, errors
        self.arm: Any = None
        self.near: list[Any] | None = None

    def _fallback(self) -> np.ndarray:
        if self.session is None:
            return np.zeros((len(self.cal.frames), 3))
        if self.arm is not None:
            cmd = np.array([[p.azimuth, p.elevation] for p in self.session.plan.positions])
            return np.asarray(self.arm.light_dirs(cmd))
        prior = self.session.manifest.get("calibration", {}).get("arm", {}).get("model")
        if prior is not None:
            from calib.kinematics import ArmModel

            cmd = np.array([[p.azimuth, p.elevation] for p in self.session.plan.positions])
            return ArmModel.from_dict(prior).light_dirs(cmd)
        return np.array([p.light_dir for p in self.session.plan.positions])

    def sources(self) -> list[str]:
        fb = "nominal"
        if self.arm is not None or (self.session is not None and
                                    self.session.manifest.get("calibration", {}).get("arm")):
            fb = "arm_model"
        return ["sphere" if f.ok else fb for f in self.cal.frames]

    def light_dirs(self) -> list[list[float]]:
        fb = self._fallback()
        d = np.where(self.cal.ok[:, None], self.cal.directions, fb)
        return np.round(d, 9).tolist()

    def summary(self) -> dict[str, Any]:
        ok = self.cal.ok
        res = [f.nominal_error_deg for f in self.cal.frames if f.ok and f.nominal_error_deg is not None]
        return {"file": str(self.json_path) if self.json_path else None, "accepted": int(ok.sum()),
                "rejected": {f.name: f.reason for f in self.cal.frames if not f.ok},
                "outlines": [o.to_dict() for o in self.cal.outlines],
                "rms_to_nominal_deg": round(float(np.sqrt(np.mean(np.square(res)))), 6) if res else None}


def _parse_floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return vals


def _measure_lights(args: argparse.Namespace) -> _Measured:
    from calib.io import LazyFrames, list_folder, list_lp
    from calib.sphere import HighlightParams, Intrinsics, SphereOutline, calibrate_lights
    from cbm.io.session import MANIFEST, read_session

    src: Path = args.frames if hasattr(args, "frames") else args.session
    session = None
    if src.is_dir() and (src / MANIFEST).is_file():
        session = read_session(src)
        frames = _session_frames(session, args.pattern)
        sub = session.ambient()
    elif src.is_dir():
        frames, sub = list_folder(src), None
    elif src.suffix.lower() == ".lp":
        frames, sub = list_lp(src), None
    elif not src.exists():
        raise ConfigError(f"{src}: no such session, folder or .lp file")
    else:
        raise ConfigError(f"{src}: expected a session folder, a folder of images or an .lp file")
    imgs = LazyFrames(frames.paths, sub)
    outlines = None
    if args.sphere:
        outlines = []
        for t in args.sphere:
            cx, cy, r = _parse_floats(t, 3, "--sphere")
            outlines.append(SphereOutline.circle(cx, cy, r))
    k = Intrinsics(*_parse_floats(args.intrinsics, 4, "--intrinsics")) if args.intrinsics else None
    spheres = args.spheres or (len(outlines) if outlines else 1)
    cal = calibrate_lights(imgs, outlines=outlines, spheres=spheres, intrinsics=k, names=list(frames.names),
                           nominal=frames.nominal, params=HighlightParams(), refine=not args.no_refine)
    errors = imgs.errors
    first = next((i for i in imgs if i is not None), None)
    shape = first.shape[:2] if first is not None else (0, 0)
    out = getattr(args, "out", None)
    json_path = args.json or (out.with_suffix(".json") if out is not None else None)
    res = _Measured(cal, frames, session, (int(shape[0]), int(shape[1])), json_path, errors)
    extra: dict[str, Any] = {}
    if len(cal.outlines) >= 2:  # several spheres: near-light positions by triangulation
        from calib.nearlight import triangulate_lights

        res.near = triangulate_lights(cal, res.shape)
        extra["near_lights"] = {
            "units": "pixels of the orthographic view; origin at the image centre on the sample plane, z up",
            "lights": [{"index": i, "ok": nl.ok, "reason": nl.reason,
                        "position": np.round(nl.position, 4).tolist() if nl.ok else None,
                        "ray_rms": None if not nl.ok else round(nl.ray_rms, 5)} for i, nl in enumerate(res.near)]}
    if json_path is not None:
        from calib.io import lights_report, write_json

        write_json(json_path, lights_report(cal, frames, errors, extra))
    if not cal.outlines:
        raise SessionError(f"{src}: {cal.outline_error} (report: {json_path})")
    return res


def _session_frames(session: Any, pattern: str) -> Any:
    from calib.io import FrameList

    names, paths, nominal = [], [], []
    for p in session.plan.positions:
        if not session.has(p.name, pattern):
            raise SessionError(f"{session.root}: position {p.name!r} has no {pattern!r} frame "
                               f"(is the session complete?)")
        names.append(p.name)
        paths.append(session.frame_path(p.name, pattern))
        nominal.append(p.light_dir)
    return FrameList(tuple(names), tuple(paths), np.array(nominal), str(session.root))


def _sphere_point(outline: Any, shape: tuple[int, int]) -> np.ndarray:
    from calib.nearlight import sphere_centre

    return sphere_centre(outline, shape)


def _write_lights(args: argparse.Namespace, res: _Measured) -> int:
    from calib.io import write_lights_lp

    return write_lights_lp(args.out, res.cal, res.frames)


def _record(session: Any, calibration: dict[str, Any], force: bool) -> None:
    """Merge `calibration` into the session manifest's "calibration" (atomic rewrite)."""
    from cbm.io.session import MANIFEST, atomic_write_text, read_manifest

    root = Path(session.root)
    m = read_manifest(root)
    if m.get("status") != "complete" and not force:
        raise SessionError(f"{root}: session is {m.get('status')}; a capture still writing it would overwrite "
                           "the calibration (finish it first, or --force)")
    cal = dict(m.get("calibration") or {})
    cal.update(calibration)
    if "light_dirs" in cal and len(cal["light_dirs"]) != len(m.get("positions", [])):
        raise SessionError(f"{root}: {len(cal['light_dirs'])} light directions for {len(m['positions'])} positions")
    m["calibration"] = cal
    atomic_write_text(root / MANIFEST, json.dumps(m, indent=1))
    session.manifest = m
