"""`cbm separate` end to end: an .lp of pattern folders (shuffled file names) and a simulated session, checked
against the simulator's ground truth; user errors exit 2 with one line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbm.cli import main
from cbm.io.images import read_image, write_image
from cbm.io.lp import read_lp
from cbm.patterns import PatternConfig


def rel(est: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(est - true) / np.linalg.norm(true))


def to16(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0, 1) * 65535).astype(np.uint16)


@pytest.fixture(scope="module")
def lp_capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    from cbm.synth.capture import simulate_stack
    from cbm.synth.scene import light_dir, make_scene

    root = tmp_path_factory.mktemp("lpcap")
    scene = make_scene("stone", (48, 48), seed=1)
    rng = np.random.default_rng(0)
    rows, truth = [], {}
    for i, (az, el) in enumerate([(0.0, 70.0), (120.0, 45.0), (240.0, 55.0)]):
        l = light_dir(az, el)
        ss = simulate_stack(scene, l, PatternConfig(square=8, step=4).patterns(), seed=i)
        folder = root / f"light {i}"  # a space: the output name must be sanitized
        folder.mkdir()
        for k in rng.permutation(len(ss.frames)):  # any file names, any order
            write_image(folder / f"img_{rng.integers(1_000_000):06d}_{k}.png", to16(ss.frames[k]))
        write_image(folder / "white.png", to16(ss.white))
        write_image(folder / "black.png", to16(ss.black))
        write_image(folder / "off.png", to16(ss.ambient))
        rows.append(f"light {i} {l[0]:.6f} {l[1]:.6f} {l[2]:.6f}")
        truth[f"light_{i}"] = ss
    lp = root / "caps.lp"
    lp.write_text(f"{len(rows)}\n" + "\n".join(rows) + "\n")
    return lp, truth


def test_lp_of_folders(lp_capture: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    lp, truth = lp_capture
    out = tmp_path / "out"
    assert main(["separate", str(lp), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lights"] == 3 and summary["warnings"] == []
    assert summary["mask_fraction"] < 0.05
    dlp, glp = read_lp(out / "direct.lp"), read_lp(out / "global.lp")
    src = read_lp(lp)
    np.testing.assert_allclose(dlp.directions, src.directions, atol=1e-6)
    assert [p.name for p in glp.paths] == ["light_0.exr", "light_1.exr", "light_2.exr"]
    for name, ss in truth.items():
        d = read_image(out / "direct" / f"{name}.exr")
        g = read_image(out / "global" / f"{name}.exr")
        mask = read_image(out / "mask" / f"{name}.png")
        assert d.dtype == np.float32 and d.shape == (48, 48, 3) and mask.dtype == np.uint8
        assert rel(d, ss.direct) < 0.04
        assert rel(g, ss.global_) < 0.10
        per = next(p for p in summary["per_light"] if p["name"] == name)
        assert per["method"] == "maxmin" and abs(per["black_level"] - 0.02) < 0.003


def test_maxmin_only_on_lp_and_lstsq_refused(lp_capture: tuple[Path, dict[str, Any]], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    lp, _ = lp_capture
    assert main(["separate", str(lp), "--out", str(tmp_path / "o"), "--method", "lstsq"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cbm: error:") and "maxmin" in err[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img = tmp_path / "a.png"
    write_image(img, np.zeros((8, 8, 3), np.uint16))
    (tmp_path / "files.lp").write_text("1\na.png 0 0 1\n")
    assert main(["separate", str(tmp_path / "files.lp"), "--out", str(tmp_path / "o")]) == 2
    assert "expected a folder" in capsys.readouterr().err
    one = tmp_path / "one"
    one.mkdir()
    write_image(one / "p0.png", np.zeros((8, 8, 3), np.uint16))
    (tmp_path / "one.lp").write_text("1\none 0 0 1\n")
    assert main(["separate", str(tmp_path / "one.lp"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at least 2" in err[0]
    assert main(["separate", str(tmp_path / "nothing.lp"), "--out", str(tmp_path / "o")]) == 2
    assert main(["separate", str(tmp_path / "one.lp"), "--out", str(tmp_path / "o"), "--black-level", "2"]) == 2


def test_srgb_folders_are_linearized_and_reported(tmp_path: Path) -> None:
    from cbm.io.images import linear_to_srgb
    from cbm.synth.capture import simulate_stack
    from cbm.synth.scene import light_dir, make_scene

    ss = simulate_stack(make_scene("matte", (32, 32), seed=0), light_dir(0, 60),
                        PatternConfig(square=8, step=4).patterns(), seed=0)
    f = tmp_path / "L"
    f.mkdir()
    for k, fr in enumerate(ss.frames):
        write_image(f / f"{k}.png", np.round(linear_to_srgb(fr) * 255).astype(np.uint8))
    (tmp_path / "s.lp").write_text("L 0 0 1\n")
    assert main(["separate", str(tmp_path / "s.lp"), "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "srgb_linearized" in [w["code"] for w in s["warnings"]]
    d = read_image(tmp_path / "o" / "direct" / "L.exr")
    assert rel(d, ss.direct) < 0.08  # 8 bits cost accuracy, but the frames were decoded to linear


def test_simulated_session_uses_lstsq(tmp_path: Path) -> None:
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml
    from tests.conftest import run_cli

    pos = tmp_path / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(6), settle_s=0.0))
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(tmp_path / "S"), "--size", "40",
                "--no-progress", "--scene", "matte")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "sep"
    assert main(["separate", str(tmp_path / "S"), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["lights"] == 6 and {p["method"] for p in s["per_light"]} == {"lstsq"}
    assert main(["separate", str(tmp_path / "S"), "--out", str(tmp_path / "mm"), "--method", "maxmin"]) == 0
    s2 = json.loads((tmp_path / "mm" / "summary.json").read_text())
    assert {p["method"] for p in s2["per_light"]} == {"maxmin"}
    lp = read_lp(out / "direct.lp")
    assert len(lp) == 6 and all(p.is_file() for p in lp.paths)
