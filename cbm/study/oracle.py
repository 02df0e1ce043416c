"""The true-shadow oracle: a model rendered with given (true) shadow masks, to bound what shadows cost."""

from __future__ import annotations

from typing import Any

import numpy as np

from cbm.models import apply_intensities, check_light_dirs
from cbm.models.cbm import CbmModel


class TrueShadowOracle:
    """Study helper: a model rendered with given (true) shadow masks (M, H, W), to bound what shadows cost
    (fit the model with ``shadow="true"``: lit labels for its lobe)."""

    def __init__(self, model: CbmModel, vis: np.ndarray | None):
        self.model = model
        self.vis = vis
        self.kind = model.kind

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        m = self.model
        l = check_light_dirs(light_dirs)
        assert m.base is not None and self.vis is not None and len(self.vis) == len(l)
        out = (m.base.luminance(l) * self.vis)[..., None] * m.base.chroma[None]
        if m.specular is not None:
            out = out + m.specular.render(l, out.shape[-1]) * self.vis[..., None]
        if m.global_ is not None:
            out = out + m.global_.render(l)
        return apply_intensities(out, intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        return self.model.arrays()

    def meta(self) -> dict[str, Any]:
        return self.model.meta()
