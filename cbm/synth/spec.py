"""The simulated rig as a session records it (the manifest's "simulation" section): scene name, seed, image
size and optics. `simulation_spec` writes it; `simulation_from_spec` rebuilds the scene and optics, which is
all the physics needs (the projector-camera mapping, the frames)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from cbm.errors import SessionError
from cbm.synth.capture import SimOptics
from cbm.synth.scene import Scene, make_scene


def simulation_spec(scene: str, seed: int, size: tuple[int, int], optics: SimOptics) -> dict[str, Any]:
    """The manifest's "simulation" section for a simulated capture."""
    return {"scene": scene, "seed": seed, "size": list(size), "optics": asdict(optics)}


def simulation_from_spec(spec: dict[str, Any]) -> tuple[Scene, SimOptics]:
    """The scene and optics of a manifest's "simulation" section.

    Raises
    ------
    SessionError
        When the section does not describe a simulation.
    """
    try:
        fields: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in spec["optics"].items()}
        optics = SimOptics(**fields)
        scene = make_scene(spec["scene"], tuple(spec["size"]), int(spec["seed"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionError(f"manifest simulation section is unusable ({exc})") from None
    return scene, optics
