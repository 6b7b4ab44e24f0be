"""The layout and the layering rules of docs/architecture.md hold for the code as it is."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tasa_data"
DEVICES = ("allegro", "dynamixel", "xela")
# Device modules on the fake's side of the seam: they may import the fake, the driver modules may not.
FAKE_SIDE = {"fake", "can_link", "cli"}
SHARED_DRIVER_PIECES = {"__init__.py", "errors.py", "listeners.py", "_lazy.py", "board.py", "reader_process.py"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(path: Path, name: str, known: dict[str, Path]) -> set[str]:
    """Every tasa_data module `path` imports, at module level or inside a function."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import sub` imports the submodule when there is one, the package otherwise.
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        found.update(t for t in targets if t in known and t != name)
    return found


def _graph() -> dict[str, set[str]]:
    known = _modules()
    return {name: _imports(path, name, known) for name, path in known.items()}


def test_there_are_no_import_cycles() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_every_driver_file_sits_in_a_device_package() -> None:
    loose = sorted(p.name for p in (PACKAGE / "drivers").glob("*.py") if p.name not in SHARED_DRIVER_PIECES)
    assert not loose, f"driver files outside a device package: {loose}"
    folders = sorted(p.name for p in (PACKAGE / "drivers").iterdir() if p.is_dir() and p.name != "__pycache__")
    assert folders == sorted(DEVICES)


@pytest.mark.parametrize("device", DEVICES)
def test_driver_modules_never_import_their_fake(device: str) -> None:
    graph = _graph()
    prefix = f"tasa_data.drivers.{device}"
    fake_side = {f"{prefix}.{m}" for m in FAKE_SIDE}
    for name, imported in graph.items():
        if name.startswith(prefix + ".") and name not in fake_side:
            assert not imported & fake_side, f"{name} imports {sorted(imported & fake_side)}"


def test_drivers_know_nothing_of_recording_simulation_or_learning() -> None:
    above = ("recorders", "sim", "datasets", "policies", "evaluation", "viz", "lerobot_devices")
    for name, imported in _graph().items():
        if name.startswith("tasa_data.drivers"):
            bad = sorted(m for m in imported if m.split(".")[1] in above)
            assert not bad, f"{name} imports {bad}"


def _documented_tree() -> list[str]:
    """The folders of the fenced tree under '## Layout' in docs/architecture.md, as paths."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = re.search(r"## Layout\n.*?```text\n(.*?)```", text, re.S)
    assert block, "docs/architecture.md has no '## Layout' section with a ```text tree"
    paths: list[str] = []
    stack: list[str] = []
    for line in block.group(1).splitlines():
        match = re.match(r"( *)(\S+/)\s", line + " ")
        if not match:
            continue
        depth = len(match.group(1)) // 2
        stack = [*stack[:depth], match.group(2).rstrip("/")]
        paths.append("/".join(stack))
    return paths


def test_architecture_page_lists_every_package_folder() -> None:
    actual = sorted(
        str(p.parent.relative_to(ROOT)) for p in PACKAGE.rglob("__init__.py") if "__pycache__" not in p.parts
    )
    documented = sorted(p for p in _documented_tree() if p.startswith("tasa_data"))
    assert documented == actual
