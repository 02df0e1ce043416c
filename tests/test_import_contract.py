"""The static import contract (tests/import_contract.py) holds on the real tree and reports fixture modules
that break it, wherever the import hides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests import import_contract as ic

ROOT = Path(__file__).resolve().parent.parent

BAD_CBM = '''\
"""A cbm module that reaches into rig and calib in every way the contract must see."""
import importlib
import json


def load():
    from rig.session import read_session
    return read_session


def late():
    mod = importlib.import_module("rig.sim.devices")
    cal = __import__("calib.radiometry")
    rel = importlib.import_module(".errors", package="rig")
    return mod, cal, rel


def fine():
    from cbm.io import images
    from . import sibling
    return images, sibling, json
'''
BAD_CALIB = "import rig.errors\nfrom cbm.errors import InputError\n"
GOOD_RIG = "from calib import radiometry\nfrom cbm.io import session\n\n\ndef f():\n    import calib.io\n"
BEYOND = "from ... import rig\n"


def _tree(tmp_path: Path) -> Path:
    for pkg in ic.PACKAGES:
        (tmp_path / pkg / "io").mkdir(parents=True)
        (tmp_path / pkg / "__init__.py").write_text("")
        (tmp_path / pkg / "io" / "__init__.py").write_text("")
    (tmp_path / "cbm" / "bad.py").write_text(BAD_CBM)
    (tmp_path / "cbm" / "io" / "up.py").write_text(BEYOND)
    (tmp_path / "calib" / "bad.py").write_text(BAD_CALIB)
    (tmp_path / "rig" / "good.py").write_text(GOOD_RIG)
    return tmp_path


def test_the_project_keeps_the_one_way_graph() -> None:
    assert [str(v) for v in ic.check_tree(ROOT)] == []


def test_a_fixture_that_breaks_the_contract_is_reported_at_each_import(tmp_path: Path) -> None:
    root = _tree(tmp_path)
    got = {(v.path.relative_to(root).as_posix(), v.line, v.imported) for v in ic.check_tree(root)}
    assert got == {
        ("cbm/bad.py", 7, "rig.session"),  # inside a function
        ("cbm/bad.py", 12, "rig.sim.devices"),  # importlib.import_module with a literal name
        ("cbm/bad.py", 13, "calib.radiometry"),  # __import__
        ("cbm/bad.py", 14, "rig.errors"),  # relative import_module with a literal package
        ("cbm/io/up.py", 1, "<beyond the top-level package>"),  # a relative import out of cbm
        ("cbm/io/up.py", 1, "<beyond the top-level package>.rig"),
        ("calib/bad.py", 1, "rig.errors"),  # calib may use cbm, not rig
    }


def test_the_command_prints_file_line_and_rule_and_fails(tmp_path: Path) -> None:
    root = _tree(tmp_path)
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "import_contract.py"), str(root)],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert f"{root / 'cbm' / 'bad.py'}:7: cbm must not import rig (imports rig.session)" in r.stderr
    assert f"{root / 'calib' / 'bad.py'}:1: calib must not import rig (imports rig.errors)" in r.stderr
    assert "rig/good.py" not in r.stderr
    ok = subprocess.run([sys.executable, str(ROOT / "tests" / "import_contract.py"), str(ROOT)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
