"""`rig calib` end to end on simulated sessions: a sphere in view, an arm that misses its commands."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from calib.sphere import angle_deg
from cbm.io.images import write_image
from cbm.io.lp import read_lp
from cbm.io.session import read_session
from cbm.lights import ResolvedPosition, hemisphere
from cbm.patterns import PatternConfig
from cbm.plan import Plan
from cbm.synth.capture import SimOptics
from cbm.synth.scene import make_scene
from cbm.synth.sphere import ArmOffsets, MirrorSphere, Props, sphere_frames
from rig.cli import main
from rig.positions import load_positions, positions_yaml
from rig.sequencer import Sequencer
from rig.sim.calib_rig import calib_rig

SIZE = (64, 64)
OFFSETS = ArmOffsets(az0_deg=2.0, el0_deg=-1.0, tilt_x_deg=0.8, tilt_y_deg=-0.5)
SPHERE = MirrorSphere((24.0, 26.0), 17.0)
CMD = hemisphere(8, 20, 75)


def _capture(root: Path, props: Props, offsets: ArmOffsets = OFFSETS) -> Path:
    scene = make_scene("matte", SIZE, seed=7)
    rig = calib_rig(scene, props, offsets=offsets, optics=SimOptics(black_level=0.03, ambient=0.02), seed=3,
                    sleep=lambda s: None)
    pos = tuple(ResolvedPosition(index=i, name=f"p{i:02d}", azimuth=a, elevation=e, settle_s=0.0)
                for i, (a, e) in enumerate(CMD))
    plan = Plan(pos, PatternConfig(square=16), ambient=True)
    from cbm.io.session import SessionWriter

    w = SessionWriter.create(root, plan, {})
    Sequencer(rig, w, sleep=lambda s: None, progress=False).run()
    return root


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _capture(tmp_path_factory.mktemp("s") / "sphere", Props(spheres=(SPHERE,)))


def _true_dirs() -> np.ndarray:
    return np.array([OFFSETS.light_dir(a, e) for a, e in CMD])


def test_lights_from_a_session_recorded_in_the_manifest(session: Path, tmp_path: Path):
    nominal = read_session(session).light_dirs
    out = tmp_path / "lights.lp"
    assert main(["calib", "lights", str(session), "--out", str(out)]) == 0
    lp = read_lp(out)
    assert len(lp) == len(CMD) and all(p.is_file() for p in lp.paths)
    assert angle_deg(lp.directions, _true_dirs()).max() < 0.5
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["accepted"] == len(CMD) and rep["rejected"] == []
    assert all(x["residual_deg"] > 0.5 for x in rep["lights"])  # the arm's offsets vs the nominal directions
    s = read_session(session)  # what `cbm fit` reads
    assert angle_deg(s.light_dirs, _true_dirs()).max() < 0.5
    assert angle_deg(nominal, _true_dirs()).min() > 0.5
    assert s.manifest["calibration"]["light_dirs_source"] == ["sphere"] * len(CMD)


def test_arm_fit_apply_and_positions(session: Path, tmp_path: Path):
    arm = tmp_path / "arm.json"
    assert main(["calib", "arm", str(session), "--out", str(arm)]) == 0
    doc = json.loads(arm.read_text())
    m = doc["model"]
    assert abs(m["az0_deg"] - 2.0) < 0.3 and abs(m["el0_deg"] + 1.0) < 0.3
    assert abs(m["tilt_x_deg"] - 0.8) < 0.3 and abs(m["tilt_y_deg"] + 0.5) < 0.3
    assert doc["rms_deg"] < 0.3
    assert read_session(session).manifest["calibration"]["arm"]["model"] == m
    # a later capture without a sphere gets the model's directions
    other = _capture(tmp_path / "plain", Props())
    assert main(["calib", "apply", str(other), "--arm", str(arm)]) == 0
    assert angle_deg(read_session(other).light_dirs, _true_dirs()).max() < 0.3
    # positions in light-direction terms -> arm commands that hit them
    want = tmp_path / "want.yaml"
    want.write_text(positions_yaml(hemisphere(8, 25, 70)))
    cmds = tmp_path / "cmds.yaml"
    assert main(["calib", "positions", str(want), "--arm", str(arm), "--out", str(cmds)]) == 0
    got = load_positions(cmds)
    hit = np.array([OFFSETS.light_dir(p.azimuth, p.elevation) for p in got])
    assert angle_deg(hit, np.array([p.light_dir for p in load_positions(want)])).max() < 0.3
    assert [p.name for p in got] == [p.name for p in load_positions(want)]


def test_radiometry_of_a_session(session: Path):
    assert main(["calib", "radiometry", str(session)]) == 0
    rad = read_session(session).manifest["calibration"]["radiometry"]
    assert abs(rad["black_level"] - 0.03) < 0.005
    assert rad["ambient"]["mean"] > 0.005


def test_folder_with_bad_frames_gives_reasons(tmp_path: Path):
    scene = make_scene("matte", SIZE, seed=7)
    dirs = np.array([OFFSETS.light_dir(a, e) for a, e in CMD[:5]])
    fr = sphere_frames(scene, dirs, Props(spheres=(SPHERE,)))
    missing = sphere_frames(scene, dirs[:1], Props(spheres=(MirrorSphere((24.0, 26.0), 17.0, light_radiance=0),)))
    folder = tmp_path / "imgs"
    for i, f in enumerate([*fr, missing[0]]):
        write_image(folder / f"img{i}.png", np.round(f * 65535).astype(np.uint16))
    (folder / "img9.png").write_bytes(b"not a png")
    out = tmp_path / "l.lp"
    assert main(["calib", "lights", str(folder), "--out", str(out)]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    reasons = {x["name"]: x["reason"] for x in rep["rejected"]}
    assert reasons == {"img5.png": "no_highlight", "img9.png": "unreadable"}
    assert len(read_lp(out)) == 5
    # an .lp listing them: same frames, its directions ignored (only reported as nominal)
    lp_in = tmp_path / "in.lp"
    lp_in.write_text("2\n" + "".join(f"imgs/img{i}.png 0 0 1\n" for i in range(2)))
    assert main(["calib", "lights", str(lp_in), "--out", str(tmp_path / "l2.lp")]) == 0
    assert angle_deg(read_lp(tmp_path / "l2.lp").directions, dirs[:2]).max() < 0.5


def test_no_sphere_is_a_one_line_error_with_a_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    scene = make_scene("matte", SIZE, seed=7)
    folder = tmp_path / "imgs"
    for i, f in enumerate(sphere_frames(scene, _true_dirs()[:3], Props())):
        write_image(folder / f"i{i}.png", np.round(f * 65535).astype(np.uint16))
    out = tmp_path / "l.lp"
    assert main(["calib", "lights", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig: error: ") and "no sphere" in err and len(err.strip().splitlines()) == 1
    rep = json.loads(out.with_suffix(".json").read_text())
    assert [x["reason"] for x in rep["rejected"]] == ["no_sphere"] * 3 and not out.exists()


def test_bad_options_are_one_line_errors(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["calib", "lights", str(session), "--out", str(tmp_path / "x.lp"), "--sphere", "1,2"]) == 2
    assert "--sphere: expected 3" in capsys.readouterr().err
    assert main(["calib", "lights", str(tmp_path / "nope"), "--out", str(tmp_path / "x.lp")]) == 2
    assert math.isfinite(1.0)


def test_two_spheres_and_a_near_light_give_positions(tmp_path: Path):
    scene = make_scene("matte", (96, 96), seed=1)
    spheres = (MirrorSphere((26.0, 28.0), 20.0), MirrorSphere((72.0, 70.0), 20.0))
    pos = np.array([[60.0, 80.0, 200.0], [-90.0, 40.0, 180.0], [10.0, -120.0, 150.0]])
    fr = sphere_frames(scene, pos / np.linalg.norm(pos, axis=1, keepdims=True), Props(spheres=spheres),
                       light_positions=list(pos))
    folder = tmp_path / "near"
    for i, f in enumerate(fr):
        write_image(folder / f"n{i}.png", np.round(f * 65535).astype(np.uint16))
    out = tmp_path / "near.lp"
    assert main(["calib", "lights", str(folder), "--out", str(out), "--spheres", "2"]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    got = np.array([x["position"] for x in rep["near_lights"]["lights"]])
    assert np.all(np.linalg.norm(got - pos, axis=1) / np.linalg.norm(pos, axis=1) < 0.05)


def test_flat_and_linearity_commands(session: Path, tmp_path: Path):
    from cbm.io.images import read_image
    from cbm.patterns import OFF, WHITE
    from cbm.synth.capture import radiance
    from cbm.synth.scene import light_dir
    from cbm.synth.sphere import white_card

    l = light_dir(0, 60)
    props = Props(vignetting=0.3, psf_px=0.0)
    wdir, ddir = tmp_path / "white", tmp_path / "dark"
    for i in range(3):
        w = sphere_frames(white_card(SIZE), [l], props, seed=i)[0]
        d = sphere_frames(white_card(SIZE), [l], props, seed=i, pattern=OFF)[0]
        write_image(wdir / f"w{i}.png", np.round(w * 65535).astype(np.uint16))
        write_image(ddir / f"d{i}.png", np.round(d * 65535).astype(np.uint16))
    out = tmp_path / "cal"
    assert main(["calib", "flat", str(wdir), "--dark", str(ddir), "--out", str(out), "--session", str(session)]) == 0
    flat = read_image(out / "flat.exr")
    assert abs(float(flat[0, 0].mean()) - (1 - 0.3 * 0.97)) < 0.03 and abs(float(flat[32, 32].mean()) - 1) < 0.02
    rad = read_session(session).manifest["calibration"]["radiometry"]
    assert Path(rad["flat"]).is_file() and Path(rad["dark"]).is_file()
    # an exposure series: linear camera passes, a gamma camera is flagged and gets a response curve
    sig, _ = radiance(make_scene("matte", SIZE, seed=7), l, WHITE, SimOptics())
    t = [0.25, 0.5, 1.0, 1.5]
    for name, enc in (("lin", 1.0), ("gam", 1 / 2.2)):
        d = tmp_path / name
        for i, k in enumerate(t):
            write_image(d / f"e{i}.png", np.round(np.clip(sig * k, 0, 1) ** enc * 65535).astype(np.uint16))
        assert main(["calib", "linearity", str(d), "--exposures", ",".join(map(str, t)),
                     "--out", str(tmp_path / f"{name}.json")]) == 0
    lin, gam = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("lin", "gam"))
    assert lin["linear"] and "response" not in lin
    assert not gam["linear"] and abs(gam["exponent"] - 1 / 2.2) < 0.03 and len(gam["response"]["values"]) > 8


def test_cbm_fit_uses_the_calibrated_directions_without_flags(session: Path, tmp_path: Path):
    from cbm.cli import main as cbm_main
    from cbm.io.modelfile import load_model

    assert main(["calib", "lights", str(session), "--out", str(tmp_path / "l.lp")]) == 0
    assert cbm_main(["fit", str(session), "--model", "ptm", "--out", str(tmp_path / "m")]) == 0
    model = load_model(tmp_path / "m")
    cal = np.asarray(read_session(session).manifest["calibration"]["light_dirs"])
    assert np.allclose(model.light_dirs, cal, atol=1e-6)
    assert angle_deg(model.light_dirs, _true_dirs()).max() < 0.5
