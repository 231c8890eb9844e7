"""The package's layers, as docs/architecture.md draws them: what each may import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import loopwatch

PACKAGE = Path(loopwatch.__file__).parent
COMMANDS = PACKAGE / "commands"
# what a command module may share with the others: argument parsing, figures, the user's input
# files and the table
SHARED = {"args", "figures", "inputs", "cli", "__init__"}


def imports(path: Path) -> set[str]:
    """The loopwatch modules that a file imports, by dotted name."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("loopwatch"):
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names if a.name.startswith("loopwatch"))
    return names


@pytest.mark.slow
def test_core_and_monitor_leave_zenoh_out():
    code = (
        "import sys, loopwatch.core, loopwatch.monitor.runner, loopwatch.monitor.commissioning, "
        "loopwatch.monitor.assessor, loopwatch.assess, loopwatch.spec, loopwatch.wire; "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'zenoh' "
        "or m.startswith(('loopwatch.daemon', 'loopwatch.commands'))); print(bad)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout


def test_core_imports_only_core_and_the_spec():
    for path in (PACKAGE / "core").glob("*.py"):
        bad = {
            m
            for m in imports(path)
            if not m.startswith(("loopwatch.core", "loopwatch.spec")) and m != "loopwatch"
        }
        assert not bad, f"{path.name} imports {sorted(bad)}"


def test_the_assessments_import_no_other_layer():
    for path in (PACKAGE / "assess").glob("*.py"):
        bad = {m for m in imports(path) if not m.startswith("loopwatch.assess")}
        assert not bad, f"assess/{path.name} imports {sorted(bad)}"


def test_monitor_does_not_import_the_daemon_or_the_commands():
    for path in (PACKAGE / "monitor").glob("*.py"):
        bad = {
            m
            for m in imports(path)
            if m.startswith(("loopwatch.daemon", "loopwatch.commands", "loopwatch.sim"))
        }
        assert not bad, f"{path.name} imports {sorted(bad)}"


def test_no_command_module_imports_another():
    commands = {p.stem for p in COMMANDS.glob("*.py")} - SHARED
    for path in COMMANDS.glob("*.py"):
        others = {
            m.split(".")[2]
            for m in imports(path)
            if m.startswith("loopwatch.commands.") and len(m.split(".")) > 2
        }
        bad = (others & commands) - {path.stem}
        assert not bad, f"commands/{path.name} imports commands {sorted(bad)}"


def test_nothing_in_the_package_imports_the_clients():
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        bad = [
            n
            for n in ast.walk(tree)
            if isinstance(n, (ast.Import, ast.ImportFrom))
            and any(
                name.startswith("clients")
                for name in (
                    [n.module or ""] if isinstance(n, ast.ImportFrom) else [a.name for a in n.names]
                )
            )
        ]
        assert not bad, f"{path.relative_to(PACKAGE)} imports the clients package"


def test_the_web_package_does_not_import_the_daemon_or_the_commands():
    for path in (PACKAGE / "web").glob("*.py"):
        bad = {m for m in imports(path) if m.startswith(("loopwatch.daemon", "loopwatch.commands"))}
        assert not bad, f"web/{path.name} imports {sorted(bad)}"
