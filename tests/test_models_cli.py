"""`cbm fit`, `cbm render`, `cbm eval` end to end on a small .lp of 8-bit sRGB images."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_models_ptm import hemisphere

from cbm.cli import main
from cbm.io.images import linear_to_srgb, read_image, write_image
from cbm.io.lp import write_lp


@pytest.fixture()
def rti_set(tmp_path):
    l = hemisphere(24, seed=40)
    yy, xx = np.mgrid[0:16, 0:20]
    n = np.stack([0.3 * np.sin(xx / 3), 0.3 * np.cos(yy / 4), np.ones(xx.shape)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    lin = np.clip(np.einsum("hwk,nk->nhw", n, l), 0, None)[..., None] * np.array([0.8, 0.6, 0.4]) * 0.9
    names = [f"img{i:02d}.jpg" for i in range(24)]
    for i, name in enumerate(names):
        write_image(tmp_path / name, np.round(linear_to_srgb(lin[i]) * 255).astype(np.uint8))
    write_lp(tmp_path / "fit.lp", names[:20], l[:20])
    write_lp(tmp_path / "held.lp", names[20:], l[20:])
    return tmp_path


def test_fit_render_eval(rti_set, capsys):
    d = rti_set
    assert main(["fit", str(d / "fit.lp"), "--model", "hsh3", "--out", str(d / "m")]) == 0
    assert main(["render", str(d / "m"), "--light", "0.2", "0.1", "0.97", "--out", str(d / "one.png")]) == 0
    img = read_image(d / "one.png")
    assert img.dtype == np.uint8 and img.shape == (16, 20, 3)  # sRGB 8-bit in, sRGB 8-bit out
    assert main(["render", str(d / "m"), "--lp", str(d / "held.lp"), "--out", str(d / "out"),
                 "--format", "exr"]) == 0
    assert sorted(p.name for p in (d / "out").iterdir()) == [f"img{i}.exr" for i in range(20, 24)]
    capsys.readouterr()
    assert main(["eval", str(d / "m"), "--lp", str(d / "held.lp"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["kind"] == "hsh3" and res["lights"] == 4 and res["units"] == "srgb"
    assert res["rmse"] < 0.03  # JPEG noise plus the model's error


def test_user_errors_exit_2(rti_set, capsys):
    d = rti_set
    assert main(["fit", str(d / "fit.lp"), "--model", "nope", "--out", str(d / "m")]) == 2
    assert "unknown model kind" in capsys.readouterr().err
    assert main(["render", str(d / "missing"), "--light", "0", "0", "1", "--out", str(d / "x.png")]) == 2
    assert main(["fit", str(d / "nothing.lp"), "--model", "ptm", "--out", str(d / "m")]) == 2


def test_fit_a_session_folder(tmp_path):
    from rig.cli import main as rig_main

    s = tmp_path / "session"
    assert rig_main(["capture", "--positions", "hemisphere30.yaml", "--size", "16", "--out", str(s),
                     "--no-progress"]) == 0
    assert main(["fit", str(s), "--model", "ptm", "--out", str(tmp_path / "m")]) == 0
    assert main(["render", str(tmp_path / "m"), "--light", "0", "0", "1", "--light", "0.5", "0", "0.87",
                 "--intensity", "0.5", "--intensity", "0.5", "--out", str(tmp_path / "two.exr")]) == 0
    img = read_image(tmp_path / "two.exr")
    assert img.dtype == np.float32 and img.shape == (16, 16, 3) and np.isfinite(img).all()
    h = json.loads((tmp_path / "m" / "model.json").read_text())
    assert h["info"]["separated"] is True and len(h["light_dirs"]) == 30


def test_fit_the_output_of_cbm_separate(tmp_path):
    from rig.cli import main as rig_main

    s = tmp_path / "session"
    assert rig_main(["capture", "--positions", "hemisphere30.yaml", "--size", "16", "--out", str(s),
                     "--no-progress"]) == 0
    assert main(["separate", str(s), "--out", str(tmp_path / "sep")]) == 0
    assert main(["fit", str(tmp_path / "sep"), "--model", "ptm", "--out", str(tmp_path / "a")]) == 0
    assert main(["fit", str(s), "--model", "ptm", "--out", str(tmp_path / "b")]) == 0
    from cbm.io.modelfile import load_model

    a, b = load_model(tmp_path / "a"), load_model(tmp_path / "b")
    lights = np.array([[0.0, 0.0, 1.0], [0.4, -0.3, 0.87]])
    # the same capture separated on disk or in memory (the separate command may choose another method)
    assert a.names == b.names and np.allclose(a.light_dirs, b.light_dirs)
    np.testing.assert_allclose(a.render(lights), b.render(lights), atol=0.02)


def test_render_and_eval_open_a_ptm_file_directly(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """`cbm render X.ptm` works on files from other tools (and ours): load_any behind render and eval."""
    import numpy as np

    from cbm.cli import main
    from cbm.data import FitInput
    from cbm.fit import fit_model
    from cbm.io.images import read_image
    from cbm.io.lp import write_lp
    from cbm.io.modelfile import save_model
    from cbm.lights import hemisphere
    from cbm.synth.scene import light_dir, make_scene

    sc = make_scene("matte", (16, 24), 1)
    l = np.array([light_dir(a, e) for a, e in hemisphere(20)])
    model = fit_model(FitInput(light_dirs=l, direct=np.stack([sc.full(x) for x in l])), "ptm")
    save_model(model, tmp_path / "m.cbm")
    assert main(["export", str(tmp_path / "m.cbm"), "--format", "ptm", "--out", str(tmp_path / "m.ptm")]) == 0
    assert main(["render", str(tmp_path / "m.ptm"), "--light", "0", "0", "1", "--out", str(tmp_path / "r.png")]) == 0
    img = read_image(tmp_path / "r.png")
    assert img.shape == (16, 24, 3) and img.max() > 0
    write_lp(tmp_path / "h.lp", ["r.png"], np.array([[0.0, 0.0, 1.0]]))  # its own render as the truth
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "m.ptm"), "--lp", str(tmp_path / "h.lp"), "--json"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res["lights"] == 1 and res["rmse"] < 1.5 / 255  # its own render, through 8-bit files
