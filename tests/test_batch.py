"""What `--model cbm` fits on plain images (`cbm fit`, `cbm batch`), and why a batch's model is the local fit's
bitwise wherever it runs (the residual CBM's fit does not depend on the BLAS thread count)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from cbm.cli import main
from cbm.commands.fit import plain_kind
from cbm.fit import fit_model
from cbm.io.images import write_image
from cbm.io.inputs import read_input
from cbm.io.lp import write_lp
from cbm.io.modelfile import load_model
from cbm.lights import hemisphere


def _plain_set(folder: Path, n: int = 14, size: int = 48, seed: int = 1) -> Path:
    """An .lp of plain 16-bit TIFFs (direct + global of the simulator's glossy scene, no separation)."""
    from cbm.synth.scene import make_scene

    ae = np.radians(np.array(hemisphere(n)))
    dirs = np.stack([np.cos(ae[:, 1]) * np.cos(ae[:, 0]), np.cos(ae[:, 1]) * np.sin(ae[:, 0]), np.sin(ae[:, 1])],
                    axis=1)
    s = make_scene("glossy", size=(size, size), seed=seed)
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"img{i:02d}.tif" for i in range(n)]
    for name, x in zip(names, dirs, strict=True):
        img = np.clip(s.direct(x) + s.global_(x), 0, 1)
        write_image(folder / name, np.round(img * 65535).astype(np.uint16), fsync=False, verify=False)
    write_lp(folder / "set.lp", names, dirs)
    return folder / "set.lp"


def _same(a, b) -> None:
    aa, bb = a.fitted.arrays(), b.fitted.arrays()
    assert sorted(aa) == sorted(bb)
    for k in aa:
        assert np.array_equal(np.asarray(aa[k]), np.asarray(bb[k])), k


def test_plain_cbm_is_the_residual_cbm_and_the_physics_alone_stays_selectable():
    assert plain_kind("cbm", separated=False) == "cbm-rti-res"
    assert plain_kind("cbm", separated=True) == "cbm"  # separated input: the product's CBM as registered
    assert plain_kind("cbm-rti", separated=False) == "cbm-rti"
    assert plain_kind("validated", separated=False) == "validated"


def test_cbm_fit_and_batch_of_plain_images_fit_cbm_rti_res(tmp_path, capsys):
    lp = _plain_set(tmp_path / "s", n=12, size=32)
    assert main(["fit", str(lp), "--model", "cbm", "--out", str(tmp_path / "f.cbm"), "--no-progress"]) == 0
    assert "fitting cbm-rti-res" in capsys.readouterr().err
    assert main(["fit", str(lp), "--model", "cbm-rti", "--out", str(tmp_path / "p.cbm"), "--no-progress"]) == 0
    assert load_model(tmp_path / "p.cbm").kind == "cbm-rti"
    out = tmp_path / "out"
    assert main(["batch", str(lp), "--out", str(out), "--model", "cbm"]) == 0
    with open(out / "summary.csv", newline="", encoding="utf-8") as f:
        [row] = list(csv.DictReader(f))
    assert row["model"] == "cbm-rti-res" and row["status"] == "fitted"
    local = fit_model(read_input(lp), "cbm-rti-res", components="total")
    for got in (load_model(tmp_path / "f.cbm", mmap=False), load_model(out / "set.cbm", mmap=False)):
        assert got.kind == "cbm-rti-res"
        _same(local, got)


@pytest.mark.parametrize("seed", [1, 2])
def test_residual_cbm_fit_does_not_depend_on_the_blas_thread_count(tmp_path, seed):
    # the cause of a resumed `cbm batch` differing from the local fit: an untiled local fit ran the residual's
    # float32 products on every BLAS thread, a tile or a Dask task on one, and the per-pixel choice between
    # near-tied leave-one-out errors flipped (on these inputs: res.base, res.alpha)
    inp = read_input(_plain_set(tmp_path / "s", seed=seed))
    with threadpool_limits(limits=2, user_api="blas"):
        many = fit_model(inp, "cbm-rti-res", components="total")
    with threadpool_limits(limits=1, user_api="blas"):
        one = fit_model(inp, "cbm-rti-res", components="total")
    _same(many, one)
