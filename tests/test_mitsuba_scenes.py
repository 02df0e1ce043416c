"""The Mitsuba scene source: meshes (always), and with the optional extra installed, renders checked against
physics and against the simulator's projector-camera mapping. Without Mitsuba the render tests skip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.synth.mitsuba3 import meshes
from cbm.synth.mitsuba3.scenes import SCENES, Part, SceneDef, build


def _face_normals(m: meshes.MeshData) -> np.ndarray:
    v = m.vertices.astype(np.float64)
    f = m.faces.astype(np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_height_field_faces_point_up_and_rows_run_down():
    h = np.zeros((5, 7), np.float32)
    h[0, :] = 1.0  # row 0 is the top of the image: +y
    m = meshes.height_field(h, 10.0)
    assert (_face_normals(m)[:, 2] > 0).all()
    top = m.vertices[m.vertices[:, 2] == 1.0]
    assert np.allclose(top[:, 1], 10.0)


def test_closed_shapes_face_outward_and_pores_inward():
    v, f = meshes.sphere(8, 12)
    n = _face_normals(meshes.MeshData(v.astype(np.float32), f.astype(np.uint32)))
    assert (np.einsum("ij,ij->i", n, v[f].mean(axis=1)) > 0).all()
    # every edge shared by exactly two faces: closed
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    c = meshes.cavity((0.0, 0.0), 3.0, 5.0)
    centre = np.array([0.0, 0.0, -4.0])
    cn = _face_normals(c)
    assert (np.einsum("ij,ij->i", cn, c.vertices[c.faces].mean(axis=1) - centre) < 0).all()
    rim = c.vertices[np.isclose(c.vertices[:, 2], 0.0, atol=1e-5)]
    assert np.allclose(np.hypot(rim[:, 0], rim[:, 1]), 3.0, atol=1e-4)  # meets the plate's opening
    assert c.vertices[:, 2].min() == pytest.approx(-9.0, abs=1e-4)  # 4 below the plate, radius 5: undercut


def test_tube_faces_point_away_from_its_axis():
    s = np.linspace(-5, 5, 21)
    path = np.stack([s, np.zeros_like(s), np.sin(s)], 1)
    m = meshes.tube(path, (1.0, 0.5), sides=10)
    ring = np.repeat(path, 10, axis=0)
    out = m.vertices[m.faces].mean(axis=1) - ring[m.faces[:, 0]]
    assert (np.einsum("ij,ij->i", _face_normals(m), out) > 0).mean() > 0.99


def test_plate_holes_are_cut_and_compact_drops_unused_vertices():
    holes = np.array([[0.0, 0.0, 3.0]])
    plate = meshes.compact(meshes.plate_with_holes(8.0, 0.5, holes))
    cen = plate.vertices[plate.faces].mean(axis=1)
    assert (np.hypot(cen[:, 0], cen[:, 1]) > 3.0).all()
    assert len(np.unique(plate.faces)) == len(plate.vertices)
    assert np.hypot(plate.vertices[:, 0], plate.vertices[:, 1]).min() == pytest.approx(3.0, abs=1e-4)


def test_scenes_are_deterministic_and_extend_past_the_image():
    for name in SCENES:
        a, b = build(name, 16, seed=3), build(name, 16, seed=3)
        assert [p.name for p in a.parts] == [p.name for p in b.parts]
        for pa, pb in zip(a.parts, b.parts, strict=True):
            assert np.array_equal(pa.mesh.vertices, pb.mesh.vertices)
            assert np.array_equal(pa.mesh.faces, pb.mesh.faces)
            assert pa.mesh.faces.max() < len(pa.mesh.vertices)
        allv = np.concatenate([p.mesh.vertices for p in a.parts])
        assert allv[:, 0].min() < -8 - 10 and allv[:, 0].max() > 8 + 10, name
    other = build("gravel", 16, 4).parts[0].mesh.vertices
    assert not np.array_equal(build("gravel", 16, 3).parts[0].mesh.vertices, other)
    with pytest.raises(ValueError, match="unknown Mitsuba scene"):
        build("marble", 16)


def test_rig_knows_the_mitsuba_scene_names():
    from cbm.synth import mitsuba3
    from rig.commands import capture

    assert capture.MITSUBA_SCENES == mitsuba3.SCENES


def test_rig_capture_without_mitsuba_says_how_to_install(monkeypatch, tmp_path, capsys):
    from cbm.synth import mitsuba3
    from rig.cli import main

    monkeypatch.setattr(mitsuba3, "available", lambda: False)
    rc = main(["capture", "--scene", "mitsuba:cloth", "--positions", "hemisphere30.yaml", "--size", "16",
               "--out", str(tmp_path / "s"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "cbm-rig[mitsuba]" in err[0]
    assert not (tmp_path / "s").exists()
    with pytest.raises(SystemExit) as exc:
        main(["capture", "--scene", "mitsuba:marble", "--positions", "hemisphere30.yaml", "--out", str(tmp_path / "t")])
    assert exc.value.code == 2 and "mitsuba:NAME" in capsys.readouterr().err


# ---- renders (need the extra) ---------------------------------------------------------------------------
@pytest.fixture
def mi_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    pytest.importorskip("mitsuba")
    from cbm.synth.mitsuba3 import available

    if not available():
        pytest.skip("Mitsuba has no scalar_rgb variant")
    monkeypatch.setenv("CBM_MITSUBA_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _plane(albedo: float, size: int = 16) -> SceneDef:
    from cbm.synth.mitsuba3.scenes import _diffuse, _rgb

    m = meshes.height_field(np.zeros((2, 2), np.float32), size / 2 + 16)
    return SceneDef("plane", size, 0, (Part("plane", m, _diffuse(_rgb((albedo, albedo, albedo)))),), 0.6, "plane")


def _groove(albedo: float, size: int = 16) -> SceneDef:
    """A V-groove along y: two planes meeting at 90 degrees (interreflection between the walls)."""
    from cbm.synth.mitsuba3.scenes import _diffuse, _rgb

    e = size / 2 + 16
    x = np.linspace(-e, e, 65)
    h = -(e - np.abs(x))[None, :].repeat(3, 0).astype(np.float32)
    m = meshes.height_field(h, e)
    return SceneDef("groove", size, 0, (Part("groove", m, _diffuse(_rgb((albedo, albedo, albedo)))),), 0.6,
                    "groove")


def test_flat_lambertian_direct_is_albedo_cosine_and_has_no_global(mi_cache):
    from cbm.synth.mitsuba3 import MitsubaScene
    from cbm.synth.scene import light_dir

    s = MitsubaScene(_plane(0.5), spp=16)
    for el in (30.0, 60.0, 90.0):
        l = light_dir(40.0, el)
        d = s.direct(l)
        expect = 0.6 * 0.5 * np.sin(np.radians(el))
        assert d.mean() == pytest.approx(expect, rel=0.01)
        assert np.abs(d - expect).max() < 0.02 * expect + 1e-4
        assert np.abs(s.global_(l)).max() < 1e-4
        assert s.visibility(l).min() == 1.0
    assert np.allclose(s.height, 0.0, atol=1e-4)
    assert np.allclose(s.normals[..., 2], 1.0, atol=1e-4)


def test_global_is_the_later_bounces_and_grows_with_albedo(mi_cache):
    from cbm.synth.mitsuba3 import MitsubaScene

    l = np.array([0.0, 0.0, 1.0])
    lo, hi = MitsubaScene(_groove(0.4), spp=16), MitsubaScene(_groove(0.8), spp=16)
    for s in (lo, hi):
        # the first bounce of the full render draws the direct render's samples: nothing negative is left
        assert (s.full(l) - s.direct(l)).min() > -1e-5
    # both walls face the light at 45 deg: direct = E0 rho cos45 away from the crease (whose smoothed
    # normals turn up over one triangle); the walls light each other
    walls = np.r_[0:5, 11:16]
    assert hi.direct(l)[:, walls].mean() == pytest.approx(0.6 * 0.8 * np.cos(np.pi / 4), rel=0.01)
    g_lo, g_hi = lo.global_(l).mean(), hi.global_(l).mean()
    assert g_lo > 0.05 * lo.direct(l).mean()
    # one more bounce of albedo rho each time: global/direct scales at least linearly with rho
    assert (g_hi / hi.direct(l).mean()) > 1.9 * (g_lo / lo.direct(l).mean())


def test_projector_shows_the_checkerboard_where_the_simulator_maps_it(mi_cache):
    from cbm.patterns import PatternConfig
    from cbm.synth.capture import SimOptics
    from cbm.synth.mitsuba3 import MitsubaScene
    from cbm.synth.scene import light_dir

    s = MitsubaScene(_plane(0.5), spp=16, frame_spp=16)
    opt = SimOptics(black_level=0.0, defocus_px=0.0, supersample=4)
    pat = PatternConfig(square=4).patterns()[3]
    for az, el in ((30.0, 40.0), (200.0, 25.0)):
        l = light_dir(az, el)
        img, lit = s.pattern_radiance(l, pat, opt)
        frac = img[..., 0] / s.direct(l)[..., 0]
        assert np.abs(frac - lit).mean() < 0.06
        assert np.abs(frac - lit[:, ::-1]).mean() > 0.2  # a mirrored mapping would fail


def test_renders_are_cached_by_content(mi_cache):
    from cbm.synth.mitsuba3 import MitsubaScene

    l = np.array([0.3, 0.2, 0.9])
    a = MitsubaScene(_plane(0.5), spp=4)
    first = a.direct(l)
    n = a.renderer.renders
    b = MitsubaScene(_plane(0.5), spp=4)
    assert np.array_equal(b.direct(l), first) and b.renderer.renders == 0
    MitsubaScene(_plane(0.5), spp=16).direct(l)
    MitsubaScene(_plane(0.6), spp=4).direct(l)
    assert len(list(mi_cache.rglob("*.npy"))) == n + 2
    with pytest.raises(ValueError, match="spp"):
        a.with_params(spp=32)


def test_make_scene_hands_out_mitsuba_scenes(mi_cache):
    from cbm.synth.scene import make_scene

    s = make_scene("mitsuba:cloth", 16, seed=0, spp=4)
    assert s.name == "mitsuba:cloth" and s.shape == (16, 16)
    l = np.array([0.2, -0.4, 0.8])
    d, g = s.direct(l), s.global_(l)
    assert d.shape == g.shape == (16, 16, 3) and d.mean() > 0.01 and (g >= 0).all()
    v = s.visibility(l)
    assert 0.05 < (v < 0.5).mean() < 0.9  # threads shadow the backing and each other
    with pytest.raises(ValueError, match="square"):
        make_scene("mitsuba:cloth", (16, 24))
    from cbm.synth.mitsuba3 import components

    dd, gg = components("mitsuba:cloth", np.array([l, [0.0, 0.0, 1.0]]), 16, 0, spp=4)
    assert dd.shape == gg.shape == (2, 16, 16, 3)
    assert np.array_equal(dd[0], d) and np.array_equal(gg[0], g)  # the same renders, from the cache


@pytest.mark.slow
def test_rig_capture_renders_its_frames_with_mitsuba(mi_cache, tmp_path):
    from cbm.io.images import read_image, to_float
    from cbm.synth.scene import light_dir, make_scene
    from rig.cli import main

    pos = tmp_path / "two.yaml"
    lights = [(f"p{i}", 60.0 * i, 30.0 + 8 * i) for i in range(6)]
    pos.write_text("settle_s: 0.0\npositions:\n" + "".join(f"- {{name: {n}, azimuth: {a}, elevation: {e}}}\n"
                                                          for n, a, e in lights))
    out = tmp_path / "session"
    rc = main(["capture", "--scene", "mitsuba:gravel", "--positions", str(pos), "--size", "16", "--out", str(out),
               "--no-progress", "--fit", "--no-report"])
    assert rc == 0 and (out / "model.cbm").exists()
    scene = make_scene("mitsuba:gravel", 16, 0)
    for name, az, el in lights[::5]:
        white = to_float(read_image(next((out / "frames" / name).glob("white.*"))))
        full = scene.full(light_dir(az, el))
        assert np.abs(white - full).mean() < 0.01  # the camera's noise and 12-bit steps, nothing else
        checker = to_float(read_image(next((out / "frames" / name).glob("checker_00.*"))))
        assert 0.3 < checker.mean() / white.mean() < 0.7  # half the checker lit, plus the black level


def test_the_scene_list_is_the_one_in_cbm_scenes() -> None:
    """rig capture --scene validates against cbm.scenes; the Mitsuba builders must offer exactly those names."""
    from cbm.scenes import MITSUBA_SCENES
    from cbm.synth.mitsuba3.scenes import SCENES

    assert SCENES == MITSUBA_SCENES
