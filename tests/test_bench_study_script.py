"""bench/cbm_study.py: baselines come from the registry, and a failing one is an error naming it (never a
silent local refit)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from cbm import heldout
from tests.conftest import load_bench


@pytest.fixture(scope="module")
def study():
    return load_bench("cbm_study.py")


def test_a_failing_baseline_is_an_error_naming_it(study, monkeypatch, capsys, tmp_path):
    real = heldout.fit_model

    def broken(inp, kind, **opts):
        if kind == "hsh3":
            raise np.linalg.LinAlgError("SVD did not converge")
        return real(inp, kind, **opts)

    monkeypatch.setattr(heldout, "fit_model", broken)
    out = tmp_path / "s.csv"
    assert study.main(["--size", "16", "--scenes", "stone", "--variants", "cbm", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "baseline hsh3 failed on stone: LinAlgError: SVD did not converge" in err[0]
    assert not out.exists()


def test_rows_of_the_registered_baselines_and_a_variant_under_the_rings_protocol(study, tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert study.main(["--size", "16", "--scenes", "glossy", "--variants", "cbm,abl-no-shadow",
                       "--out", str(out)]) == 0
    with open(out, newline="") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert list(rows) == ["ptm", "hsh3", "cbm", "abl-no-shadow"]
    assert (rows["ptm"]["ncoef"], rows["hsh3"]["ncoef"]) == ("18", "27")  # the registry's PTM RGB and HSH3
    assert min(float(rows[b]["rmse_vs_best_baseline"]) for b in ("ptm", "hsh3")) == 1.0
    assert float(rows["cbm"]["rmse"]) < float(rows["ptm"]["rmse"])


def test_unknown_variant_is_a_usage_error(study, capsys):
    with pytest.raises(SystemExit) as e:
        study.main(["--variants", "cbm,nope"])
    assert e.value.code == 2 and "--variants: unknown ['nope']" in capsys.readouterr().err
