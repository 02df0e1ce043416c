"""The model container: a fitted model plus what it was fitted on (light set, encoding of the inputs, image
shape, provenance). What `cbm.io.modelfile` saves and loads, and what the render and eval commands use.

`Model.render` returns images in the *input's* units: linear float for linear inputs, sRGB-encoded values
in [0, 1] for sRGB inputs (``encoded=False`` gives linear in both cases). Lights are rendered in chunks so
memory stays bounded by ``max_pixels``, not by the number of lights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.errors import InputError
from cbm.models import FittedModel, check_light_dirs

# values per render chunk (lights x H x W x C): 128 MB of float32, as `cbm render --lp` renders
# (cbm.render.RENDER_CHUNK_VALUES). Work that does not depend on the light (a CBM's lobe normals and view
# directions, the residual's weights read from memory) is done once per chunk: at 1024^2 a chunk of one light
# (the earlier 4 M values) rendered `cbm` at a fifth of the speed of ten
DEFAULT_RENDER_PIXELS = 1 << 25


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding of linear values (clipped to [0, 1]); same as cbm.io.images.linear_to_srgb,
    repeated here because numerical modules do not import cbm.io."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Model:
    """A fitted model and its context.

    Attributes
    ----------
    fitted : FittedModel
    light_dirs : (N, 3) the fit light set
    shape : (H, W, C)
    encoding : encoding of the source images ("linear" or "srgb")
    names : per-light source names of the fit set
    info : provenance (fit seconds, options, source, software version)
    """

    fitted: FittedModel
    light_dirs: np.ndarray
    shape: tuple[int, int, int]
    encoding: str = "linear"
    names: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return str(self.fitted.kind)

    @property
    def meta(self) -> dict[str, Any]:
        return self.fitted.meta()

    @property
    def diagnostics(self) -> dict[str, Any]:
        return dict(self.fitted.meta().get("diagnostics", {}))

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *, combine: bool = False,
               encoded: bool = True, max_pixels: int = DEFAULT_RENDER_PIXELS) -> np.ndarray:
        """Render (M, 3) lights -> (M, H, W, C) float32 in the input's encoding (or (1, H, W, C) combined).

        intensities: (M,) or (M, C) per-light scale (colour); combine: sum the lights into one image.
        encoded: apply the input's encoding (sRGB) after summing; False = linear.
        """
        l = check_light_dirs(light_dirs)
        m = l.shape[0]
        k = None if intensities is None else np.asarray(intensities, np.float32)
        if k is not None and (k.shape[0] != m or k.ndim not in (1, 2)):
            raise InputError(f"intensities: expected ({m},) or ({m}, C), got {k.shape}")
        h, w, c = self.shape
        step = max(1, int(max_pixels) // max(1, h * w * c))
        if 0 < m <= step:  # one chunk: the model's own result, not a copy of it
            out = np.asarray(self.fitted.render(l, k, combine=combine), np.float32)
            return linear_to_srgb(out) if encoded and self.encoding == "srgb" else out
        out = np.zeros((1 if combine else m, h, w, c), np.float32)
        for i in range(0, m, step):
            j = min(m, i + step)
            r = self.fitted.render(l[i:j], None if k is None else k[i:j], combine=combine)
            if combine:
                out += r
            else:
                out[i:j] = r
        if encoded and self.encoding == "srgb":
            out = linear_to_srgb(out)
        return out
