"""The paper's CBM variants (registered on import): ``cbm-paper-class``, the paper literally (threshold
labels, Algorithm 1 classifier + distance soft mask, bilinear eq. 6 base, eq. 7 lobe with a per-pixel peak
direction, Gaussian eq. 8 global), and ``cbm-paper-interp``, the paper's interpolation (Sec. 2.1.1, eqs. 1-3)
of the stored direct images with the eq. 8 global."""

from __future__ import annotations

from typing import Any

from cbm.models.cbm import CONFIGS, register_variant
from cbm.parts import CbmConfig

PAPER_CONFIGS: dict[str, CbmConfig] = {
    "cbm-paper-class": CbmConfig(shadow="classifier", labels="threshold", base="bilinear", specular=True,
                                 global_model="gaussian", use_normals=False),
    "cbm-paper-interp": CbmConfig(shadow="interp", labels="threshold", base="bilinear", specular=False,
                                  global_model="gaussian"),
}
_DESCRIPTIONS = {
    "cbm-paper-class": "CBM as in the paper: Algorithm 1 shadow classifier, bilinear base, eq.7, eq.8 global",
    "cbm-paper-interp": "CBM as in the paper: shadow interpolation of stored direct images (eqs 1-3), eq.8",
}
for _name, _cfg in PAPER_CONFIGS.items():
    register_variant(_name, _cfg, _DESCRIPTIONS[_name])

# every registered variant's options, the product's and the paper's (``fit_cbm(inp, **VARIANTS[name])``)
VARIANTS: dict[str, dict[str, Any]] = {name: cfg.options() for name, cfg in {**CONFIGS, **PAPER_CONFIGS}.items()}
