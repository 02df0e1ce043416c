"""Property-based fuzzing of the CLI entry points (`rig.cli.main(argv)`, `cbm.cli.main(argv)`, in-process)
with malformed positions files, rig YAML, `.lp` files, images, session folders and model folders (issue 13).

Each example copies a valid seed into a fresh folder, corrupts it, runs one command and asserts the CLI's
contract on bad input: no traceback and no "internal error"; exit 0 or 2 (1 is the environment's, and nothing
here is); when it fails, exactly one error line, the last; and for corruptions that are certain to make the
input invalid (a value out of range, a truncated array or image, a deleted frame), never exit 0.

Fixed seed (``derandomize=True``), bounded examples (``CBM_FUZZ_SCALE`` multiplies them, default 1: about a
minute on 2 cores); the number of cases tried is printed by the last test (run pytest with ``-s`` to see it)
and written to ``bench/out/cli_fuzz_cases.txt``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_formats_fuzz import mutate, mutation

from cbm.cli import main as cbm_main
from cbm.lights import hemisphere
from rig.cli import main as rig_main
from rig.positions import positions_yaml

SCALE = float(os.environ.get("CBM_FUZZ_SCALE", "1"))
CASES: Counter[str] = Counter()


def fuzz(n: int) -> Callable[[Any], Any]:
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def run(prog: str, argv: list[str], kind: str, *, corrupt: bool) -> tuple[int, str]:
    """Run one command in-process; check the bad-input contract; return (exit code, stderr)."""
    CASES[kind] += 1
    out, err = io.StringIO(), io.StringIO()
    os.environ.pop("CBM_RIG_DEBUG", None)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = (rig_main if prog == "rig" else cbm_main)(argv)
        except SystemExit as exc:  # argparse's own errors
            rc = int(exc.code or 0)
    text = err.getvalue()
    lines = [line for line in text.splitlines() if line.strip()]
    assert "Traceback" not in text and "internal error" not in text, (argv, text)
    assert rc in (0, 2), (argv, rc, text)
    if rc:
        errors = [line for line in lines if line.startswith(f"{prog}: error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], (argv, text)
    if corrupt:
        assert rc != 0, (argv, "exit 0 on corrupt input", text)
    return rc, text


# --- seeds (built once) -----------------------------------------------------------------------------------
RIG_SEED = """name: fuzz
arm:
  driver: sim
  azimuth: {axis: X, min_deg: -360, max_deg: 360}
  elevation: {axis: Y, min_deg: 0, max_deg: 90}
  settle_s: 0
camera: {driver: sim, scene: matte, size: [8, 8], noise: false}
projector: {driver: sim}
"""


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from cbm.io.images import write_image
    from cbm.io.lp import write_lp

    root = tmp_path_factory.mktemp("seeds")
    (root / "pos.yaml").write_text(positions_yaml(hemisphere(6), settle_s=0.0))
    (root / "rig.yaml").write_text(RIG_SEED)
    lp = root / "lp"
    lp.mkdir()
    rng = np.random.default_rng(0)
    names = [f"i{i}.png" for i in range(8)]
    dirs = np.array([[np.cos(np.radians(az)) * np.cos(np.radians(el)), np.sin(np.radians(az)) *
                      np.cos(np.radians(el)), np.sin(np.radians(el))] for az, el in hemisphere(8)])
    for n in names:
        write_image(lp / n, (rng.random((5, 4, 3)) * 200 + 20).astype(np.uint8))
    write_lp(lp / "s.lp", names, dirs)
    with contextlib.redirect_stdout(io.StringIO()):
        assert cbm_main(["fit", str(lp / "s.lp"), "--model", "ptm", "--out", str(root / "model"),
                         "--no-progress"]) == 0
        assert rig_main(["capture", "--positions", str(root / "pos.yaml"), "--out", str(root / "session"),
                         "--size", "8", "--square", "2", "--no-ambient", "--no-progress"]) == 0
    return {"pos": root / "pos.yaml", "rig": root / "rig.yaml", "lp": lp, "model": root / "model",
            "session": root / "session"}


def test_seeds_are_valid(seeds: dict[str, Path]) -> None:
    with tempfile.TemporaryDirectory() as t:
        run("rig", ["positions", "check", str(seeds["pos"])], "seed", corrupt=False)
        run("rig", ["capture", "--positions", str(seeds["pos"]), "--rig", str(seeds["rig"]), "--dry-run"], "seed",
            corrupt=False)
        assert run("cbm", ["render", str(seeds["model"]), "--light", "0", "0", "1", "--out", f"{t}/r.png"],
                   "seed", corrupt=False)[0] == 0
        assert run("cbm", ["fit", str(seeds["session"]), "--model", "ptm", "--out", f"{t}/m", "--no-progress"],
                   "seed", corrupt=False)[0] == 0


# --- positions and rig YAML -------------------------------------------------------------------------------
BAD_POSITION_VALUES: list[tuple[str, Any]] = [
    ("elevation", 0), ("elevation", -10), ("elevation", 90.5), ("elevation", "high"), ("elevation", None),
    ("azimuth", "nan"), ("azimuth", ".inf"), ("azimuth", [1, 2]), ("name", "p" * 300), ("name", "../x"),
    ("name", ""), ("name", "a b"), ("name", "p00"), ("settle_s", -1), ("settle_s", 10000), ("extra", 1),
    ("direction", [0, 0, 0]), ("direction", [0, 0, -1]), ("direction", [1, 2]),
]


def _yaml_argv(seeds: dict[str, Path], kind: str, p: Path) -> list[str]:
    if kind == "positions":
        return ["capture", "--positions", str(p), "--dry-run"]
    return ["capture", "--positions", str(seeds["pos"]), "--rig", str(p), "--dry-run"]


@pytest.mark.parametrize("kind", ["positions", "rig"])
@fuzz(160)
@given(ops=st.lists(mutation, min_size=1, max_size=4))
def test_yaml_mutations(seeds: dict[str, Path], kind: str, ops: list[tuple[str, int, Any]]) -> None:
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "f.yaml"
        p.write_bytes(mutate(seeds["pos" if kind == "positions" else "rig"].read_bytes(), ops))
        run("rig", _yaml_argv(seeds, kind, p), kind, corrupt=False)


@fuzz(80)
@given(index=st.integers(1, 5), bad=st.sampled_from(BAD_POSITION_VALUES),
       drop=st.booleans())
def test_positions_with_a_bad_value(seeds: dict[str, Path], index: int, bad: tuple[str, Any],
                                    drop: bool) -> None:
    import yaml

    doc = yaml.safe_load(seeds["pos"].read_text())
    field, value = bad
    if field == "name" and value == "p00":
        doc["positions"][index]["name"] = "p00"  # duplicate of positions[0]
    else:
        doc["positions"][index][field] = value
    if drop:
        del doc["positions"][0]  # also too few (5)
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "pos.yaml"
        text = yaml.safe_dump(doc).replace("'nan'", ".nan").replace("'.inf'", ".inf")
        p.write_text(text)
        run("rig", ["positions", "check", str(p)], "positions", corrupt=True)


BAD_RIG: list[tuple[str, str]] = [
    ("driver: sim\n  azimuth", "driver: quantum\n  azimuth"), ("min_deg: 0", "min_deg: 95"),
    ("settle_s: 0", "settle_s: -1"), ("size: [8, 8]", "size: [8]"), ("scene: matte", "scene: marble"),
    ("projector: {driver: sim}", "projector: {driver: sim, x: 1}"), ("axis: Y", "axis: X"),
    ("name: fuzz\n", "name: fuzz\nname: twice\n"), ("camera:", "kamera:"),
]


@fuzz(30)
@given(bad=st.sampled_from(BAD_RIG))
def test_rig_yaml_with_a_bad_value(seeds: dict[str, Path], bad: tuple[str, str]) -> None:
    text = seeds["rig"].read_text()
    assert bad[0] in text
    with tempfile.TemporaryDirectory() as t:
        p = Path(t) / "rig.yaml"
        p.write_text(text.replace(bad[0], bad[1], 1))
        run("rig", _yaml_argv(seeds, "rig", p), "rig", corrupt=True)


# --- .lp files and images ---------------------------------------------------------------------------------
def _copy(src: Path, t: str) -> Path:
    dst = Path(t) / src.name
    shutil.copytree(src, dst)
    return dst


@fuzz(100)
@given(ops=st.lists(mutation, min_size=1, max_size=4))
def test_lp_mutations(seeds: dict[str, Path], ops: list[tuple[str, int, Any]]) -> None:
    with tempfile.TemporaryDirectory() as t:
        d = _copy(seeds["lp"], t)
        (d / "s.lp").write_bytes(mutate((d / "s.lp").read_bytes(), ops))
        run("cbm", ["fit", str(d / "s.lp"), "--model", "ptm", "--out", f"{t}/m", "--no-progress"], "lp",
            corrupt=False)


@fuzz(50)
@given(row=st.integers(1, 8), how=st.sampled_from(["name", "zero", "word", "count", "missing", "nan"]))
def test_lp_with_a_bad_row(seeds: dict[str, Path], row: int, how: str) -> None:
    with tempfile.TemporaryDirectory() as t:
        d = _copy(seeds["lp"], t)
        lines = (d / "s.lp").read_text().splitlines()
        name, *_ = lines[row].split()
        lines[row] = {"name": f"nothere.png {lines[row].split(maxsplit=1)[1]}", "zero": f"{name} 0 0 0",
                      "word": f"{name} 0.1 north 0.9", "nan": f"{name} nan 0 1", "count": lines[row],
                      "missing": lines[row]}[how]
        if how == "count":
            lines[0] = "9"
        if how == "missing":
            (d / name).unlink()
        (d / "s.lp").write_text("\n".join(lines) + "\n")
        run("cbm", ["fit", str(d / "s.lp"), "--model", "ptm", "--out", f"{t}/m", "--no-progress"], "lp",
            corrupt=True)


@fuzz(80)
@given(image=st.integers(0, 7), ops=st.lists(mutation, min_size=1, max_size=3))
def test_image_mutations(seeds: dict[str, Path], image: int, ops: list[tuple[str, int, Any]]) -> None:
    with tempfile.TemporaryDirectory() as t:
        d = _copy(seeds["lp"], t)
        p = d / f"i{image}.png"
        p.write_bytes(mutate(p.read_bytes(), ops))
        run("cbm", ["fit", str(d / "s.lp"), "--model", "ptm", "--out", f"{t}/m", "--no-progress"], "image",
            corrupt=False)


@fuzz(40)
@given(image=st.integers(0, 7), keep=st.floats(0.0, 0.9), other=st.sampled_from(["short", "size", "text"]))
def test_images_certainly_corrupt(seeds: dict[str, Path], image: int, keep: float, other: str) -> None:
    from cbm.io.images import write_image

    with tempfile.TemporaryDirectory() as t:
        d = _copy(seeds["lp"], t)
        p = d / f"i{image}.png"
        if other == "short":
            raw = p.read_bytes()
            p.write_bytes(raw[:int(len(raw) * keep)])
        elif other == "size":
            write_image(p, np.zeros((6, 4, 3), np.uint8))  # another size than the others
        else:
            p.write_text("not an image\n")
        run("cbm", ["fit", str(d / "s.lp"), "--model", "ptm", "--out", f"{t}/m", "--no-progress"], "image",
            corrupt=True)


# --- model folders ---------------------------------------------------------------------------------------
JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats(allow_nan=False)
                           | st.text(max_size=8), lambda c: st.lists(c, max_size=3)
                           | st.dictionaries(st.text(max_size=5), c, max_size=3), max_leaves=6)


def _json_paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _json_paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:4]):
            out += _json_paths(v, (*prefix, i))
    return out


def _render(model: Path, t: str, kind: str, corrupt: bool) -> None:
    run("cbm", ["render", str(model), "--light", "0.1", "0.2", "0.97", "--out", f"{t}/r.png"], kind,
        corrupt=corrupt)


@fuzz(150)
@given(pick=st.integers(0, 10**6), value=JSON_VALUES)
def test_model_header_fields_replaced(seeds: dict[str, Path], pick: int, value: Any) -> None:
    with tempfile.TemporaryDirectory() as t:
        m = _copy(seeds["model"], t)
        doc = json.loads((m / "model.json").read_text())
        paths = [p for p in _json_paths(doc) if p[0] not in ("info", "names", "components", "n_coefficients")]
        path = paths[pick % len(paths)]
        cur = doc
        for k in path[:-1]:
            cur = cur[k]
        cur[path[-1]] = value
        (m / "model.json").write_text(json.dumps(doc))
        _render(m, t, "model", corrupt=False)


@fuzz(80)
@given(ops=st.lists(mutation, min_size=1, max_size=4), target=st.sampled_from(["model.json", "coef.npy",
                                                                               "level.npy"]))
def test_model_file_mutations(seeds: dict[str, Path], ops: list[tuple[str, int, Any]], target: str) -> None:
    with tempfile.TemporaryDirectory() as t:
        m = _copy(seeds["model"], t)
        p = m / target
        p.write_bytes(mutate(p.read_bytes(), ops))
        _render(m, t, "model", corrupt=False)


@fuzz(40)
@given(target=st.sampled_from(["coef.npy", "level.npy"]), keep=st.floats(0.0, 0.99),
       how=st.sampled_from(["truncate", "delete", "outside", "shape"]))
def test_model_folders_certainly_corrupt(seeds: dict[str, Path], target: str, keep: float, how: str) -> None:
    with tempfile.TemporaryDirectory() as t:
        m = _copy(seeds["model"], t)
        p = m / target
        if how == "truncate":
            raw = p.read_bytes()
            p.write_bytes(raw[:int(len(raw) * keep)])
        elif how == "delete":
            p.unlink()
        else:
            doc = json.loads((m / "model.json").read_text())
            name = target[:-4]
            if how == "outside":
                doc["arrays"][name]["file"] = f"../{target}"
                shutil.copy(p, Path(t) / target)
            else:
                doc["arrays"][name]["shape"] = [int(s) + 1 for s in doc["arrays"][name]["shape"]]
            (m / "model.json").write_text(json.dumps(doc))
        _render(m, t, "model", corrupt=True)


# --- session folders -------------------------------------------------------------------------------------
def _fit_session(s: Path, t: str, kind: str, corrupt: bool) -> None:
    run("cbm", ["fit", str(s), "--model", "ptm", "--out", f"{t}/m", "--no-progress"], kind, corrupt=corrupt)


@fuzz(50)
@given(ops=st.lists(mutation, min_size=1, max_size=3), target=st.sampled_from(["manifest.json", "journal.jsonl",
                                                                               "frame"]),
       frame=st.integers(0, 10**6))
def test_session_mutations(seeds: dict[str, Path], ops: list[tuple[str, int, Any]], target: str,
                           frame: int) -> None:
    with tempfile.TemporaryDirectory() as t:
        s = _copy(seeds["session"], t)
        frames = sorted(s.glob("frames/*/*"))
        p = frames[frame % len(frames)] if target == "frame" else s / target
        p.write_bytes(mutate(p.read_bytes(), ops))
        _fit_session(s, t, "session", corrupt=False)


@fuzz(30)
@given(frame=st.integers(0, 10**6), how=st.sampled_from(["delete", "truncate", "manifest", "no-journal",
                                                         "torn-journal"]))
def test_session_folders_certainly_corrupt(seeds: dict[str, Path], frame: int, how: str) -> None:
    with tempfile.TemporaryDirectory() as t:
        s = _copy(seeds["session"], t)
        frames = sorted(s.glob("frames/*/*"))
        f = frames[frame % len(frames)]
        if how == "delete":
            f.unlink()
        elif how == "truncate":
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
        elif how == "manifest":
            (s / "manifest.json").write_text("{")
        elif how == "no-journal":
            (s / "journal.jsonl").unlink()
        else:
            lines = (s / "journal.jsonl").read_text().splitlines()
            lines[len(lines) // 2] = lines[len(lines) // 2][:10]
            (s / "journal.jsonl").write_text("\n".join(lines) + "\n")
        _fit_session(s, t, "session", corrupt=True)


def test_zz_report_the_number_of_cases(capsys: pytest.CaptureFixture[str]) -> None:
    total = sum(CASES.values())
    text = f"CLI fuzz: {total} cases ({', '.join(f'{k} {v}' for k, v in sorted(CASES.items()))})"
    out = ROOT / "bench" / "out"
    with contextlib.suppress(OSError):
        out.mkdir(parents=True, exist_ok=True)
        (out / "cli_fuzz_cases.txt").write_text(text + "\n")
    with capsys.disabled():
        print(f"\n{text}")
    assert total >= 0
