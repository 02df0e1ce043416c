"""Positions files: the shipped set, the generator, and one-line errors naming file, line and field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.lights import hemisphere
from rig.errors import ConfigError
from rig.positions import MIN_POSITIONS, load_positions, parse_positions, positions_yaml
from tests.conftest import run_cli


def test_shipped_hemisphere30_is_found_by_bare_name_from_any_folder(tmp_path: Path) -> None:
    ps = load_positions("hemisphere30.yaml")
    assert len(ps) == 30
    els = np.array([p.elevation for p in ps])
    assert 15 <= els.min() and els.max() <= 80
    r = run_cli("rig", "positions", "check", "hemisphere30.yaml", cwd=tmp_path)
    assert r.returncode == 0 and "30 positions OK" in r.stdout


def test_generator_spreads_lights() -> None:
    pairs = hemisphere(30)
    assert len(pairs) == 30
    els = [e for _, e in pairs]
    assert len(set(els)) == 30  # no single ring: PTM's design matrix stays full rank
    ps = parse_positions(positions_yaml(pairs))
    d = np.array([p.light_dir for p in ps])
    cos = d @ d.T
    np.fill_diagonal(cos, -1)
    nearest = np.degrees(np.arccos(cos.max(axis=1)))
    assert nearest.min() > 8.0  # well spread: no two lights nearly coincide
    # neighbours in capture order differ in azimuth
    az = np.array([a for a, _ in pairs])
    daz = np.abs((np.diff(az) + 180) % 360 - 180)
    assert daz.min() > 90


def test_direction_form_is_accepted_and_normalized() -> None:
    text = "positions:\n" + "".join(f"  - {{direction: [{x}, 0.2, 1.0]}}\n" for x in range(-3, 3))
    ps = parse_positions(text, "d.yaml")
    assert len(ps) == 6
    assert np.allclose([np.linalg.norm(p.light_dir) for p in ps], 1)
    assert ps[3].azimuth == pytest.approx(np.degrees(np.arctan2(0.2, 0.0)))


def _good(n: int = 6) -> str:
    return positions_yaml(hemisphere(n))


@pytest.mark.parametrize(
    "text, expect",
    [
        (_good().replace("settle_s: 0.5", "setle_s: 0.5"), "x.yaml:1: setle_s: expected no such field"),
        (_good().replace("elevation: 26.124", "elevation: 95.0"),
         "positions[1].elevation: expected 0 < elevation <= 90"),
        (_good() + "- {name: p00b, azimuth: 0.0, elevation: 18.622}\n", "duplicate position"),
        (_good(MIN_POSITIONS - 1), f"expected at least {MIN_POSITIONS} positions"),
        ("positions: [1, 2\n", "x.yaml:2: invalid YAML"),
        ("just a string\n", "x.yaml:1: <top>: expected a mapping"),
        (_good().replace("{name: p01, azimuth", "{name: p00, azimuth"), "positions[1].name: duplicate"),
        (_good().replace("azimuth: 0.0, elevation", "elevation"), "expected both azimuth and elevation"),
    ],
)
def test_bad_positions_give_one_line_naming_file_line_field(text: str, expect: str) -> None:
    with pytest.raises(ConfigError) as ei:
        parse_positions(text, "x.yaml")
    msg = str(ei.value).splitlines()[0]
    assert expect in msg
    assert msg.startswith("x.yaml:")


def test_bad_elevation_names_its_line() -> None:
    text = _good().replace("elevation: 26.124", "elevation: 95.0")
    line = next(i + 1 for i, t in enumerate(text.splitlines()) if "95.0" in t)
    with pytest.raises(ConfigError, match=rf"^x.yaml:{line}: positions\[\d\]\.elevation"):
        parse_positions(text, "x.yaml")


def test_cli_bad_positions_exit_2_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(_good().replace("elevation: 26.124", "elevation: -3.0"))
    r = run_cli("rig", "capture", "--positions", str(bad), "--out", str(tmp_path / "S"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and str(bad) in r.stderr
    assert not (tmp_path / "S").exists()  # nothing written for a bad plan


def test_cli_positions_hemisphere_prints_loadable_yaml(tmp_path: Path) -> None:
    r = run_cli("rig", "positions", "hemisphere", "--count", "12")
    assert r.returncode == 0
    assert len(parse_positions(r.stdout)) == 12
    r = run_cli("rig", "positions", "hemisphere", "--count", "0")
    assert r.returncode == 2 and "--count" in r.stderr
