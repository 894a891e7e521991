"""tools/ and tests/ share code through ordinary imports (tools is a package), never by editing
the import path (issue 25): no sys.path, no site.addsitedir."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _python_files(folder: Path) -> list[Path]:
    """Every Python file under `folder`: *.py, and scripts whose first line names python."""
    out = []
    for path in sorted(folder.rglob("*")):
        if not path.is_file() or "__pycache__" in path.parts:
            continue
        if path.suffix == ".py":
            out.append(path)
        elif not path.suffix:
            with open(path, "rb") as f:
                first = f.readline()
            if first.startswith(b"#!") and b"python" in first:
                out.append(path)
    return out


def import_path_edits(source: str, name: str = "<source>") -> list[int]:
    """Line numbers where `source` reaches sys.path (sys.path.insert, sys.path = ..., from sys
    import path) or calls site.addsitedir."""
    lines = []
    for node in ast.walk(ast.parse(source, name)):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if (node.value.id, node.attr) in (("sys", "path"), ("site", "addsitedir")):
                lines.append(node.lineno)
        elif (
            isinstance(node, ast.ImportFrom)
            and node.module in ("sys", "site")
            and any(a.name in ("path", "addsitedir") for a in node.names)
        ):
            lines.append(node.lineno)
    return lines


def test_the_check_sees_each_way_of_editing_the_import_path():
    edits = [
        "import sys\nsys.path.insert(0, 'tools')",
        "import sys\nsys.path[:0] = ['tools']",
        "from sys import path\npath.append('tools')",
        "import site\nsite.addsitedir('tools')",
    ]
    assert [import_path_edits(s) for s in edits] == [[2], [2], [1], [2]]
    assert import_path_edits("import sys\nprint(sys.argv, 'sys.path')") == []


def test_no_file_under_tools_or_tests_edits_the_import_path():
    files = _python_files(ROOT / "tools") + _python_files(ROOT / "tests")
    assert len(files) > 40  # the walk found the folders
    found = {
        str(p.relative_to(ROOT)): lines
        for p in files
        if (lines := import_path_edits(p.read_text(encoding="utf-8"), str(p)))
    }
    assert found == {}, f"import through the tools package instead: {found}"
