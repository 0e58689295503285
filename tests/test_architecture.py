"""Data flows one way through the rooms: check every import against docs/architecture.md's table."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("protocols", "task_sets", "gateway", "unity_bridge", "experiment_server", "analysis", "comanip")
ALLOWED = {
    "protocols": set(),
    "task_sets": set(),
    "gateway": {"protocols"},
    "unity_bridge": {"protocols"},
    "experiment_server": {"protocols", "task_sets", "unity_bridge"},
    "analysis": {"protocols", "task_sets", "experiment_server"},
    "comanip": set(ROOMS),
}


def imported_rooms(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in ROOMS}
    return found


def test_rooms_import_only_what_architecture_allows() -> None:
    violations = []
    for room in ROOMS:
        for path in sorted((ROOT / room).rglob("*.py")):
            bad = imported_rooms(path) - ALLOWED[room] - {room}
            if bad:
                violations.append(f"{path.relative_to(ROOT)} imports {sorted(bad)}")
    assert not violations, "\n".join(violations)


def test_the_checker_sees_imports() -> None:
    # guard against a checker that silently finds nothing
    assert "protocols" in imported_rooms(ROOT / "experiment_server" / "recording" / "recorder.py")
