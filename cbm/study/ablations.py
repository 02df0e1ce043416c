"""Ablations of the best variant (``cbm``) and the true-shadow oracle, as options of ``fit_cbm`` (what
``bench/cbm_study.py`` compares)."""

from __future__ import annotations

from typing import Any

from cbm.models.cbm import VARIANTS as REGISTERED

ABLATIONS: dict[str, dict[str, Any]] = {
    "abl-class-ratio-lambert": dict(REGISTERED["cbm-phys"], shadow="classifier"),
    "abl-logistic-biquad-feat": dict(REGISTERED["cbm-logistic"], shadow_features="biquadratic"),
    "abl-logistic-spatial": dict(REGISTERED["cbm-logistic"], spatial=0.1),
    "abl-bilinear-base": dict(REGISTERED["cbm-phys"], base="bilinear", spec_space="light", spec_shape="gaussian"),
    "abl-no-refine": dict(REGISTERED["cbm-phys"], refine_base=0),
    "abl-no-specular": dict(REGISTERED["cbm-phys"], specular=False),
    # the paper's eq. 7 lobe (per-pixel peak in light coordinates; the default until the microfacet lobe)
    "abl-eq7-lobe": dict(REGISTERED["cbm-phys"], spec_space="light", spec_shape="gaussian"),
    "abl-cauchy-lobe": dict(REGISTERED["cbm-phys"], spec_space="light", spec_shape="cauchy"),
    "abl-halfvector-lobe": dict(REGISTERED["cbm-phys"], spec_space="half", spec_shape="gaussian"),
    "abl-fill-unseen-lobes": dict(REGISTERED["cbm-phys"], spec_space="light", spec_shape="gaussian", spec_fill=True),
    "abl-ggx-distant": dict(REGISTERED["cbm-phys"], spec_shape="ggx", spec_camera="distant"),
    "abl-linear-global": dict(REGISTERED["cbm-phys"], global_model="linear"),
    "abl-no-shadow": dict(REGISTERED["cbm-phys"], shadow="none"),
    "oracle-true-shadow": dict(REGISTERED["cbm-phys"], shadow="true"),
}
