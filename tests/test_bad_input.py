"""Bad input met at the door (issue 13): model folders confined and checked before anything is allocated,
bounded YAML/JSON/.lp reads, position names that are safe folder names, capture options checked before the
arm moves, and warnings a user sees for doubtful light sets. Every case runs the real CLI entry point
in-process and asserts the exit code and the one line it prints."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from cbm.cli import main as cbm_main
from cbm.data import make_fit_input
from cbm.fit import fit_model
from cbm.io.images import write_image
from cbm.io.lp import write_lp
from cbm.io.modelfile import save_model
from cbm.lights import hemisphere
from rig.cli import main as rig_main
from rig.positions import positions_yaml


def _lights(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    l = rng.normal(size=(n, 3))
    l[:, 2] = np.abs(l[:, 2]) + 0.4
    return l / np.linalg.norm(l, axis=1, keepdims=True)


@pytest.fixture()
def model_dir(tmp_path: Path) -> Path:
    l = _lights(12)
    d = np.random.default_rng(1).random((12, 3, 4, 3)).astype(np.float32)
    return save_model(fit_model(make_fit_input(l, d), "ptm"), tmp_path / "m")


def _one_error(capsys: pytest.CaptureFixture[str], prog: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err[0] and "internal error" not in err[0]
    return err[0]


def _render(model: Path, out: Path) -> int:
    return cbm_main(["render", str(model), "--light", "0.1", "0.2", "0.97", "--out", str(out)])


def _edit_header(model: Path, **changes: object) -> dict:
    h = json.loads((model / "model.json").read_text())
    for k, v in changes.items():
        h[k] = v
    (model / "model.json").write_text(json.dumps(h))
    return h


# --- model folders --------------------------------------------------------------------------------------
def test_the_model_fixture_renders(model_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _render(model_dir, tmp_path / "ok.png") == 0 and (tmp_path / "ok.png").is_file()


@pytest.mark.parametrize("where", ["absolute", "dotdot", "symlink", "backslash"])
def test_model_arrays_outside_the_folder_are_refused(model_dir: Path, tmp_path: Path, where: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    os.replace(model_dir / "coef.npy", outside / "coef.npy")
    h = json.loads((model_dir / "model.json").read_text())
    if where == "absolute":
        h["arrays"]["coef"]["file"] = str(outside / "coef.npy")
    elif where == "dotdot":
        h["arrays"]["coef"]["file"] = "../elsewhere/coef.npy"
    elif where == "backslash":
        h["arrays"]["coef"]["file"] = "..\\elsewhere\\coef.npy"
    else:
        (model_dir / "coef.npy").symlink_to(outside / "coef.npy")
    (model_dir / "model.json").write_text(json.dumps(h))
    assert _render(model_dir, tmp_path / "x.png") == 2
    line = _one_error(capsys, "cbm")
    assert "arrays.coef.file" in line and ("outside the model folder" in line or "inside the model folder" in line)
    assert not (tmp_path / "x.png").exists()


def test_a_symlink_inside_the_model_folder_is_followed(model_dir: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    (model_dir / "sub").mkdir()
    os.replace(model_dir / "coef.npy", model_dir / "sub" / "coef.npy")
    (model_dir / "coef.npy").symlink_to(model_dir / "sub" / "coef.npy")
    assert _render(model_dir, tmp_path / "x.png") == 0


def test_a_header_claiming_a_huge_image_fails_before_allocating(model_dir: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    _edit_header(model_dir, shape=[100000, 100000, 3])  # 112 GiB of float32 renders, were it believed
    t0 = time.perf_counter()
    assert _render(model_dir, tmp_path / "x.png") == 2
    assert time.perf_counter() - t0 < 5
    line = _one_error(capsys, "cbm")
    assert "100000x100000" in line and "no array has that size" in line


def test_an_npy_header_claiming_more_than_its_file_holds_is_refused(model_dir: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    big = [100000, 100000, 6, 3]
    h = json.loads((model_dir / "model.json").read_text())
    h["shape"] = [100000, 100000, 3]
    h["arrays"]["coef"]["shape"] = big
    h["arrays"]["level"]["shape"] = big[:2]
    (model_dir / "model.json").write_text(json.dumps(h))
    raw = (model_dir / "coef.npy").read_bytes()
    hdr_end = raw.index(b"\n") + 1
    header = raw[:hdr_end].replace(b"(3, 4, 6, 3)", b"(100000, 100000, 6, 3)")
    (model_dir / "coef.npy").write_bytes(header + raw[hdr_end:])  # numpy would allocate 670 GB for this
    lv = model_dir / "level.npy"
    raw = lv.read_bytes()
    lv.write_bytes(raw.replace(b"(3, 4)", b"(100000, 100000)", 1))
    assert _render(model_dir, tmp_path / "x.png") == 2
    line = _one_error(capsys, "cbm")
    assert "bytes of data" in line or "not a readable .npy" in line


@pytest.mark.parametrize(("field", "value", "expect"), [
    ("shape", [3, 4], "shape: expected [H, W, C]"),
    ("shape", "big", "shape: expected [H, W, C]"),
    ("arrays", {}, "arrays: expected an object"),
    ("light_dirs", [[0, 0]], "light_dirs"),
    ("encoding", "cmyk", "encoding"),
    ("meta", [], "meta: expected an object"),
])
def test_model_header_fields_are_checked(model_dir: Path, tmp_path: Path, field: str, value: object, expect: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    _edit_header(model_dir, **{field: value})
    assert _render(model_dir, tmp_path / "x.png") == 2
    assert expect in _one_error(capsys, "cbm")


@pytest.mark.parametrize(("entry", "expect"), [
    ({"file": "coef.npy", "dtype": "|O", "shape": [3, 4, 6, 3]}, "dtype: expected a numeric dtype"),
    ({"file": "coef.npy", "dtype": "<f4", "shape": [3, -4, 6, 3]}, "shape: expected a list of sizes"),
    ({"file": 7, "dtype": "<f4", "shape": [3, 4, 6, 3]}, "file: expected a relative file name"),
    ({"file": "coef.npy"}, "expected {file, dtype, shape}"),
    ({"file": "coef.npy", "dtype": "<f8", "shape": [3, 4, 6, 3]}, "but header says"),
])
def test_array_entries_are_checked(model_dir: Path, tmp_path: Path, entry: dict, expect: str,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    h = json.loads((model_dir / "model.json").read_text())
    h["arrays"]["coef"] = entry
    (model_dir / "model.json").write_text(json.dumps(h))
    assert _render(model_dir, tmp_path / "x.png") == 2
    assert expect in _one_error(capsys, "cbm")


def test_a_truncated_array_file_is_refused(model_dir: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    p = model_dir / "coef.npy"
    p.write_bytes(p.read_bytes()[:-10])
    assert _render(model_dir, tmp_path / "x.png") == 2
    assert "truncated" in _one_error(capsys, "cbm")


def test_an_oversized_model_json_is_refused_without_reading_it(model_dir: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with open(model_dir / "model.json", "r+b") as f:
        f.truncate(100 * 1024 * 1024)  # sparse: no disk used
    assert _render(model_dir, tmp_path / "x.png") == 2
    assert "more than a JSON file may hold" in _one_error(capsys, "cbm")


# --- YAML and other text inputs ---------------------------------------------------------------------------
BOMB = "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True))
BOMB = 'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n' + BOMB


@pytest.mark.parametrize("kind", ["positions", "rig"])
def test_a_yaml_alias_bomb_fails_fast(tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bomb.yaml"
    p.write_text(BOMB + ("positions: *i\n" if kind == "positions" else "arm: *i\n"))
    t0 = time.perf_counter()
    argv = (["capture", "--positions", str(p), "--dry-run"] if kind == "positions" else
            ["capture", "--positions", "hemisphere30.yaml", "--rig", str(p), "--dry-run"])
    assert rig_main(argv) == 2
    assert time.perf_counter() - t0 < 30  # 9 ** 9 values, were they built
    line = _one_error(capsys, "rig")
    assert "bomb.yaml:" in line and "aliases expand to more than" in line


def test_a_recursive_alias_and_deep_nesting_are_config_errors(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "rec.yaml"
    p.write_text("positions: &a [*a]\n")
    assert rig_main(["positions", "check", str(p)]) == 2
    assert "rec.yaml:1: nested more than" in _one_error(capsys, "rig")
    p.write_text("positions:\n" + "[" * 20000 + "]" * 20000 + "\n")
    assert rig_main(["positions", "check", str(p)]) == 2
    assert "rec.yaml" in _one_error(capsys, "rig")


def test_yaml_aliases_within_the_limits_still_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "al.yaml"
    rows = "".join(f"- {{name: q{i}, azimuth: {az}, elevation: {el}, settle_s: *s}}\n"
                   for i, (az, el) in enumerate(hemisphere(8)))
    p.write_text(f"settle_s: &s 0.25\npositions:\n{rows}")
    assert rig_main(["positions", "check", str(p)]) == 0
    assert "settle 0.25 s" in capsys.readouterr().out


@pytest.mark.parametrize("target", ["/dev/zero", "fifo", "big", "folder"])
def test_positions_that_are_not_a_small_regular_file_fail_fast(tmp_path: Path, target: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    if target == "fifo":
        path = tmp_path / "pos.fifo"
        os.mkfifo(path)  # no writer: a blocking open would wait for one forever
    elif target == "big":
        path = tmp_path / "big.yaml"
        with open(path, "wb") as f:
            f.truncate(64 * 1024 * 1024)
    elif target == "folder":
        path = tmp_path / "dir.yaml"
        path.mkdir()
    else:
        path = Path(target)
    assert rig_main(["capture", "--positions", str(path), "--dry-run"]) == 2
    line = _one_error(capsys, "rig")
    assert str(path) in line


def test_an_lp_that_is_a_device_fails_fast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cbm_main(["fit", "/dev/zero", "--model", "ptm", "--out", str(tmp_path / "m")]) == 2
    assert "/dev/zero" in _one_error(capsys, "cbm")
    lp = tmp_path / "s.lp"
    lp.symlink_to("/dev/zero")
    assert cbm_main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m")]) == 2
    assert "s.lp: not a regular file" in _one_error(capsys, "cbm")


def test_ten_thousand_positions_check_duplicates_in_n_log_n(tmp_path: Path) -> None:
    from rig.errors import ConfigError
    from rig.positions import parse_positions

    pairs = hemisphere(10000)
    ok = parse_positions(positions_yaml(pairs))
    assert len(ok) == 10000
    dup = [*pairs, (pairs[4321][0] + 0.01, pairs[4321][1])]  # 0.01 deg away from position 4321: one light
    with pytest.raises(ConfigError, match=r"positions\[10000\]: duplicate position \(same direction as "
                                          r"positions\[4321\]\)"):
        parse_positions(positions_yaml(dup))
    near = [*pairs[:50], (pairs[7][0] + 0.2, pairs[7][1])]  # 0.2 deg is two lights
    assert len(parse_positions(positions_yaml(near))) == 51


@pytest.mark.parametrize(("name", "expect"), [
    ("p" * 300, "at most 64 characters"),
    (".hidden", "starting with a letter"),
    ("-rf", "starting with a letter"),
    ("CON", "device name"),
    ("a/b", "expected letters"),
    ("..", "expected letters"),
])
def test_position_names_must_be_safe_folder_names(tmp_path: Path, name: str, expect: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "pos.yaml"
    doc = positions_yaml(hemisphere(8)).replace("name: p03", f"name: {json.dumps(name)}")
    p.write_text(doc)
    assert rig_main(["capture", "--positions", str(p), "--out", str(tmp_path / "S"), "--size", "16"]) == 2
    line = _one_error(capsys, "rig")
    assert "positions[3].name" in line and expect in line
    assert not (tmp_path / "S").exists()


def test_position_names_differing_only_in_case_are_duplicates(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "pos.yaml"
    p.write_text(positions_yaml(hemisphere(8)).replace("name: p03", "name: P02"))
    assert rig_main(["positions", "check", str(p)]) == 2
    assert "positions[3].name: duplicate of positions[2]" in _one_error(capsys, "rig")


# --- capture options, checked before the arm moves --------------------------------------------------------
def test_step_zero_is_one_line_without_pydantic_url(positions8: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rig_main(["capture", "--positions", str(positions8), "--step", "0", "--dry-run"]) == 2
    line = _one_error(capsys, "rig")
    assert line == "rig: error: --step: expected greater than or equal to 1, got 0"


def test_fit_with_an_unknown_model_is_refused_before_the_capture(positions8: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "S"
    assert rig_main(["capture", "--positions", str(positions8), "--out", str(out), "--size", "16",
                     "--fit", "--model", "quantum", "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert "--model: unknown model kind 'quantum'" in captured.err
    assert "using" not in captured.out  # no rig was even built
    assert not out.exists()
    assert rig_main(["capture", "--resume", str(out), "--fit", "--model", "quantum"]) == 2


def test_out_onto_an_existing_file_is_refused(positions8: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "afile"
    f.write_text("keep me")
    assert rig_main(["capture", "--positions", str(positions8), "--out", str(f), "--size", "16",
                     "--no-progress"]) == 2
    assert "--out" in _one_error(capsys, "rig") and f.read_text() == "keep me"


def test_render_out_onto_a_folder_or_a_file_is_refused(model_dir: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "d.png").mkdir()
    assert _render(model_dir, tmp_path / "d.png") == 2
    assert "is a folder" in _one_error(capsys, "cbm")
    lp = tmp_path / "l.lp"
    write_lp(lp, ["a.png"], np.array([[0.0, 0.0, 1.0]]))
    (tmp_path / "f").write_text("x")
    assert cbm_main(["render", str(model_dir), "--lp", str(lp), "--out", str(tmp_path / "f")]) == 2
    _one_error(capsys, "cbm")


# --- warnings a user sees ------------------------------------------------------------------------------------
def _lp_set(folder: Path, dirs: np.ndarray, fmt: str = "png", dtype: type = np.uint8) -> Path:
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(3)
    names = []
    for i in range(len(dirs)):
        img = rng.random((6, 5, 3))
        name = f"i{i:02d}.{fmt}"
        if dtype == np.float32:
            write_image(folder / name, img.astype(np.float32))
        else:
            write_image(folder / name, (img * np.iinfo(dtype).max * 0.9).astype(dtype))
        names.append(name)
    write_lp(folder / "s.lp", names, dirs)
    return folder / "s.lp"


@pytest.mark.parametrize(("case", "expect"), [
    ("three", "rank-deficient light set: 3 distinct light directions"),
    ("identical", "rank-deficient light set: 1 distinct light direction (20 lights)"),
    ("ring", "PTM design of rank 5"),
    ("below", "below the horizon"),
])
def test_fit_warns_about_doubtful_light_sets(tmp_path: Path, case: str, expect: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    if case == "three":
        dirs = _lights(3)
    elif case == "identical":
        dirs = np.tile([[0.2, 0.1, 0.97]], (20, 1))
    elif case == "ring":
        az = np.radians(np.arange(12) * 30.0)
        dirs = np.stack([np.cos(az) * 0.7, np.sin(az) * 0.7, np.full(12, np.sqrt(1 - 0.49))], axis=1)
    else:
        dirs = _lights(12)
        dirs[5] = [0.9, 0.0, -0.2]
    lp = _lp_set(tmp_path / "set", dirs)
    assert cbm_main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert any(line.startswith("cbm: warning: ") and expect in line for line in err.splitlines()), err
    info = json.loads((tmp_path / "m" / "model.json").read_text())["info"]
    assert any(expect in w for w in info["warnings"])


def test_a_good_light_set_gets_no_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lp = _lp_set(tmp_path / "set", _lights(16))
    assert cbm_main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert json.loads((tmp_path / "m" / "model.json").read_text())["info"]["warnings"] == []


def test_nan_and_negative_pixels_are_warned(tmp_path: Path) -> None:
    from conftest import run_cli

    lp = _lp_set(tmp_path / "set", _lights(12), fmt="exr", dtype=np.float32)
    img = np.full((6, 5, 3), 0.5, np.float32)
    img[1, 2] = np.nan
    img[3, 3, 0] = -0.25
    write_image(tmp_path / "set" / "i04.exr", img)
    r = run_cli("cbm", "fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m"), "--no-progress")
    assert r.returncode == 0, r.stderr
    err = r.stderr  # through the CLI's logging, as a user sees it
    assert "cbm: warning: i04.exr: 3 non-finite (NaN/inf) values" in err
    assert "i04.exr: 1 negative values (down to -0.25)" in err


def test_an_lp_mixing_srgb_and_linear_images_is_refused(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    lp = _lp_set(tmp_path / "set", _lights(12))  # 8-bit PNG: sRGB
    rng = np.random.default_rng(5)
    write_image(tmp_path / "set" / "i07.png", (rng.random((6, 5, 3)) * 60000).astype(np.uint16))  # linear
    assert cbm_main(["fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m")]) == 2
    line = _one_error(capsys, "cbm")
    assert "i07.png: linear-encoded, but i00.png is srgb" in line
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("value", ["nan", "-1", "inf"])
def test_render_refuses_non_finite_or_negative_intensities(model_dir: Path, tmp_path: Path, value: str,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert cbm_main(["render", str(model_dir), "--light", "0", "0", "1", "--intensity", value,
                     "--out", str(tmp_path / "r.png")]) == 2
    assert "--intensity: expected a finite intensity >= 0" in _one_error(capsys, "cbm")
    assert not (tmp_path / "r.png").exists()


def test_render_warns_about_a_light_below_the_horizon(model_dir: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert cbm_main(["render", str(model_dir), "--light", "0.5", "0", "-0.5", "--out", str(tmp_path / "r.png")]) == 0
    err = capsys.readouterr().err
    assert "cbm: warning: 1 of 1 lights below the horizon (first: light 0, elevation -45.0 deg)" in err


def test_oserrors_of_the_users_making_name_the_target(model_dir: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "f").write_text("x")
    assert cbm_main(["export", str(model_dir), "--format", "relight", "--out", str(tmp_path / "f")]) == 2
    assert _one_error(capsys, "cbm") == f"cbm: error: {tmp_path / 'f'}: File exists"
    (tmp_path / "d").mkdir()
    assert cbm_main(["export", str(model_dir), "--format", "ptm", "--out", str(tmp_path / "d")]) == 2
    assert _one_error(capsys, "cbm") == f"cbm: error: {tmp_path / 'd'}: Is a directory"  # not the temporary


def test_a_truncated_png_is_one_line_even_on_the_real_stderr(tmp_path: Path) -> None:
    """libpng prints 'libpng error: ...' on file descriptor 2 itself; held while decoding, it no longer
    comes before the CLI's own line (a real process: the in-process tests only see sys.stderr)."""
    from conftest import run_cli

    lp = _lp_set(tmp_path / "set", _lights(8))
    p = tmp_path / "set" / "i03.png"
    p.write_bytes(p.read_bytes()[:60])
    r = run_cli("cbm", "fit", str(lp), "--model", "ptm", "--out", str(tmp_path / "m"))
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"cbm: error: {p}: not a readable image (Read error: hit end of file in "
                                     "png reader)"]


def test_npy_headers_numpy_would_repair_or_choke_on_are_refused(model_dir: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Found by tests/test_cli_fuzz.py: a newline inside the .npy header (numpy's Python-2 repair, a
    UserWarning) and a duplicated header start (tokenize.TokenError) were internal errors."""
    p = model_dir / "level.npy"
    raw = p.read_bytes()
    for bad in (raw[:69] + b"\n" + raw[69:], raw[:11] + raw[:11] + raw[11:]):
        p.write_bytes(bad)
        assert _render(model_dir, tmp_path / "x.png") == 2
        assert "level.npy: not a readable .npy" in _one_error(capsys, "cbm")


def test_a_single_ring_of_positions_is_warned_before_the_capture(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "ring.yaml"
    p.write_text(positions_yaml([(i * 30.0, 40.0) for i in range(12)]))
    for argv in (["positions", "check", str(p)], ["capture", "--positions", str(p), "--dry-run"]):
        assert rig_main(argv) == 0
        err = capsys.readouterr().err
        assert "rig: warning: degenerate light set: the 12 directions give a PTM design of rank 5" in err
    assert rig_main(["positions", "check", "hemisphere30.yaml"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_replay_fit_with_an_unknown_model_is_refused_before_anything_is_written(
        tmp_path: Path, positions8: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`rig replay S --fit --model quantum` on a good recording: exit 2 naming --model, no output folder."""
    from rig.cli import main as rig_main

    s = tmp_path / "S"
    assert rig_main(["capture", "--positions", str(positions8), "--out", str(s), "--size", "16",
                     "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "R"
    assert rig_main(["replay", str(s), "--out", str(out), "--fit", "--model", "quantum", "--no-progress"]) == 2
    assert _one_error(capsys, "rig").startswith("rig: error: --model: ")
    assert not out.exists()
