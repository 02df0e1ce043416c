"""Benchmarks, one command each: ``python -m bench.NAME`` from the repository root (tables printed, CSV/PNG
written to bench/out/). The held-out relighting ones share the evaluation core and light protocols of
:mod:`cbm.heldout`."""
