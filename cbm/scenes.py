"""The names of the built-in simulated scenes: the one list, cheap to import (no OpenCV), for the simulator,
the rig config, the CLIs and the benchmarks. The scenes themselves are built by the simulator's
`make_scene`."""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["MITSUBA_SCENES", "SCENES", "SHADOW_RICH", "SceneName"]

SceneName = Literal["stone", "cloth", "sponge", "glossy", "matte"]
SCENES: tuple[SceneName, ...] = get_args(SceneName)
# the scenes whose cast shadows move with the light (all but the flat matte one): shadow-model studies
SHADOW_RICH: tuple[SceneName, ...] = ("stone", "cloth", "sponge", "glossy")
# the mesh scenes of the optional Mitsuba 3 source (cbm.synth.mitsuba3), named "mitsuba:NAME" where a scene is taken
MITSUBA_SCENES: tuple[str, ...] = ("cloth", "gravel", "foam", "brushed", "coin", "painted")
