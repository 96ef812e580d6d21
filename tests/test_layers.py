"""Dependencies point one way: rac_core <- storage <- server <- webui, wired together by rac_app.

Every import of every module is read with ``ast`` (those inside functions too), so a lazy import
cannot hide a dependency against the direction (see ARCHITECTURE.md).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the project packages it must never import
FORBIDDEN = {
    "rac_core": {"storage", "server", "webui", "rac_app", "migrations"},
    "storage": {"server", "webui", "rac_app", "migrations"},
    "migrations": {"server", "webui", "rac_app"},
    "server": {"webui", "rac_app"},
    "webui": {"rac_app"},
}
# third-party packages a layer must not import (DESIGN.md: rac_core is pure)
FORBIDDEN_THIRD_PARTY = {"rac_core": {"fastapi", "sqlalchemy", "viser", "starlette", "alembic"}}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """The top-level package of every absolute import in ``path``, with its line."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


def violations(package: str) -> list[str]:
    banned = FORBIDDEN[package] | FORBIDDEN_THIRD_PARTY.get(package, set())
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name, line in sorted(imported_packages(path)):
            if name in banned:
                out.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_point_one_way(package):
    assert violations(package) == []


def test_the_scan_sees_lazy_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from webui.console import OperatorConsole\n    import server.app\n")
    assert imported_packages(module) == {("webui", 2), ("server", 3)}


def test_only_the_composition_root_knows_both_server_and_webui():
    root = {name for path in (ROOT / "rac_app").rglob("*.py") for name, _ in imported_packages(path)}
    assert {"server", "webui"} <= root
