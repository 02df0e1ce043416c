"""rig capture: positions x shifted checkerboards into a crash-safe session (optionally fit right after)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from cbm.commands.fit import add_target_argument
from cbm.scenes import MITSUBA_SCENES, SCENES
from rig.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("capture", help="capture a session (simulated rig unless --rig is given)")
    p.add_argument("--positions", help="positions YAML (bare names also find the built-in files)")
    p.add_argument("--out", help="session folder to create (default session-YYYYmmdd-HHMMSS)")
    p.add_argument("--resume", metavar="DIR", help="verify an interrupted session and continue it")
    p.add_argument("--rig", metavar="RIG_YAML", help="rig configuration (default: the built-in simulator)")
    p.add_argument("--scene", default="stone", type=_scene,
                   help=f"simulated scene: {', '.join(SCENES)} (default stone), or mitsuba:NAME with NAME one of "
                        f"{', '.join(MITSUBA_SCENES)} (needs cbm-rig[mitsuba]; square sizes)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--size", type=_size, default=(256, 256), help="simulated image size WxH or N")
    p.add_argument("--black-level", type=float, default=0.02, help="simulated projector black level b")
    p.add_argument("--sim-exposure", type=float, default=1.0,
                   help="simulated camera exposure (1 = default; larger clips highlights)")
    p.add_argument("--square", type=int, default=8, help="checker square in projector pixels (default 8)")
    p.add_argument("--step", type=int, default=None, help="checker shift step in pixels (default square/2)")
    p.add_argument("--average", type=int, default=1, help="exposures averaged per frame (default 1)")
    p.add_argument("--flush", type=int, default=0, help="stale frames discarded after each pattern change")
    p.add_argument("--no-ambient", action="store_true", help="skip the projector-off ambient frame")
    p.add_argument("--brackets", metavar="E1,E2,...", default=None,
                   help="exposure bracket per frame, relative exposures (e.g. 0.25,1): merged into one linear "
                        "frame for separation, so highlights that clip at one exposure are kept")
    p.add_argument("--frame-format", choices=("tif", "png"), default="tif",
                   help="lossless 16-bit frame files (default tif: uncompressed, fastest)")
    p.add_argument("--arm-calibration", metavar="ARM_JSON",
                   help="arm model from `rig calib arm`: record calibrated light directions in the session")
    p.add_argument("--fit", action="store_true", help="separate while capturing and fit a model at the end")
    p.add_argument("--model", default="validated",
                   help="model kind for --fit (default validated; see `cbm fit x --list`)")
    add_target_argument(p)
    p.add_argument("--no-report", action="store_true", help="with --fit: skip the HTML report (report.html)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    p.add_argument("--overwrite", action="store_true", help="replace an existing session folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--realtime", action="store_true", help="simulated rig waits the settle times")
    p.set_defaults(handler=run)


def _scene(text: str) -> str:
    if text in SCENES or (text.startswith("mitsuba:") and text[len("mitsuba:"):] in MITSUBA_SCENES):
        return text
    raise argparse.ArgumentTypeError(f"expected one of {', '.join(SCENES)} or mitsuba:NAME with NAME one of "
                                     f"{', '.join(MITSUBA_SCENES)}, got {text!r}")


def _size(text: str) -> tuple[int, int]:
    try:
        if "x" in text:
            w, h = (int(v) for v in text.lower().split("x"))
        else:
            w = h = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH or N, got {text!r}") from None
    if not (8 <= w <= 8192 and 8 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"expected sizes between 8 and 8192, got {text!r}")
    return (h, w)


def _brackets(text: str | None) -> tuple[float, ...]:
    if not text:
        return (1.0,)
    try:
        ex = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--brackets: expected comma-separated relative exposures, got {text!r}") from None
    if any(not (0 < e < 1e4) for e in ex) or len(set(ex)) != len(ex) or len(ex) > 8:
        raise ConfigError(f"--brackets: expected up to 8 distinct positive exposures, got {text!r}")
    return ex


def fit_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options of --fit's fit (``--target``); ConfigError (exit 2) for one given without --fit or for a
    model that does not take it."""
    from cbm.commands.fit import target_option
    from cbm.errors import InputError

    if args.target is not None and not args.fit:
        raise ConfigError("--target applies to the fit: give --fit too")
    try:
        return target_option(args.model, args.target)
    except InputError as exc:
        raise ConfigError(str(exc)) from None


def check_before_capture(args: argparse.Namespace) -> None:
    """Everything about the options that can be checked before the rig connects and the arm moves:
    the model kind of --fit, the pattern options, an --out that is a file. ConfigError (exit 2) otherwise."""
    from pydantic import ValidationError

    from cbm.patterns import PatternConfig
    from rig.yamlconf import option_error

    if args.fit:
        from cbm import models
        from cbm.errors import InputError

        try:
            models.get(args.model)
        except InputError as exc:
            raise ConfigError(f"--model: {exc}") from None
    fit_options(args)
    if not args.resume:
        try:
            PatternConfig(square=args.square, step=args.step)
        except ValidationError as exc:
            raise ConfigError(option_error(exc, {"square": "--square", "step": "--step"})) from None
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; expected a new or session folder")


def run(args: argparse.Namespace) -> int:
    from cbm.patterns import PatternConfig
    from cbm.plan import Plan
    from cbm.synth.capture import SimOptics
    from cbm.synth.spec import simulation_spec
    from rig.capture import now_name, rig_from_simulation, rig_snapshot
    from rig.positions import light_set_warnings, load_positions

    check_before_capture(args)
    if args.resume:
        return _resume(args)
    if not args.positions:
        raise ConfigError("--positions: expected a positions file (e.g. hemisphere30.yaml)")
    for name in ("average", "square"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name}: expected a positive integer, got {getattr(args, name)}")
    if args.flush < 0:
        raise ConfigError(f"--flush: expected 0 or more, got {args.flush}")
    if not (0.0 <= args.black_level < 1.0):
        raise ConfigError(f"--black-level: expected 0 <= b < 1, got {args.black_level}")
    positions = load_positions(args.positions)
    for w in light_set_warnings(positions):
        print(f"rig: warning: {w}", file=sys.stderr)
    patterns = PatternConfig(square=args.square, step=args.step)  # checked in check_before_capture
    plan = Plan(tuple(positions), patterns, flush=args.flush, average=args.average, ambient=not args.no_ambient,
                frame_format=args.frame_format, exposures=_brackets(args.brackets))
    retry = None
    if args.rig:
        from dataclasses import replace

        from rig.config import build_rig, discard_frames, load_rig_config, retry_policy

        cfg = load_rig_config(args.rig)
        rig = build_rig(cfg)
        retry = retry_policy(cfg)
        # the rig's own stale-frame and averaging needs, unless the command line asks for more
        settle = cfg.arm.settle_s
        plan = replace(plan, flush=max(args.flush, cfg.camera.discard, cfg.projector.settle_frames or 0),
                       average=max(args.average, cfg.camera.average),
                       positions=tuple(p.model_copy(update={"settle_s": max(p.settle_s, settle)})
                                       for p in plan.positions))
        extra = {"rig_config": cfg.model_dump(mode="json"), "simulation": None}
        print(f"rig: using {args.rig}: {rig.description}", flush=True)
        sleep = None
    else:
        if not (0 < args.sim_exposure <= 1000):
            raise ConfigError(f"--sim-exposure: expected a positive exposure, got {args.sim_exposure}")
        if args.scene.startswith("mitsuba:"):
            from cbm.synth.mitsuba3 import available

            if args.size[0] != args.size[1]:
                raise ConfigError(f"--size: Mitsuba scenes are square, got {args.size[1]}x{args.size[0]}")
            if not available():
                print("rig: error: --scene mitsuba:...: Mitsuba 3 is not installed (pip install 'cbm-rig[mitsuba]')",
                      file=sys.stderr)
                return 1
        sim = simulation_spec(args.scene, args.seed, args.size,
                              SimOptics(black_level=args.black_level, gain=args.sim_exposure))
        rig = rig_from_simulation(sim)
        extra = {"simulation": sim}
        h, w = args.size
        print(f"rig: using the built-in simulated rig (scene {args.scene}, seed {args.seed}, {w}x{h})", flush=True)
        from rig.capture import no_sleep

        sleep = None if args.realtime else no_sleep
    if args.dry_run:
        for step, _ in plan.steps():
            print(step)
        print(f"# {len(plan.frames())} frames at {len(positions)} positions", file=sys.stderr)
        return 0
    if args.arm_calibration:
        import numpy as np

        from calib.io import ARM_SCHEMA, read_json
        from calib.kinematics import ArmModel

        arm_model = ArmModel.from_dict(read_json(args.arm_calibration, ARM_SCHEMA)["model"])
        dirs = arm_model.light_dirs(np.array([[p.azimuth, p.elevation] for p in plan.positions]))
        extra["calibration"] = {"light_dirs": dirs.round(9).tolist(),
                                "light_dirs_source": ["arm_model"] * len(dirs),
                                "arm": {"file": str(args.arm_calibration), "model": arm_model.to_dict()}}
    out = Path(args.out or now_name())
    from cbm.io.session import SessionWriter, check_position_names
    from rig.devices import check_capabilities

    check_position_names(plan, str(args.positions))  # before the arm moves
    check_capabilities(rig, plan.requires())  # e.g. brackets on a camera without exposure control
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; choose another --out")
    rig.connect()  # before the session folder exists: a rig that is not there leaves nothing behind
    try:
        if args.rig:  # projector latency (`settle_frames: null`): measured now, on the connected rig
            plan = replace(plan, flush=max(plan.flush, discard_frames(rig, cfg)))
        extra["rig"] = rig_snapshot(rig)
        writer = SessionWriter.create(out, plan, extra, overwrite=args.overwrite)
    except BaseException:
        rig.close()
        raise
    return _capture(rig, writer, args, sleep, retry, connected=True)


def _capture(rig, writer, args, sleep, retry=None, connected=False, fit=True,  # type: ignore[no-untyped-def]
             quiet=False) -> int:
    import time

    from cbm.errors import hint_on_error
    from rig.capture import run_capture
    from rig.sequencer import CaptureAborted

    try:
        with hint_on_error(f"continue with: rig capture --resume {writer.root}"):  # disk full, read-only...
            result, summary = run_capture(rig, writer, fit=args.model if args.fit and fit else None,
                                          sleep=sleep or time.sleep, progress=not args.no_progress, retry=retry,
                                          report=not getattr(args, "no_report", True), connected=connected,
                                          fit_options=fit_options(args))
    except KeyboardInterrupt:
        print(f"rig: interrupted at frame {writer.done} of {len(writer.plan.frames())}; projector dark, arm "
              f"parked; resume with: rig capture --resume {writer.root}", file=sys.stderr)
        return 130
    except CaptureAborted as exc:
        print(f"rig: capture stopped: {exc}; session incomplete, resume with: rig capture --resume "
              f"{writer.root}", file=sys.stderr)
        return 1
    finally:
        writer.release()
    if quiet:
        return 0
    print(f"rig: session {writer.root}: {writer.done} frames at {len(writer.plan.positions)} positions "
          f"({result.frames_written} captured now, {result.seconds:.1f} s)")
    if summary is not None:
        for w in summary["warnings"]:
            print(f"rig: warning: {w}", file=sys.stderr)
        print(f"rig: model {summary['model']} ({summary['model_kind']}) ready "
              f"{summary['ready_after_last_frame_s']:.2f} s after the last frame; masked "
              f"{100 * summary['masked_fraction']:.2f}% of pixels; warnings: "
              f"{'; '.join(summary['warnings']) or 'none'}")
        if summary.get("choice", "").startswith("validated:"):  # how much of the image each model won
            print(f"rig: {summary['choice']}")
        if "report" in summary:
            print(f"rig: report {summary['report']} ({summary['report_s']:.1f} s)")
    return 0


def _resume(args: argparse.Namespace) -> int:
    from cbm.io.session import SessionWriter
    from rig.capture import no_sleep, rig_from_simulation

    root = Path(args.resume)
    writer, notes = SessionWriter.open_for_resume(root)  # locks it and verifies every journaled frame
    for n in notes:
        print(f"rig: resume: {n}", file=sys.stderr)
    m = writer.manifest
    total = len(writer.plan.frames())
    if m.get("status") == "complete" and writer.done == total:
        writer.release()
        print(f"rig: {root} is already complete ({total} frames verified against the journal)")
        return 0
    retry = None
    try:
        if m.get("simulation"):
            rig = rig_from_simulation(m["simulation"])
            sleep = None if args.realtime else no_sleep
        else:
            from rig.config import RigConfig, build_rig, load_rig_config, retry_policy

            cfg = load_rig_config(args.rig) if args.rig else RigConfig.model_validate(m["rig_config"])
            rig = build_rig(cfg)
            retry = retry_policy(cfg)
            sleep = None
    except BaseException:
        writer.release()
        raise
    if writer.holes:
        rep = writer.repairer()
        print(f"rig: repairing {len(writer.holes)} damaged frame(s) of {root} by retaking "
              f"{len(rep.plan.frames())} frames ({rig.description})", flush=True)
        rc = _capture(rig, rep, args, sleep, retry, fit=False, quiet=True)
        if rc != 0:
            return rc
        more = f" and {len(rep.repaired) - 3} more" if len(rep.repaired) > 3 else ""
        print(f"rig: repaired {', '.join(rep.repaired[:3])}{more}")
        if writer.done == total:
            writer.set_status("complete")
            writer.release()
            print(f"rig: {root} is complete again ({total} frames)")
            if args.fit:
                print(f"rig: no model fitted after a repair alone; fit with: cbm fit {root}")
            return 0
    print(f"rig: resuming {root} at frame {writer.done} of {len(writer.plan.frames())} ({rig.description})",
          flush=True)
    return _capture(rig, writer, args, sleep, retry)
