"""`cbm report`: one self-contained page with every section, for a simulated capture and for a model."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cbm.cli import main

SECTIONS = ("Capture summary", "Direct and global components", "Renders at held-out lights",
            "Error distribution", "Model size, speed and accuracy")


def _offline(html: str) -> None:
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)  # nothing from a network
    assert "<script" not in html  # a static page


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from rig.cli import main as rig_main

    root = tmp_path_factory.mktemp("s") / "session"
    assert rig_main(["capture", "--positions", "hemisphere30.yaml", "--out", str(root), "--size", "32",
                     "--scene", "cloth", "--no-progress"]) == 0
    return root


def test_report_of_a_simulated_capture_has_every_section(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.html"
    assert main(["report", str(session), "--out", str(out), "--kinds", "cbm,ptm"]) == 0
    html = out.read_text()
    _offline(html)
    for s in SECTIONS:
        assert f">{s}</h2>" in html, s
    assert 'class="missing"' not in html  # a simulated capture has data for every section
    assert html.count("data:image/png;base64,") >= 1 + 8 + 3 * (1 + 2 * 2) + 2  # plots, components, renders
    for kind in ("cbm", "ptm"):
        assert re.search(rf"<td>{kind}</td><td>\d+\.\d\d</td>", html)  # RMSE row of the error table
    assert "held-out light" in html and "complete" in html  # manifest status


def test_report_of_plain_rti_input_says_components_are_missing(tmp_path: Path) -> None:
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp

    rng = np.random.default_rng(0)
    az = np.deg2rad(np.arange(0, 360, 24))
    el = np.deg2rad(np.tile([25.0, 45.0, 70.0], 5))
    l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    n = rng.normal(size=(16, 16, 3)) * 0.2 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    names = []
    for i, x in enumerate(l):
        img = np.clip(n @ x, 0, None)[..., None] * np.array([0.6, 0.5, 0.4])
        names.append(f"i{i}.png")
        write_image(tmp_path / names[-1], (img * 65535).astype(np.uint16))
    write_lp(tmp_path / "a.lp", names, l)
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "a.lp"), "--out", str(out), "--kinds", "ptm,nonexistent"]) == 0
    html = out.read_text()
    _offline(html)
    assert "not separated" in html and "nonexistent" in html  # a failing kind is reported, not a crash


def test_report_of_a_model(tmp_path: Path) -> None:
    from cbm.data import FitInput
    from cbm.fit import fit_model
    from cbm.io.modelfile import save_model

    rng = np.random.default_rng(1)
    l = rng.normal(size=(20, 3)) * [1, 1, 0.3] + [0, 0, 1]
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    imgs = rng.uniform(0, 1, (20, 8, 8, 3)).astype(np.float32)
    save_model(fit_model(FitInput(light_dirs=l, direct=imgs), "ptm"), tmp_path / "m")
    out = tmp_path / "r.html"
    assert main(["report", str(tmp_path / "m"), "--out", str(out)]) == 0
    html = out.read_text()
    _offline(html)
    assert "no held-out truth" in html and "coefficients / pixel" in html
    assert main(["report", str(tmp_path / "absent"), "--out", str(out)]) == 2
