"""Per-component models rendered as their sum: a baseline fitted to the direct and the global component
apart (``cbm.fit.fit(..., components="separate")``). Not fitted directly, so not listed in ``names()``."""

from __future__ import annotations

from typing import Any

import numpy as np

from cbm import models as registry
from cbm.data import FitInput
from cbm.errors import InputError
from cbm.models import FittedModel, apply_intensities, check_light_dirs


class SumModel:
    """A model per component, rendered as their sum (baselines fitted with ``components="separate"``)."""

    kind = "sum"

    def __init__(self, parts: dict[str, FittedModel]):
        if not parts:
            raise ValueError("SumModel needs at least one part")
        self.parts = dict(parts)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        out: np.ndarray | None = None
        for m in self.parts.values():
            r = m.render(l)
            out = r if out is None else out + r
        assert out is not None
        return apply_intensities(out, intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f"{name}.{k}": v for name, m in self.parts.items() for k, v in m.arrays().items()}

    def meta(self) -> dict[str, Any]:
        pm = {name: m.meta() for name, m in self.parts.items()}
        return {
            "kind": "sum",
            "params": {"parts": pm},
            "diagnostics": {name: m.get("diagnostics", {}) for name, m in pm.items()},
            "components": list(self.parts),
            "n_coefficients": int(sum(int(m.get("n_coefficients", 0)) for m in pm.values())),
            "shared_arrays": [f"{name}.{k}" for name, m in pm.items() for k in m.get("shared_arrays", [])],
            "optional_arrays": {f"{name}.{k}": v for name, m in pm.items()
                                for k, v in m.get("optional_arrays", {}).items()},
        }


def _load_sum(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> FittedModel:
    parts: dict[str, FittedModel] = {}
    for name, pm in meta["params"]["parts"].items():
        sub = {k[len(name) + 1:]: v for k, v in arrays.items() if k.startswith(name + ".")}
        pm = dict(pm)
        if isinstance(meta.get("diagnostics"), dict) and name in meta["diagnostics"]:
            pm["diagnostics"] = meta["diagnostics"][name]
        parts[name] = registry.load(pm, sub)
    return SumModel(parts)


def _fit_sum(inp: FitInput, **opts: Any) -> FittedModel:
    raise InputError("'sum' is not fitted directly: fit a baseline with components='separate'")


registry.register("sum", _fit_sum, _load_sum, description="per-component baseline models, summed",
                  input="components", tileable=False, listed=False)
