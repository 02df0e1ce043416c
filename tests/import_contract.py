"""The one-way dependency graph, checked statically: `cbm` imports neither `rig` nor `calib`; `calib` may
import `cbm` but not `rig`; `rig` may import both.

Every ``.py`` under rig/, cbm/ and calib/ is parsed (nothing is imported), and every import is seen: at module
level or inside a function, ``if TYPE_CHECKING`` blocks included, relative imports resolved against the file's
package, and ``importlib.import_module("...")`` / ``__import__("...")`` calls with a literal module name.
``bash dev.sh test`` runs this before pytest; it prints ``file:line: rule`` for each violation and exits 1.

    python tests/import_contract.py [ROOT]
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

PACKAGES = ("cbm", "calib", "rig")
FORBIDDEN: dict[str, tuple[str, ...]] = {"cbm": ("rig", "calib"), "calib": ("rig",), "rig": ()}


@dataclass(frozen=True)
class Violation:
    """One import that breaks the contract."""

    path: Path
    line: int
    importer: str  # the top-level package of the importing file
    imported: str  # the dotted module name imported

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.importer} must not import {self.imported.split('.')[0]} " \
               f"(imports {self.imported})"


def module_name(root: Path, path: Path) -> tuple[list[str], bool]:
    """Dotted name parts of `path` under `root`, and whether it is a package's ``__init__``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        return parts[:-1], True
    return parts, False


def _resolve(parts: list[str], is_pkg: bool, level: int, module: str | None) -> str:
    package = parts if is_pkg else parts[:-1]
    up = level - 1
    if up >= len(package):
        return "<beyond the top-level package>" + (f".{module}" if module else "")
    base = package[: len(package) - up]
    return ".".join([*base, *([module] if module else [])])


def _literal(node: ast.expr | None) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _call_target(call: ast.Call) -> str | None:
    f = call.func
    if isinstance(f, ast.Name) and f.id in ("__import__", "import_module"):
        return f.id
    if isinstance(f, ast.Attribute) and f.attr == "import_module":
        return "import_module"
    if isinstance(f, ast.Attribute) and f.attr == "__import__" and isinstance(f.value, ast.Name) \
            and f.value.id == "builtins":
        return "__import__"
    return None


def imports_of(tree: ast.AST, parts: list[str], is_pkg: bool) -> Iterator[tuple[int, str]]:
    """(line, dotted module name) of every import in `tree`, wherever it is."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _resolve(parts, is_pkg, node.level, node.module)
                yield node.lineno, base
                if node.module is None:  # from . import x: x may be a module
                    for a in node.names:
                        yield node.lineno, f"{base}.{a.name}"
            elif node.module:
                yield node.lineno, node.module
        elif isinstance(node, ast.Call) and (kind := _call_target(node)) and node.args:
            name = _literal(node.args[0])
            if name is None:
                continue
            if kind == "import_module" and name.startswith("."):
                pkg = next((_literal(k.value) for k in node.keywords if k.arg == "package"), None)
                if pkg is None and len(node.args) > 1:
                    pkg = _literal(node.args[1])
                if pkg is None:
                    continue
                level = len(name) - len(name.lstrip("."))
                name = _resolve(pkg.split("."), True, level, name.lstrip(".") or None)
            yield node.lineno, name


def check_file(root: Path, path: Path) -> list[Violation]:
    """The violations of one file under `root` (its package is the first folder under `root`)."""
    parts, is_pkg = module_name(root, path)
    importer = parts[0]
    banned = FORBIDDEN.get(importer, ())
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for line, name in imports_of(tree, parts, is_pkg):
        top = name.split(".")[0]
        if top in banned or name.startswith("<beyond"):
            out.append(Violation(path, line, importer, name))
    return out


def check_tree(root: Path) -> list[Violation]:
    """Every violation in the packages under `root`, in file and line order."""
    out: list[Violation] = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out.extend(check_file(root, path))
    return sorted(out, key=lambda v: (str(v.path), v.line))


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0]) if args else Path(__file__).resolve().parent.parent
    missing = [p for p in PACKAGES if not (root / p).is_dir()]
    if missing:
        print(f"import contract: {root}: no {', '.join(missing)} package folder", file=sys.stderr)
        return 2
    bad = check_tree(root)
    for v in bad:
        print(v, file=sys.stderr)
    if bad:
        print(f"import contract: {len(bad)} import(s) break the one-way graph (cbm -> nothing of rig/calib; "
              "calib -> cbm; rig -> both)", file=sys.stderr)
        return 1
    print("import contract: ok (cbm imports neither rig nor calib; calib does not import rig)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
