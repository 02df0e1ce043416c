"""Study-only code: what the benchmarks compare the product against, never what it runs.

- :mod:`cbm.study.shadows`: the shadow models of the studies, registered with :func:`cbm.parts.register_shadow`:
  ``classifier`` (the paper's Algorithm 1), ``interp`` (the paper's interpolation of the stored direct
  images, Sec. 2.1.1) and ``true`` (lit labels for the lobe, rendered with given masks by
  :class:`TrueShadowOracle`).
- :mod:`cbm.study.paper`: the paper's variants ``cbm-paper-class`` and ``cbm-paper-interp``, registered with
  the model registry.
- :mod:`cbm.study.ablations`: the ablations of ``bench/cbm_study.py``.
- :mod:`cbm.study.oracle`: :class:`TrueShadowOracle`.

The product (``cbm.fit``, the CLI) does not import this package. A bench, ``cbm bench`` or a test imports it
to offer the study's variants; the registries (``cbm.models.get``, ``cbm.parts.shadow_model``) import it on
first use of one of its names, so a model file of a paper variant still loads and ``cbm fit --model
cbm-paper-class`` still fits.
"""

from __future__ import annotations

from cbm.study import shadows as shadows  # noqa: F401  (registers the study's shadow models first)
from cbm.study.ablations import ABLATIONS
from cbm.study.oracle import TrueShadowOracle
from cbm.study.paper import PAPER_CONFIGS, VARIANTS

__all__ = ["ABLATIONS", "PAPER_CONFIGS", "TrueShadowOracle", "VARIANTS"]
