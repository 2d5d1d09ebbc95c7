"""The package's rooms and the spine they stand on (docs/architecture.md): every module of primeify (and of the
adapters and recipes installed inside it) belongs to one room, the module-level imports have no cycle, and every
import goes down the spine: to the module's own room or to a room of lower rank, never up.

Imports are read with `ast`, not by importing anything. Module level means anywhere but inside a function (class
bodies, ``try``/``if`` blocks included), ``if TYPE_CHECKING:`` blocks aside: they never run. Importing
``a.b.c`` also runs the packages ``a.b`` and ``a`` (their ``__init__``), so those count as imported too, except the
packages the importing module itself sits in (already running). Function-level imports may break a cycle, but they
go down the spine as well, except the few named in `LAZY_UPWARD`.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"primeify": ROOT / "primeify", "primeify.adapters": ROOT / "adapters", "primeify.recipes": ROOT / "recipes"}

# room: (rank, module prefixes). A module belongs to the room of its longest prefix (the root room: exact names).
# Rooms of equal rank are siblings: neither imports the other. The table in docs/architecture.md is this one.
ROOMS: dict[str, tuple[int, tuple[str, ...]]] = {
    "base": (0, ("primeify.errors", "primeify.files", "primeify.seeds", "primeify.geometry", "primeify.progress",
                 "primeify.version", "primeify.recipes")),
    "layers": (1, ("primeify.layers",)),
    "data": (1, ("primeify.data",)),
    "twins": (1, ("primeify.twins",)),
    "adapters": (2, ("primeify.adapters",)),
    "model": (3, ("primeify.model",)),
    "merging": (4, ("primeify.merging",)),
    "distill": (5, ("primeify.distill",)),
    "evaluate": (5, ("primeify.evaluate",)),
    "analyze": (6, ("primeify.analyze",)),
    "bench": (6, ("primeify.bench",)),
    "pipeline": (7, ("primeify.pipeline",)),
    "teachers": (8, ("primeify.teachers",)),
    "convert": (9, ("primeify.pipeline.convert",)),
    "cli": (10, ("primeify.cli",)),
    "root": (11, ("primeify", "primeify.__main__")),
}
ROOT_ROOM = "root"

# Function-level imports that go up the spine, each with its reason (importer, imported).
LAZY_UPWARD = {
    # `min_tokens: auto` measures the crossover with the layer benchmark (tests replace bench_layer there)
    ("primeify.layers.gate", "primeify.bench.layer"),
    # the benchmarks' model comes from the same sources as the commands' (a trained teacher, a checkpoint)
    ("primeify.bench.setup", "primeify.teachers.source"),
}


def _modules() -> dict[str, Path]:
    found = {}
    for package, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported primeify module, line, at module level) of every import ``module`` makes."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, int, bool]] = []

    def target(name: str) -> str | None:  # the module a dotted name imports: itself or its longest module prefix
        while name and name not in MODULES:
            name = name.rpartition(".")[0]
        return name or None

    def visit(nodes: list[ast.stmt], top: bool) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and _is_type_checking(node):
                visit(node.orelse, top)
                continue
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(node.body, False)
                continue
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    origin = ".".join(base + ([node.module] if node.module else []))
                else:
                    origin = node.module or ""
                # `from package import name`: the submodule where ``name`` is one, else the package
                names = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in MODULES else origin for a in node.names]
            else:
                for child in ast.iter_child_nodes(node):  # if/try/with/class bodies at this level
                    if isinstance(child, ast.stmt):
                        visit([child], top)
                for field in ("handlers",):
                    for handler in getattr(node, field, []):
                        visit(handler.body, top)
                continue
            for name in names:
                hit = target(name) if name.startswith("primeify") else None
                if hit is not None and hit != module:
                    found.append((hit, node.lineno, top))
    visit(ast.parse(path.read_text()).body, True)
    return found


def _with_packages(module: str, imported: str) -> set[str]:
    """``imported`` and the packages it runs on the way that ``module`` does not sit in itself."""
    own = {".".join(module.split(".")[:i]) for i in range(1, len(module.split(".")) + 1)}  # a package: itself too
    parts = imported.split(".")
    return {imported} | {p for p in (".".join(parts[:i]) for i in range(1, len(parts))) if p not in own and p in MODULES}


def room_of(module: str) -> str | None:
    best, length = None, -1
    for room, (_, prefixes) in ROOMS.items():
        for prefix in prefixes:
            exact = room == ROOT_ROOM
            if (module == prefix or (not exact and module.startswith(prefix + "."))) and len(prefix) > length:
                best, length = room, len(prefix)
    return best


def graph(top_level: bool) -> dict[str, dict[str, int]]:
    """importer -> {imported module: line}, for module-level imports (``top_level``) or function-level ones."""
    edges: dict[str, dict[str, int]] = {m: {} for m in MODULES}
    for module, path in MODULES.items():
        for imported, line, top in _imports(module, path):
            if top == top_level:
                for hit in _with_packages(module, imported) if top_level else {imported}:
                    edges[module].setdefault(hit, line)
    return edges


def upward(edges: dict[str, dict[str, int]]) -> dict[tuple[str, str], str]:
    """The imports of ``edges`` that go up the spine or sideways to a sibling room: (importer, imported) -> where."""
    bad = {}
    for module, imported in edges.items():
        room = room_of(module)
        rank = ROOMS[room][0]
        for other, line in imported.items():
            if room_of(other) != room and ROOMS[room_of(other)][0] >= rank:
                bad[module, other] = (f"{MODULES[module].relative_to(ROOT)}:{line}: {room} (rank {rank}) imports "
                                      f"{other} ({room_of(other)}, rank {ROOMS[room_of(other)][0]})")
    return bad


def find_cycle(edges: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle of ``edges`` as a path [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, {})):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := walk(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state and (found := walk(start)) is not None:
            return found
    return None


def test_every_module_has_a_room():
    assert len(MODULES) > 50
    assert [m for m in MODULES if room_of(m) is None] == []
    unused = [p for _, prefixes in ROOMS.values() for p in prefixes if p not in MODULES]
    assert unused == []  # a room naming a module that is gone


def test_module_level_imports_have_no_cycle():
    cycle = find_cycle(graph(top_level=True))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_module_level_imports_go_down_the_spine():
    assert list(upward(graph(top_level=True)).values()) == []


def test_function_level_imports_go_down_the_spine_but_the_named_few():
    bad = upward(graph(top_level=False))
    assert [where for pair, where in bad.items() if pair not in LAZY_UPWARD] == []
    assert LAZY_UPWARD - set(bad) == set()  # an exception that went away leaves the list


def test_the_checks_can_fail():
    edges = {"primeify.layers.policy": {"primeify.model.surgery": 1}, "primeify.model.surgery": {"primeify.layers.policy": 2}}
    assert find_cycle(edges) == ["primeify.layers.policy", "primeify.model.surgery", "primeify.layers.policy"]
    assert list(upward({"primeify.layers.policy": {"primeify.model.surgery": 1}})) == [
        ("primeify.layers.policy", "primeify.model.surgery")]
    assert upward({"primeify.model.surgery": {"primeify.layers.policy": 1}}) == {}
    assert upward({"primeify.bench.model": {"primeify.analyze.damage": 1}}) != {}  # siblings of one rank
    assert upward({"primeify.pipeline.convert": {"primeify.pipeline.recipe": 1}}) == {}
    assert upward({"primeify.pipeline.recipe": {"primeify.pipeline.convert": 1}}) != {}  # one folder, two rooms
    assert upward({"primeify.model.export": {"primeify": 1}}) != {}  # the package root is the top
    assert room_of("primeify.somewhere_new") is None  # a new top-level module must be given a room


def test_imports_are_read_as_python_runs_them(tmp_path):
    text = ("from __future__ import annotations\nfrom typing import TYPE_CHECKING\nfrom ..layers import gate\n"
            "from . import state\nif TYPE_CHECKING:\n    from ..pipeline.convert import convert\n"
            "try:\n    from ..files import atomic_write\nexcept ImportError:\n    pass\n"
            "def f():\n    from primeify.teachers.source import resolve_teacher\n")
    path = tmp_path / "example.py"
    path.write_text(text)
    found = _imports("primeify.model.example", path)
    assert sorted(found) == [("primeify.files", 8, True), ("primeify.layers.gate", 3, True),
                             ("primeify.model.state", 4, True), ("primeify.teachers.source", 12, False)]
    assert _with_packages("primeify.model.example", "primeify.layers.gate") == {"primeify.layers.gate", "primeify.layers"}


def test_the_table_in_docs_architecture_is_this_one():
    text = (ROOT / "docs" / "architecture.md").read_text()
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*(\w+)\s*\|([^|]*)\|", text, flags=re.MULTILINE)
    documented = {room: (int(rank), tuple(re.findall(r"`([\w.]+)`", modules))) for rank, room, modules in rows}
    assert documented == ROOMS
