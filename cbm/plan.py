"""A capture plan is plain data: what to do, in order, listable and dry-runnable. The sequencer does it;
the session store keeps it.

Per position: move, settle, then for each frame (full white, full black, the K shifted checkerboards):
show the pattern, flush stale frames, capture (optionally the mean of n exposures). An optional ambient
frame (projector off) opens the session.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

from cbm.lights import ResolvedPosition
from cbm.patterns import BLACK, OFF, WHITE, Pattern, PatternConfig


@dataclass(frozen=True)
class FrameSpec:
    """One frame of the session: its index in capture order, position (None for the ambient frame),
    pattern, and file name relative to the session folder."""

    index: int
    position: ResolvedPosition | None
    pattern: Pattern
    ext: str = "tif"
    exposure: float = 1.0  # relative to the camera's configured exposure (an exposure bracket)
    bracketed: bool = False  # part of a bracket: the frame id names its exposure

    @property
    def frame_id(self) -> str:
        """The pattern id, plus the exposure when the plan brackets exposures (e.g. checker_03_x4)."""
        return f"{self.pattern.id}_x{self.exposure:g}" if self.bracketed else self.pattern.id

    @property
    def file(self) -> str:
        where = self.position.name if self.position is not None else "ambient"
        return f"frames/{where}/{self.frame_id}.{self.ext}"

    @property
    def key(self) -> tuple[str, str]:
        return (self.position.name if self.position is not None else "", self.frame_id)


@dataclass(frozen=True)
class Step:
    """One action of the plan, for listing and for the sequencer."""

    kind: Literal["move", "settle", "show", "flush", "capture"]
    args: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        a = " ".join(f"{k}={v}" for k, v in self.args.items())
        return f"{self.kind:8s} {a}"


@dataclass(frozen=True)
class StepGroup:
    """Steps done together and retried together after a device fault.

    `frame` is the frame the group captures (None for a move or a settle); `retry` the steps a retry
    runs instead of `steps` (empty: the same steps again).
    """

    steps: tuple[Step, ...]
    frame: FrameSpec | None
    retry: tuple[Step, ...] = ()

    @property
    def retry_steps(self) -> tuple[Step, ...]:
        return self.retry or self.steps

    def describe(self) -> str:
        """What the group does, for messages: ``move to p03`` or ``frame 12 (frames/p03/white.tif)``."""
        if self.frame is not None:
            return f"frame {self.frame.index} ({self.frame.file})"
        s = self.steps[0]
        return f"move to {s.args['position']}" if s.kind == "move" else str(s).strip()


@dataclass(frozen=True)
class Plan:
    positions: tuple[ResolvedPosition, ...]
    patterns: PatternConfig
    flush: int = 0
    average: int = 1
    ambient: bool = True
    frame_format: Literal["tif", "png"] = "tif"  # lossless 16-bit; uncompressed TIFF writes ~25x faster
    exposures: tuple[float, ...] = (1.0,)  # exposure bracket per frame, merged into one linear frame on read

    def position_patterns(self) -> list[Pattern]:
        return [WHITE, BLACK, *self.patterns.patterns()]

    def frames(self) -> list[FrameSpec]:
        out: list[FrameSpec] = []
        br = len(self.exposures) > 1
        if self.ambient:
            for e in self.exposures:
                out.append(FrameSpec(len(out), None, OFF, self.frame_format, e, br))
        for pos in self.positions:
            for pat in self.position_patterns():
                for e in self.exposures:
                    out.append(FrameSpec(len(out), pos, pat, self.frame_format, e, br))
        return out

    def frames_of(self, position_name: str) -> list[FrameSpec]:
        return [f for f in self.frames() if f.position is not None and f.position.name == position_name]

    def requires(self) -> frozenset[str]:
        """Device capabilities the plan needs (`rig.devices.CAPABILITIES` names), checked on the rig
        before anything moves: ``exposure_control`` for an exposure bracket."""
        return frozenset({"exposure_control"} if len(self.exposures) > 1 else ())

    def groups(self, start: int = 0) -> Iterator[StepGroup]:
        """The plan's actions from frame `start` on, in the groups a device fault retries.

        A resume starts mid-plan, at a move. Each position opens with a ``move`` group and a ``settle``
        group; then one group per frame: ``show`` and ``flush`` when the frame changes the pattern (the
        first frame of a bracket, or the first frame done at all), then ``capture``. A retry after a fault
        runs the group's `retry` steps, which always show the pattern again (the recovery may have reset
        the projector) and flush.
        """
        current: str | None = None
        first = True
        for f in self.frames()[start:]:
            name = f.position.name if f.position is not None else None
            if f.position is not None and name != current:
                p = f.position
                yield StepGroup((Step("move", {"position": p.name, "azimuth": p.azimuth,
                                               "elevation": p.elevation}),), None)
                yield StepGroup((Step("settle", {"seconds": p.settle_s}),), None)
            current = name
            show = (Step("show", {"pattern": f.pattern.id}),
                    *((Step("flush", {"frames": self.flush}),) if self.flush else ()))
            args: dict[str, Any] = {"frame": f.index, "file": f.file, "average": self.average}
            if f.bracketed:
                args["exposure"] = f.exposure
            capture = Step("capture", args)
            changes = first or not (f.bracketed and f.exposure != self.exposures[0])  # a bracket shares a show
            yield StepGroup((*show, capture) if changes else (capture,), f, retry=(*show, capture))
            first = False

    def steps(self, start: int = 0) -> Iterator[tuple[Step, FrameSpec | None]]:
        """The plan's actions from frame `start` on, one by one (for listing and dry runs)."""
        for g in self.groups(start):
            for step in g.steps:
                yield step, g.frame

    def describe(self) -> dict[str, Any]:
        return {"flush": self.flush, "average": self.average, "ambient": self.ambient,
                "frame_format": self.frame_format, "exposures": list(self.exposures),
                "square": self.patterns.square, "step": self.patterns.step_px,
                "patterns": [p.id for p in self.position_patterns()],
                "frames": len(self.frames())}
