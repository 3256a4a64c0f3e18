"""The layout shows the architecture: the library and the services never import the apps
(mfrpinp/apps/), which sit on top of them behind the command-line front end (mfrpinp/cli/)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = [
    "mfrpinp/core",
    "mfrpinp/config",
    "mfrpinp/bus",
    "mfrpinp/io",
    "mfrpinp/ros",
    "schemas",
    "services",
]
LIBRARY_MODULES = ["mfrpinp/errors.py", "mfrpinp/priority.py"]


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_the_library_and_the_services_import_no_app():
    files = [ROOT / m for m in LIBRARY_MODULES]
    files += [p for d in LIBRARY for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 50
    bad = {
        str(p.relative_to(ROOT)): sorted(n for n in _imports(p) if n.startswith("mfrpinp.apps"))
        for p in files
    }
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"library or service modules importing an app: {bad}"
