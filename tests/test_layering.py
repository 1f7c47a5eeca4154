"""Architecture rules of DESIGN.md section 1, checked on the source (ast), not by convention.

io <- nerf <- segmentation <- editor: a package may import only those to its left; nothing but
editor (and the CLI / bench, which sit on top) imports editor; only editor/ui imports Open3D's GUI;
`cloudstudio --help` must not import heavy libraries.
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


def _imports(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, node.lineno))
            out += [(f"{node.module}.{alias.name}", node.lineno) for alias in node.names]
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


def test_cli_import_is_light() -> None:
    code = ("import sys, cloudstudio.cli as c; c.build_parser(); "
            "heavy = [m for m in ('torch', 'open3d', 'pycolmap', 'pyrender', 'cv2') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"`cloudstudio --help` imports {out.stdout.strip()}"
