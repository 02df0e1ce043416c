"""Fits on a Dask LocalCluster (processes, loopback only, 2 workers): the distributed fit equals the local fit
(bitwise: the same tiles, fitted alike, stitched alike), batch equals per-input fits, a worker killed mid-fit
is survived and a killed batch resumes."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from cbm.cli import main  # noqa: E402
from cbm.distributed import connect, fit_distributed, open_source  # noqa: E402
from cbm.fit import fit_model  # noqa: E402
from cbm.io.images import write_image  # noqa: E402
from cbm.io.inputs import read_input  # noqa: E402
from cbm.io.lp import write_lp  # noqa: E402
from cbm.io.modelfile import load_model  # noqa: E402


def _dirs(n: int) -> np.ndarray:
    from cbm.lights import hemisphere

    ae = np.radians(np.array(hemisphere(n)))
    a, e = ae[:, 0], ae[:, 1]
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=1)


def plain_lp(folder: Path, size: tuple[int, int] = (48, 40), n: int = 12, scene: str = "glossy",
             seed: int = 1, gain: float = 1.0) -> Path:
    """A plain .lp of 16-bit TIFFs of a simulator scene (direct + global, times ``gain``: > 1 saturates)."""
    from cbm.synth.scene import make_scene

    folder.mkdir(parents=True, exist_ok=True)
    s = make_scene(scene, size=size, seed=seed)
    names = []
    for i, x in enumerate(_dirs(n)):
        names.append(f"img{i:02d}.tif")
        img = np.clip(gain * (s.direct(x) + s.global_(x)), 0, 1)
        write_image(folder / names[-1], np.round(img * 65535).astype(np.uint16), fsync=False, verify=False)
    write_lp(folder / f"{folder.name}.lp", names, _dirs(n))
    return folder / f"{folder.name}.lp"


def separated_folder(folder: Path, size: tuple[int, int] = (160, 32), n: int = 14) -> Path:
    """A `cbm separate` output folder (direct.lp, global.lp, float TIFFs): staged for the workers."""
    from cbm.synth.scene import make_scene

    folder.mkdir(parents=True, exist_ok=True)
    s = make_scene("stone", size=size, seed=2)
    dn, gn = [], []
    for i, x in enumerate(_dirs(n)):
        dn.append(f"d{i:02d}.tif")
        gn.append(f"g{i:02d}.tif")
        write_image(folder / dn[-1], np.asarray(s.direct(x), np.float32), fsync=False, verify=False)
        write_image(folder / gn[-1], np.asarray(s.global_(x), np.float32), fsync=False, verify=False)
    write_lp(folder / "direct.lp", dn, _dirs(n))
    write_lp(folder / "global.lp", gn, _dirs(n))
    return folder


@pytest.fixture(scope="module")
def client():
    with connect("local:2") as c:
        yield c


def _same(a, b) -> None:
    """Equal models: every array bitwise, and their renders of a few lights."""
    aa, bb = a.fitted.arrays(), b.fitted.arrays()
    assert sorted(aa) == sorted(bb)
    for k in aa:
        assert np.array_equal(np.asarray(aa[k]), np.asarray(bb[k])), k
    lights = _dirs(5)
    assert np.array_equal(a.render(lights), b.render(lights))


@pytest.mark.parametrize("kind", ["ptm", "cbm-rti"])
def test_distributed_fit_equals_local_fit_by_path(tmp_path, client, kind):
    lp = plain_lp(tmp_path / "s", size=(160, 32))  # cbm's bands are >= 16 x its halo rows high
    local = fit_model(read_input(lp), kind, tile_pixels=400)
    dist = fit_distributed(open_source(lp), kind, client, tile_pixels=400)
    assert dist.info["scheduler"]["tasks"] >= 3  # really tiled
    _same(local, dist)


def test_prepared_state_is_memory_mapped_by_the_tasks(tmp_path, client, monkeypatch):
    # CBM's per-pixel prepared state (base, labels, height field) goes to the workers as staged files that
    # each task memory-maps (its band's rows), not as a copy per worker; the model is the local fit's
    import cbm.distributed as dist_mod

    staged: list[dict] = []

    def recording(opts, folder):
        staged.append(real(opts, folder))
        return staged[-1]

    real = dist_mod.stage_state
    monkeypatch.setattr(dist_mod, "MAP_BYTES", 0)
    monkeypatch.setattr(dist_mod, "stage_state", recording)
    lp = plain_lp(tmp_path / "m", size=(160, 32))
    local = fit_model(read_input(lp), "cbm-rti", tile_pixels=400)
    dist = fit_distributed(open_source(lp), "cbm-rti", client, tile_pixels=400, scratch=tmp_path / "scratch")
    mapped = staged[0]["prepared"]
    assert isinstance(mapped, dist_mod.Mapped) and mapped.value.height is None
    assert {k for k, _ in mapped.paths} == {"coef", "lit", "fitw", "height"}
    _same(local, dist)
    assert list((tmp_path / "scratch").iterdir()) == []  # the staged state is removed


@pytest.mark.parametrize("kind", ["cbm-rti", "rbf"])
def test_prepare_on_bands_equals_prepare_on_the_whole_input(tmp_path, kind):
    # the client prepares a plain .lp from its bands (never the whole stack): the same image-wide numbers
    import pickle

    from cbm import models as registry
    from cbm.distributed import BandedInput, bands_of

    lp = plain_lp(tmp_path / "p", size=(160, 32), gain=2.5)
    inp = read_input(lp)
    assert inp.valid is not None and not inp.valid.all()  # saturated samples: the mask is read too
    spec = registry.get(kind)
    assert spec.prepare is not None
    whole = spec.prepare(inp, tile_pixels=400)
    with bands_of(open_source(lp), None) as bands:
        banded = spec.prepare(BandedInput(bands), tile_pixels=400)  # type: ignore[arg-type]
    assert sorted(whole) == sorted(banded) and whole
    # every number of the prepared state (arrays, image-wide parameters) bitwise: their pickles are equal
    assert pickle.dumps(banded) == pickle.dumps(whole)


def test_untileable_validated_fit_is_one_task_equal_to_local(tmp_path, client):
    lp = plain_lp(tmp_path / "v", size=(48, 40), n=16)
    dist = fit_distributed(open_source(lp), "validated", client)
    assert dist.info["scheduler"]["tasks"] == 1
    _same(fit_model(read_input(lp), "validated"), dist)


def test_local_cluster_listens_on_loopback_only(client):
    addrs = [client.scheduler.address, *client.scheduler_info()["workers"]]
    assert len(addrs) == 3 and all(a.startswith("tcp://127.0.0.1:") for a in addrs)


def test_distributed_cbm_on_staged_components_equals_local(tmp_path, client):
    # separated input: read whole by the client, staged as .npy for the workers; the height field is
    # prepared on the client and broadcast
    f = separated_folder(tmp_path / "sep")
    local = fit_model(read_input(f), "cbm", tile_pixels=400)
    dist = fit_distributed(open_source(f), "cbm", client, tile_pixels=400, scratch=tmp_path / "scratch")
    assert dist.info["scheduler"]["tasks"] >= 3
    _same(local, dist)
    assert list((tmp_path / "scratch").iterdir()) == []  # the staged components are removed


def test_cli_fit_scheduler_equals_local_fit(tmp_path, client):
    lp = plain_lp(tmp_path / "big", size=(300, 256), n=8)  # more than one default tile (65536 px)
    addr = client.scheduler.address
    assert main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "d.cbm"), "--scheduler", addr,
                 "--no-progress"]) == 0
    assert main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "l.cbm"), "--no-progress"]) == 0
    d, l = load_model(tmp_path / "d.cbm", mmap=False), load_model(tmp_path / "l.cbm", mmap=False)
    assert d.info["scheduler"]["tiles"] == 2 and d.info["scheduler"]["tasks"] == 1  # both bands in one task
    _same(l, d)


def test_bad_scheduler_is_a_one_line_error(tmp_path, capsys):
    lp = plain_lp(tmp_path / "s", n=6)
    assert main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m.cbm"), "--scheduler",
                 "local:0"]) == 2
    assert "expected local:N" in capsys.readouterr().err
    assert not (tmp_path / "m.cbm").exists()


def _summary(folder: Path) -> list[dict[str, str]]:
    with open(folder / "summary.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_batch_equals_per_input_fits_and_goes_on_past_a_failure(tmp_path, client):
    a = plain_lp(tmp_path / "a", seed=1)
    b = plain_lp(tmp_path / "b", scene="stone", seed=3)
    bad = tmp_path / "bad.lp"
    bad.write_text("not an lp\n")
    out = tmp_path / "out"
    addr = client.scheduler.address
    assert main(["batch", str(a), str(bad), str(b), "--out", str(out), "--model", "cbm", "--heldout", "4",
                 "--scheduler", addr]) == 1  # one input failed
    rows = _summary(out)
    assert [r["status"] for r in rows][::2] == ["fitted", "fitted"]
    assert rows[1]["status"].startswith("failed: ") and "bad.lp" in rows[1]["status"]
    assert {r["model"] for r in rows[::2]} == {"cbm-rti-res"}  # plain input: the variant `cbm fit` picks
    for lp, r in ((a, rows[0]), (b, rows[2])):
        inp = read_input(lp)
        keep = [i for i in range(inp.n_lights) if i % 4 != 3]
        local = fit_model(inp.lights(keep), "cbm-rti-res", components="total")
        got = load_model(out / f"{lp.stem}.cbm", mmap=False)
        _same(local, got)
        held = inp.lights([i for i in range(inp.n_lights) if i % 4 == 3])
        err = float(np.sqrt(np.mean((local.render(held.light_dirs, encoded=False) - held.total()) ** 2,
                                    dtype=np.float64)))
        assert float(r["heldout_rmse"]) == pytest.approx(err, rel=1e-5)
        assert 0 < err < 0.1


def test_worker_killed_mid_fit_is_survived(tmp_path, client):
    lp = plain_lp(tmp_path / "k", size=(192, 32), n=16)
    local = fit_model(read_input(lp), "cbm-rti", tile_pixels=160)
    pids = client.run(os.getpid)
    killed: list[tuple[int, int, int]] = []

    def kill_one(done: int, total: int) -> None:
        if killed or done < 1:
            return
        busy = [w for w, keys in client.processing().items() if keys and w in pids]
        if busy and done < total:
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed.append((pids[busy[0]], done, total))

    dist = fit_distributed(open_source(lp), "cbm-rti", client, tile_pixels=160, progress=kill_one)
    assert killed, "no worker was busy to kill"
    pid, done, total = killed[0]
    assert done < total
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # it really died (the nanny started a new worker process)
    _same(local, dist)
    client.wait_for_workers(2, timeout=60)


def test_batch_resumes_after_a_kill(tmp_path, client):
    inputs = [plain_lp(tmp_path / n, size=(48, 48), n=14, seed=i) for i, n in enumerate(("p", "q", "r"))]
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cbm", "batch", *map(str, inputs), "--out", str(out), "--model", "cbm",
           "--scheduler", client.scheduler.address]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (out / "p.cbm").is_dir() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    assert (out / "p.cbm").is_dir()
    first = {r["input"]: r["status"] for r in _summary(out)} if (out / "summary.csv").exists() else {}
    assert first.get(str(inputs[2])) is None  # killed before the last input
    assert main(cmd[3:]) == 0
    rows = _summary(out)
    assert [r["input"] for r in rows] == [str(p) for p in inputs]
    assert rows[0]["status"] == "skipped (complete)"
    assert rows[2]["status"] == "fitted"
    for lp in inputs:
        _same(fit_model(read_input(lp), "cbm-rti-res", components="total"),
              load_model(out / f"{lp.stem}.cbm", mmap=False))


class _Tile:
    """A band model as `write_rows` sees it: its meta and arrays."""

    def __init__(self, arrays: dict, shared: tuple[str, ...] = ()) -> None:
        self._arrays, self._meta = arrays, {"kind": "fake", "shared_arrays": list(shared)}

    def meta(self) -> dict:
        return self._meta

    def arrays(self) -> dict:
        return self._arrays


def test_write_rows_writes_exactly_its_rows_and_refuses_another_layout(tmp_path):
    from cbm.distributed import create_arrays, write_rows

    files = create_arrays(tmp_path, {"coef": (np.dtype(np.float32), (10, 3, 2)), "mask": (np.dtype(bool), (10, 3))})
    for f in files.values():
        np.load(f.path, mmap_mode="r+")[:] = 1
    rng = np.random.default_rng(0)
    coef = rng.random((6, 3, 2)).astype(np.float32)
    mask = rng.random((6, 3)) < 0.5
    tile = _Tile({"coef": coef, "mask": mask, "grid": np.zeros(4)}, shared=("grid",))
    assert write_rows(files, tile, 4, (1, 4))  # its own rows 1..3 of its window go to image rows 4..6
    got_c, got_m = np.load(files["coef"].path), np.load(files["mask"].path)
    assert np.array_equal(got_c[4:7], coef[1:4]) and np.array_equal(got_m[4:7], mask[1:4])
    assert (got_c[:4] == 1).all() and (got_c[7:] == 1).all() and got_m[:4].all() and got_m[7:].all()
    # another dtype (or a missing array): nothing written, the caller joins the tile itself
    assert not write_rows(files, _Tile({"coef": coef.astype(np.float64), "mask": mask}), 0, (0, 3))
    assert not write_rows(files, _Tile({"coef": coef}), 0, (0, 3))
    assert (np.load(files["coef"].path)[:4] == 1).all()


def test_workers_write_the_model_into_its_folder_and_the_client_commits_it(tmp_path, client, monkeypatch):
    # the tasks write their rows into the model folder's .npy files (the client only the first tasks', whose
    # bands set the layout); save_model keeps those files in place (the same inodes) and renames the folder
    import cbm.distributed as dist_mod
    from cbm.io.modelfile import save_model, staging_folder

    by_client: list[int] = []
    real = dist_mod.write_rows

    def counting(files, tile, row, crop):
        by_client.append(row)
        return real(files, tile, row, crop)

    monkeypatch.setattr(dist_mod, "write_rows", counting)
    lp = plain_lp(tmp_path / "w", size=(160, 32))
    out = tmp_path / "models" / "w.cbm"
    staged = staging_folder(out)
    assert staged.parent == out.parent and staged.name.startswith(".w.cbm.")
    dist = fit_distributed(open_source(lp), "ptm", client, tile_pixels=400, staged=staged)
    tiles, tasks = dist.info["scheduler"]["tiles"], dist.info["scheduler"]["tasks"]
    assert tasks >= 4 and 0 < len(by_client) < tiles  # most bands were written by the workers
    assert not out.exists()  # nothing looks like a model before the commit
    inodes = {p.name: p.stat().st_ino for p in staged.iterdir()}
    assert inodes and not (staged / "model.json").exists()
    save_model(dist, out, staged=staged)
    assert not staged.exists() and sorted(p.name for p in out.parent.iterdir()) == ["w.cbm"]
    assert {p.name: p.stat().st_ino for p in out.iterdir() if p.name != "model.json"} == inodes  # not copied
    _same(fit_model(read_input(lp), "ptm", tile_pixels=400), load_model(out, mmap=False))


def test_a_failed_distributed_fit_leaves_nothing(tmp_path, client, monkeypatch):
    import errno

    import cbm.distributed as dist_mod
    from cbm.io.modelfile import staging_folder

    def full(files, tile, row, crop):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dist_mod, "write_rows", full)
    lp = plain_lp(tmp_path / "f", size=(160, 32))
    out = tmp_path / "models" / "f.cbm"
    staged = staging_folder(out)
    with pytest.raises(OSError):
        fit_distributed(open_source(lp), "ptm", client, tile_pixels=400, staged=staged)
    assert list(out.parent.iterdir()) == []  # the staging folder removed; no model


def test_fit_killed_while_workers_write_leaves_no_model_and_reruns(tmp_path, client):
    # the client killed mid-fit (what `cbm fit --scheduler` does, with small tiles so that there are many
    # tasks): the rows already written are in a hidden staging folder without a header, nothing at --out
    lp = plain_lp(tmp_path / "r", size=(192, 32), n=16)
    out = tmp_path / "models" / "r.cbm"
    script = ("import sys; from distributed import Client; from cbm.distributed import fit_distributed, open_source;"
              "from cbm.io.modelfile import save_model, staging_folder\n"
              "with Client(sys.argv[1]) as c:\n"
              "    st = staging_folder(sys.argv[3])\n"
              "    m = fit_distributed(open_source(sys.argv[2]), 'cbm-rti', c, tile_pixels=160, staged=st)\n"
              "    save_model(m, sys.argv[3], staged=st)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, client.scheduler.address, str(lp), str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while (not any(out.parent.glob(".r.cbm.*/*.npy")) and proc.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL, "the fit ended before the workers wrote"
    assert not out.exists() and not any(out.parent.glob(".r.cbm.*/model.json"))
    assert main(["fit", str(lp), "--model", "cbm-rti", "--out", str(out), "--scheduler", client.scheduler.address,
                 "--no-progress"]) == 0
    _same(fit_model(read_input(lp), "cbm-rti"), load_model(out, mmap=False))
