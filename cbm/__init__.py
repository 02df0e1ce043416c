"""Component Based Modeling of surface appearance: separation, per-component models, baselines, rendering
and evaluation. Arrays in, arrays out: the numerical modules read no files and print nothing (cbm.io and
cbm.cli are the only places that touch files)."""

__version__ = "0.1.0"
