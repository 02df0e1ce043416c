"""Files the tools write (frames, renders, model folders) get the umask's ordinary permissions, not the
0600 / 0700 of the temporary files they are written through: sessions and models are shared in a lab."""

from __future__ import annotations

import os
import stat

import numpy as np

from cbm.data import make_fit_input
from cbm.fit import fit_model
from cbm.io.images import write_image


def _umask() -> int:
    u = os.umask(0o022)
    os.umask(u)
    return u


def test_images_get_umask_permissions(tmp_path):
    for name in ("a.png", "b.tif", "c.exr"):
        write_image(tmp_path / name, np.zeros((4, 5, 3), np.float32) + 0.5)
        assert stat.S_IMODE(os.stat(tmp_path / name).st_mode) == 0o666 & ~_umask(), name


def test_model_folder_and_files_get_umask_permissions(tmp_path):
    from cbm.io.modelfile import save_model

    rng = np.random.default_rng(0)
    l = rng.normal(size=(12, 3))
    l[:, 2] = np.abs(l[:, 2]) + 0.3
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    d = rng.random((12, 3, 4, 3)).astype(np.float32)
    out = tmp_path / "m.cbm"
    save_model(fit_model(make_fit_input(l, d), "ptm"), out)
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o777 & ~_umask()
    for f in out.iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o666 & ~_umask(), f.name
