"""rig replay: run a recorded session's plan through replay devices (and optionally fit)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cbm.commands.fit import add_target_argument
from rig.commands.capture import fit_options
from rig.errors import ConfigError, ReplayError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="replay a recorded session through the capture pipeline")
    p.add_argument("session")
    p.add_argument("--out", help="replayed session folder (default SESSION-replay)")
    p.add_argument("--positions", help="replay this positions file's plan instead of the recorded one")
    p.add_argument("--fit", action="store_true", help="separate and fit as in a live capture")
    p.add_argument("--model", default="validated",
                   help="model kind for --fit (default validated, as rig capture --fit)")
    add_target_argument(p)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from cbm.io.session import SessionError, SessionWriter, read_session, sha256_file, verify_session
    from rig.capture import no_sleep, rig_snapshot, run_capture
    from rig.replay import replay_rig
    from rig.sequencer import CaptureAborted

    if args.fit:  # before anything is read or written: a bad --model must not leave an output folder behind
        from cbm import models
        from cbm.errors import InputError

        try:
            models.get(args.model)
        except InputError as exc:
            raise ConfigError(f"--model: {exc}") from None
    opts = fit_options(args)
    src = read_session(args.session, require_complete=True)  # holds the source's shared lock from here on
    check = verify_session(src.root, lock=False)
    if not check.ok:
        raise SessionError(f"{src.root}: the recording is damaged ({len(check.problems)} problem(s), first: "
                           f"{check.problems[0]}); list them with: rig verify {src.root}")
    plan = src.plan
    if args.positions:
        from dataclasses import replace

        from rig.positions import load_positions

        plan = replace(plan, positions=tuple(load_positions(args.positions)))
    out = Path(args.out or f"{str(src.root).rstrip('/')}-replay")
    rig = replay_rig(src)
    extra = {k: v for k, v in src.manifest.items() if k in ("simulation", "rig_config", "calibration")}
    extra["rig"] = rig_snapshot(rig)
    extra["replay_of"] = str(src.root)
    again = f"rig replay {src.root} --out {out} --overwrite"
    writer = SessionWriter.create(out, plan, extra, overwrite=args.overwrite, source=src.root, purpose="replay",
                                  resume_hint=again)
    try:
        result, summary = run_capture(rig, writer, fit=args.model if args.fit else None, sleep=no_sleep,
                                      progress=not args.no_progress, fit_options=opts)
    except CaptureAborted as exc:
        cause = exc.__cause__
        raise ReplayError(str(cause) if isinstance(cause, ReplayError) else str(exc)) from None
    finally:
        writer.release()
    same = all(sha256_file(out / f.file) == sha256_file(src.root / f.file) for f in plan.frames())
    print(f"rig: replayed {result.frames_written} frames into {out}: "
          f"{'identical to' if same else 'DIFFERENT from'} {src.root}")
    if summary is not None:
        print(f"rig: model {summary['model']} ready {summary['ready_after_last_frame_s']:.2f} s after the last frame")
    if not same:
        print("rig: replay produced different frames", file=sys.stderr)
        return 1
    return 0
