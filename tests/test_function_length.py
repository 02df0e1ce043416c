"""No function in rig/, calib/ or cbm/ is longer than 120 lines, except those docs/architecture.md lists
(section "Functions over 120 lines", one `path::name` per entry, each with its reason)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LIMIT = 120
SECTION = "## Functions over 120 lines"


def long_functions(root: Path, packages: tuple[str, ...] = ("rig", "calib", "cbm"),
                   limit: int = LIMIT) -> dict[str, int]:
    """``{"pkg/mod.py::name": lines}`` for every function or method longer than `limit` lines."""
    out: dict[str, int] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > limit:
                        out[f"{path.relative_to(root).as_posix()}::{node.name}"] = n
    return out


def listed_exceptions(doc: str) -> set[str]:
    """The `path::name` entries of the architecture page's exceptions section."""
    start = doc.index(SECTION) + len(SECTION)
    end = doc.find("\n## ", start)
    return set(re.findall(r"`([\w/.]+\.py::\w+)`", doc[start: end if end >= 0 else None]))


def test_every_long_function_is_listed_with_a_reason() -> None:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    unlisted = {k: v for k, v in long_functions(ROOT).items() if k not in listed_exceptions(doc)}
    assert not unlisted, (f"functions over {LIMIT} lines: {unlisted}; split them, or list each in "
                          f"docs/architecture.md ({SECTION}) with its reason")


def test_a_long_function_is_found_wherever_it_is(tmp_path: Path) -> None:
    body = "".join(f"    x{i} = {i}\n" for i in range(LIMIT))
    (tmp_path / "rig").mkdir()
    (tmp_path / "rig" / "a.py").write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}")
    (tmp_path / "cbm" / "sub").mkdir(parents=True)
    nested = body.replace("    ", "        ")
    (tmp_path / "cbm" / "sub" / "b.py").write_text(f"class K:\n    def method(self):\n{nested}")
    (tmp_path / "calib").mkdir()
    assert long_functions(tmp_path) == {"rig/a.py::long": LIMIT + 1, "cbm/sub/b.py::method": LIMIT + 1}
    doc = f"# x\n{SECTION}\n- `rig/a.py::long`: a reason\n\n## Next\n- `cbm/sub/b.py::method`\n"
    assert listed_exceptions(doc) == {"rig/a.py::long"}  # only the section's entries count
