"""The design's rooms, read from the source: data flows terrain -> render -> nav through files and values, scenes
composes them, and no module's imports come back to it."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("nav", "terrain", "render", "scenes")


def _imports(path: Path, room: str, top_level_only: bool) -> set[str]:
    """The craternav modules a file imports (every import, or those run when it is imported), as dotted names."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = f"craternav.{room}" if node.level == 1 else "craternav"
                base = f"{package}.{base}" if base else package
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out.update(n for n in names if n.startswith("craternav."))
    return out


def _modules() -> dict[str, tuple[Path, str]]:
    return {(f"craternav.{room}" if p.stem == "__init__" else f"craternav.{room}.{p.stem}"): (p, room)
            for room in ROOMS for p in sorted((ROOT / room).glob("*.py"))}


@pytest.mark.parametrize("room", ["nav", "terrain", "render"])
def test_a_room_imports_no_other_room(room):
    """nav works on real images and catalogues without terrain or render; render takes terrain's outputs, not its
    code; none of them imports scenes, which composes them."""
    crossing = {name: sorted(i for i in _imports(path, r, top_level_only=False)
                             if i.split(".")[1] != room)
                for name, (path, r) in _modules().items() if r == room}
    assert {name: found for name, found in crossing.items() if found} == {}


def test_no_import_cycles():
    """No chain of module-level imports leads back to where it started."""
    modules = _modules()
    graph = {name: {i for i in _imports(path, room, top_level_only=True) if i in modules and i != name}
             for name, (path, room) in modules.items()}
    done, on_path = set(), []

    def visit(name):
        if name in on_path:
            raise AssertionError("import cycle: " + " -> ".join(on_path[on_path.index(name):] + [name]))
        if name in done:
            return
        on_path.append(name)
        for nxt in sorted(graph[name]):
            visit(nxt)
        on_path.pop()
        done.add(name)

    for name in sorted(graph):
        visit(name)
    assert len(done) == len(modules) > 40
