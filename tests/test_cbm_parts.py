"""The parts of a CBM fit (cbm.parts): the validated configuration, the shadow registry, the image-wide
parameters a tile replays, and the study module the product does not import."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.models.cbm import CONFIGS, VARIANTS, fit_cbm
from cbm.parts import (
    CbmConfig,
    ImageParams,
    ShadowContext,
    ShadowFit,
    ShadowModelBase,
    nth,
    register_shadow,
    shadow_model,
    shadow_names,
)


def lights(n: int = 24) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = np.sin(np.radians(20)) + (np.sin(np.radians(80)) - np.sin(np.radians(20))) * k / n
    az = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def lambert_input(h: int = 12, w: int = 10):
    """A matte tilted plane with a cast-shadowed corner, separated (direct + a dim cosine global)."""
    l = lights()
    n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    d = np.clip(l @ n, 0, None)[:, None, None, None] * np.ones((1, h, w, 1)) * np.array([0.6, 0.5, 0.4])
    d[l[:, 0] < -0.3, :3, :3] *= 0.05
    g = 0.05 * np.clip(l[:, 2], 0, None)[:, None, None, None] * np.ones((1, h, w, 3))
    return make_fit_input(l, d.astype(np.float32), g.astype(np.float32))


def test_variant_configs_keep_their_options() -> None:
    assert VARIANTS["cbm-height"] == {"shadow": "height", "global_model": "cosine", "spec_shape": "auto",
                                      "spec_space": "normal"}
    assert VARIANTS["cbm-phys"] == {**VARIANTS["cbm-height"], "shadow_residual": True}
    assert CbmConfig.from_options(**VARIANTS["cbm-compact"]) == CONFIGS["cbm-compact"]
    assert CONFIGS["cbm-rti"].plain_global and CONFIGS["cbm-logistic"].shadow == "logistic"
    with pytest.raises(dataclasses.FrozenInstanceError):
        CONFIGS["cbm-phys"].shadow = "none"  # type: ignore[misc]


@pytest.mark.parametrize("options,match", [
    (dict(base="quadratic"), "base must be one of"),
    (dict(spec_space="normal", spec_shape="gaussian"), "does not go with spec_space"),
    (dict(spec_camera=-1.0), "spec_camera must be"),
    (dict(global_model="cubic"), "global_model must be one of"),
    (dict(labels="otsu"), "labels must be one of"),
    (dict(shadow="raytraced"), "unknown shadow model 'raytraced'"),
    (dict(refine_base=-1), "refine_base must be an integer >= 0"),
    (dict(refine_base=1.5), "refine_base must be an integer >= 0"),
    (dict(prior=-0.1), "prior must be a number >= 0"),
    (dict(spatial=float("nan")), "spatial must be a number >= 0"),
    (dict(shadows="height"), r"unknown CBM option\(s\) \['shadows'\]"),
])
def test_config_is_validated(options, match) -> None:
    with pytest.raises(ValueError, match=match):
        CbmConfig.from_options(**options)


def test_options_override_the_config_and_unknown_ones_fail() -> None:
    inp = lambert_input()
    m = fit_cbm(inp, CONFIGS["cbm-phys"], global_model="gaussian")
    assert m.params["global_model"] == "gaussian" and m.params["shadow"] == "height"
    with pytest.raises(ValueError, match="unknown CBM option"):
        fit_cbm(inp, CONFIGS["cbm-phys"], shadw="none")


def test_a_registered_shadow_model_is_used_by_name() -> None:
    """A new shadow model is a ShadowModelBase with a name and ``fit``, registered by name."""

    class HalfShadow(ShadowModelBase):
        name = "half-test"
        halo = 2

        def fit(self, ctx: ShadowContext) -> ShadowFit:
            return ShadowFit(None, np.full(ctx.band.lum.shape, 0.5, np.float32), params={"half": True})

    register_shadow(HalfShadow())
    try:
        assert "half-test" in shadow_names() and shadow_model("half-test").halo == 2
        inp = lambert_input()
        half = fit_cbm(inp, shadow="half-test", specular=False, global_model="cosine")
        none = fit_cbm(inp, shadow="none", specular=False, global_model="cosine")
        assert half.params["half"] is True
        # with visibility 1/2 at every fit light the lit labels are the same: the same base
        np.testing.assert_array_equal(half.base.coef, none.base.coef)
    finally:
        from cbm import parts

        parts._SHADOWS.pop("half-test", None)


def test_image_params_recorded_then_replayed() -> None:
    inp = lambert_input()
    rec = ImageParams()
    whole = fit_cbm(inp, CONFIGS["cbm-logistic"], params=rec)
    assert rec.bright is not None and len(rec.label_floors) == 2 and len(rec.refine_noise) == 1
    assert rec.shadow_floor is not None and rec.final_noise is not None and rec.global_cap is not None
    assert rec.lobe is not None and rec.image_shape == (12, 10)
    # replaying the record gives the same fit; a different record changes it (the values are used)
    again = fit_cbm(inp, CONFIGS["cbm-logistic"], params=rec.copy())
    np.testing.assert_array_equal(again.render(lights(5)), whole.render(lights(5)))
    capped = rec.copy()
    capped.global_cap = 1e-3
    low = fit_cbm(inp, CONFIGS["cbm-logistic"], params=capped)
    assert low.global_.cap == 1e-3 and whole.global_.cap > 1e-3
    assert capped.global_cap == 1e-3 and rec.global_cap != 1e-3  # the copy is filled in, not the record


def test_nth_fills_in_order() -> None:
    assert nth((), 0, lambda: 1.0) == (1.0,)
    assert nth((1.0,), 0, lambda: 2.0) == (1.0,)
    assert nth((1.0,), 1, lambda: 2.0) == (1.0, 2.0)
    with pytest.raises(ValueError):
        nth((), 1, lambda: 2.0)


def test_product_does_not_import_the_study_module() -> None:
    code = ("import sys, numpy as np\n"
            "import cbm.fit, cbm.cli\n"
            "from cbm import models\n"
            "from cbm.data import make_fit_input\n"
            "names = models.names()\n"
            "l = np.array([[0.3, 0.1, 0.95], [-0.4, 0.2, 0.9], [0.1, -0.5, 0.86], [0.6, 0.6, 0.5],\n"
            "              [-0.5, -0.5, 0.7]])\n"
            "d = np.random.default_rng(0).random((5, 4, 4, 3)).astype(np.float32)\n"
            "cbm.fit.fit(make_fit_input(l, d, 0.1 * d), 'cbm')\n"
            "assert 'cbm.study' not in sys.modules, 'the product imported cbm.study'\n"
            "assert 'cbm-paper-class' not in names\n"
            "models.get('cbm-paper-class')  # a study kind by name: imported on first use\n"
            "assert 'cbm.study' in sys.modules and 'cbm-paper-class' in models.names()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
