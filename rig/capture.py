"""Capture orchestration shared by `rig capture` and `rig replay`: rig from options or manifest, the
sequencer, fit after capture, and the summary the CLI prints."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from cbm.io.session import SessionWriter, atomic_write_text
from cbm.plan import Plan
from cbm.synth.spec import simulation_from_spec
from rig.devices import Rig
from rig.fitting import LiveFitter
from rig.sequencer import CaptureResult, RetryPolicy, Sequencer
from rig.sim.devices import sim_rig

MODEL_NAME = "model.cbm"


def rig_from_simulation(spec: dict[str, Any]) -> Rig:
    scene, optics = simulation_from_spec(spec)
    return sim_rig(scene, optics=optics, seed=int(spec["seed"]))


def rig_snapshot(rig: Rig) -> dict[str, Any]:
    devs = []
    for d in (rig.arm, rig.projector, rig.camera):
        i = d.info()
        devs.append({"kind": i.kind, "driver": i.driver, "identity": i.identity,
                     "settings": json.loads(json.dumps(i.settings, default=str))})
    return {"description": rig.description, "devices": devs}


def run_capture(rig: Rig, writer: SessionWriter, *, fit: str | None, sleep: Callable[[float], None],
                progress: bool, retry: RetryPolicy | None = None,
                report: bool = False, connected: bool = False, fit_options: dict[str, Any] | None = None
                ) -> tuple[CaptureResult, dict[str, Any] | None]:
    """Capture the rest of `writer`'s plan on `rig`; with `fit`, separate as positions complete and fit
    (with `fit_options`, e.g. ``{"target": "captured"}`` for the validated fit)."""
    try:
        return _capture_and_fit(rig, writer, fit=fit, sleep=sleep, progress=progress, retry=retry, report=report,
                                connected=connected, fit_options=fit_options)
    finally:
        writer.release()  # the session's lock is held until the model and report are written too


def _capture_and_fit(rig: Rig, writer: SessionWriter, *, fit: str | None, sleep: Callable[[float], None],
                     progress: bool, retry: RetryPolicy | None, report: bool, connected: bool,
                     fit_options: dict[str, Any] | None = None) -> tuple[CaptureResult, dict[str, Any] | None]:
    plan: Plan = writer.plan
    fitter = None
    if fit:
        from cbm.io.session_components import lit_fraction_source, radiometric_correction

        fitter = LiveFitter({p.name: p.light_dir for p in plan.positions},
                            [p.id for p in plan.patterns.patterns()], model=fit,
                            lit_of=lit_fraction_source(writer.manifest, plan.patterns.patterns()),
                            fit_light_dirs=_calibrated_dirs(writer.manifest, plan), exposures=plan.exposures,
                            correct=radiometric_correction(writer.manifest), fit_options=fit_options)
        amb = [f for f in plan.frames() if f.position is None]
        if amb and all(f.index < writer.done for f in amb):  # resumed after the ambient frame(s)
            from cbm.io.images import read_image

            fitter.position_done("", {f.frame_id: read_image(writer.root / f.file) for f in amb})
    if not connected:
        rig.connect()
    try:
        seq = Sequencer(rig, writer, sleep=sleep, progress=progress, retry=retry,
                        on_position_done=fitter.position_done if fitter else None)
        result = seq.run()
    finally:
        rig.close()
    summary = None
    if fitter is not None:
        summary = fitter.finish([p.name for p in plan.positions], writer.root / MODEL_NAME,
                                result.last_frame_time)
        atomic_write_text(writer.root / "fit-summary.json", json.dumps(summary, indent=1))
        if report:
            from cbm.io.report import write_report

            t0 = time.perf_counter()
            kinds = tuple(dict.fromkeys((str(fit), "ptm", "hsh3")))
            summary["report"] = str(write_report(writer.root, writer.root / "report.html", kinds=kinds))
            summary["report_s"] = round(time.perf_counter() - t0, 2)
    return result, summary


def _calibrated_dirs(manifest: dict[str, Any], plan: Plan) -> dict[str, Any] | None:
    cal = (manifest.get("calibration") or {}).get("light_dirs")
    if cal is None:
        return None
    import numpy as np

    return {p.name: np.asarray(d, np.float64) for p, d in zip(plan.positions, cal, strict=True)}


def no_sleep(_: float) -> None:
    """The simulated rig settles instantly."""


def now_name() -> str:
    return time.strftime("session-%Y%m%d-%H%M%S")

