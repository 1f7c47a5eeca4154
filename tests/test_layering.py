"""Architecture rules of docs/architecture.md, checked on the source (ast), not by convention.

io <- nerf <- segmentation <- editor: a package may import only those to its left; nothing but
editor (and the CLI / bench, which sit on top) imports editor; the product (io, nerf,
segmentation, editor, cli.py) imports neither bench nor tests, so the installed package does not
need its benchmarks or test gear (the one exception: cli.py lets bench/cli.py register the
`bench` subcommands when it builds the parser, and goes without them when bench is absent); only
editor/ui imports Open3D's GUI; `cloudstudio --help` must not import heavy libraries. Relative imports (``from .codec import Pose``) are resolved first.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = {"io": {"io"}, "nerf": {"io", "nerf"}, "segmentation": {"io", "nerf", "segmentation"},
           "editor": {"io", "nerf", "segmentation", "editor"}}
GUI_MODULES = ("open3d.visualization.gui", "open3d.visualization.rendering")


def _package_of(path: Path, root: Path) -> list[str]:
    """The dotted package a source file belongs to: ROOT/editor/session/x.py -> cloudstudio.editor.session."""
    try:
        rel = path.resolve().relative_to(root)
    except ValueError:  # a file outside the checkout (the checker's own test): top level
        return ["cloudstudio"]
    return ["cloudstudio", *rel.parts[:-1]]


def _imports(path: Path, root: Path = ROOT) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in ``path``; for ``from M import a`` both M
    and M.a (a may be a module). Relative imports resolve against the file's package."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = _package_of(path, root)
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            out.append((module, node.lineno))
            out += [(f"{module}.{alias.name}", node.lineno) for alias in node.names]
    return out


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_dependency_direction() -> None:
    bad = []
    for package, allowed in ALLOWED.items():
        for path in _sources(package):
            for name, line in _imports(path):
                parts = name.split(".")
                if parts[0] == "cloudstudio" and len(parts) > 1 and parts[1] in ALLOWED \
                        and parts[1] not in allowed:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "layering violated:\n" + "\n".join(bad)


PRODUCT = ("io", "nerf", "segmentation", "editor", "cli.py", "__init__.py")
NOT_PRODUCT = ("cloudstudio.bench", "cloudstudio.tests", "tests")
# The one way in from the product to bench: cli.py's build_parser lets bench/cli.py register the
# `bench` subcommands (and goes without them when bench is not installed). Nothing else.
BENCH_REGISTRATION = ("cli.py", "cloudstudio.bench.cli")


def _product_sources() -> list[Path]:
    return [p for name in PRODUCT for p in ([ROOT / name] if name.endswith(".py") else _sources(name))]


def _is_not_product(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in NOT_PRODUCT)


def test_product_imports_neither_bench_nor_tests() -> None:
    bad, registration = [], []
    for path in _product_sources():
        rel = path.relative_to(ROOT).as_posix()
        for name, line in _imports(path):
            if _is_not_product(name):
                if (rel, name) == BENCH_REGISTRATION or (rel == BENCH_REGISTRATION[0] and name.startswith(
                        BENCH_REGISTRATION[1] + ".")):
                    registration.append(line)
                else:
                    bad.append(f"{rel}:{line} imports {name}")
    assert not bad, "the product imports bench or tests:\n" + "\n".join(bad)
    assert registration, f"{BENCH_REGISTRATION[0]} no longer registers bench: update BENCH_REGISTRATION"
    tree = ast.parse((ROOT / BENCH_REGISTRATION[0]).read_text(encoding="utf-8"))
    top = {n.lineno for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)}
    assert not top & set(registration), "cli.py must import bench inside a function, not at import time"


def test_gui_only_in_editor_ui() -> None:
    bad = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in (".venv", "tests", "build") or rel.parts[:2] == ("editor", "ui"):
            continue
        for name, line in _imports(path):
            if name.startswith(GUI_MODULES) or name == "open3d.visualization":
                bad.append(f"{rel}:{line} imports {name}")
    assert not bad, "GUI imported outside editor/ui:\n" + "\n".join(bad)


def test_checker_sees_a_violation(tmp_path: Path) -> None:
    # The rule must be able to fail: an io module importing nerf is reported.
    bad = tmp_path / "bad.py"
    bad.write_text("from cloudstudio.nerf import model\nimport open3d.visualization.gui as gui\n")
    names = [n for n, _ in _imports(bad)]
    assert "cloudstudio.nerf" in names and "open3d.visualization.gui" in names


def test_checker_resolves_relative_imports(tmp_path: Path) -> None:
    # tmp_path stands for the checkout: io/x.py's "from ..bench import natlab" is cloudstudio.bench
    (tmp_path / "io").mkdir()
    src = tmp_path / "io" / "x.py"
    src.write_text("from ..bench import natlab\nfrom . import cameras\nfrom .geometry import backproject\n")
    names = [n for n, _ in _imports(src, tmp_path.resolve())]
    assert "cloudstudio.bench" in names and "cloudstudio.bench.natlab" in names
    assert "cloudstudio.io.cameras" in names and "cloudstudio.io.geometry.backproject" in names
    assert _is_not_product("cloudstudio.bench.natlab") and not _is_not_product("cloudstudio.benchmarks")


def test_cli_import_is_light() -> None:
    code = ("import sys, cloudstudio.cli as c; c.build_parser(); "
            "heavy = [m for m in ('torch', 'open3d', 'pycolmap', 'pyrender', 'cv2') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"`cloudstudio --help` imports {out.stdout.strip()}"
