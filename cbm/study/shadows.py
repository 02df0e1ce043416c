"""The studies' shadow models (registered on import): the paper's classifier and interpolation, and the
true-shadow oracle's labels."""

from __future__ import annotations

import numpy as np

from cbm.parts import ShadowContext, ShadowFit, ShadowModelBase, register_shadow
from cbm.shadows import fit_classifier


class ClassifierShadowModel(ShadowModelBase):
    """The paper's Algorithm 1: a per-pixel biquadratic classifier of the lit labels, with a distance soft
    mask (``CbmConfig.soft_mask``)."""

    name = "classifier"

    def fit(self, ctx: ShadowContext) -> ShadowFit:
        band = ctx.band
        N, H, W, _ = band.shape
        sh = fit_classifier(ctx.base.lit.reshape(N, H, W), band.light, band.valid)
        return ShadowFit(sh, sh.mask(band.light, soft=ctx.config.soft_mask).reshape(N, H * W))


class InterpShadowModel(ShadowModelBase):
    """The paper's Sec. 2.1.1: the captured direct images are stored with their lit labels and interpolated
    at render time (eqs. 1-3, which look 16 rows away); no base, shadow or lobe."""

    name = "interp"
    halo = 16
    keeps_direct_images = True

    def fit(self, ctx: ShadowContext) -> ShadowFit:
        band = ctx.band
        N, H, W, _ = band.shape
        lit = ctx.base.lit
        return ShadowFit(None, lit.astype(np.float32), stack=np.moveaxis(band.direct, 0, 2).copy(),
                         stack_lit=np.moveaxis(lit.reshape(N, H, W), 0, 2).copy(),
                         stack_dirs=band.light.astype(np.float32))


class TrueShadowModel(ShadowModelBase):
    """Fitted like ``none`` but with the lit labels as the lobe's visibility: the model the true-shadow
    oracle (:class:`cbm.study.oracle.TrueShadowOracle`) renders with given masks."""

    name = "true"

    def fit(self, ctx: ShadowContext) -> ShadowFit:
        return ShadowFit(None, ctx.base.lit.astype(np.float32))


for _model in (ClassifierShadowModel(), InterpShadowModel(), TrueShadowModel()):
    register_shadow(_model)
