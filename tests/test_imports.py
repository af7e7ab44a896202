"""House rules on imports, read from the source with `ast` (nothing is imported or run).

- No stage imports another (docs/contributing.md): what a stage needs from an upstream comes from
  `cache_schema`. `stages.common` is the shared helpers, not a stage; `stages/__init__.py` is the
  registry that imports every stage so that they register, and is not a stage either.
- No import cycle among the modules of `vidihand/finetune/`: they read top-down (settings, then
  data and objective, then loop).

Every import statement counts: top level, inside a function, under `if TYPE_CHECKING:` (a cycle
through a type-only import is still two modules that each need the other to be read). The import
of a parent package that Python performs implicitly before a submodule (`vidihand.finetune`
before `vidihand.finetune.settings`) is not an edge: a package's `__init__` importing its
submodules is the top of the order, not a cycle; an explicit `from vidihand.finetune import X`
inside a submodule is one, and is caught.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def module_name(path: Path, root: Path) -> str:
    """`stages/render.py` -> `stages.render`; `vidihand/finetune/__init__.py` -> `vidihand.finetune`."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules_under(folder: str, root: Path = REPO) -> dict[str, Path]:
    """{module name: file} of every module in `folder` (a package folder under `root`)."""
    return {module_name(p, root): p for p in sorted((root / folder).rglob("*.py"))}


def imported_modules(path: Path, known: set[str], root: Path = REPO) -> dict[str, int]:
    """{module of `known`: line of its first import} for every import statement in `path`.

    `from P import name` imports the submodule `P.name` when that is a module of `known`, else `P`
    itself; relative imports are resolved against the file's package.
    """
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: dict[str, int] = {}

    def add(target: str, line: int) -> None:
        # `import a.b.c` binds `a`, but the module read is `a.b.c`: its longest known prefix
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target:
            found.setdefault(target, line)

    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            source = node.module or ""
            if node.level:  # `from ..x import y` in package a.b.c: a.b.x
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                add(sub if sub in known else source, node.lineno)
    found.pop(name, None)
    return found


def import_graph(folder: str, root: Path = REPO) -> dict[str, set[str]]:
    """{module: the modules of the same folder it imports}."""
    modules = modules_under(folder, root)
    return {name: set(imported_modules(path, set(modules), root)) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as a path [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def stage_imports_of_stages(root: Path = REPO) -> list[str]:
    """`file:line imports module` for every import, by a stage, of a `stages` module other than
    `stages.common` (the registry `stages/__init__.py` and `stages/common.py` are not stages)."""
    allowed = {"stages", "stages.common"}
    modules = modules_under("stages", root)
    return [
        f"{path.relative_to(root)}:{line} imports {target}"
        for name, path in modules.items()
        if name not in allowed
        for target, line in imported_modules(path, set(modules), root).items()
        if target not in allowed
    ]


def test_no_stage_imports_another_stage():
    bad = stage_imports_of_stages()
    assert not bad, "a stage imports another stage; move what it needs to cache_schema/: " + "; ".join(bad)


def test_finetune_modules_import_each_other_without_a_cycle():
    graph = import_graph("vidihand/finetune")
    assert {"vidihand.finetune.settings", "vidihand.finetune.objective", "vidihand.finetune.data"} <= set(graph)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle in vidihand/finetune: " + " -> ".join(cycle)


# The checkers themselves, on small trees: function-local, TYPE_CHECKING and relative imports
# are edges; the implicit import of the parent package is not.


def write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_cycle_check_sees_local_type_checking_and_relative_imports(tmp_path):
    write(
        tmp_path,
        {
            "pkg/__init__.py": "from pkg.a import A\nfrom . import b\n",
            "pkg/a.py": "def f():\n    from pkg.b import B\n",
            "pkg/b.py": "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from .c import C\n",
            "pkg/c.py": "import os\nimport pkg.a\n",
        },
    )
    graph = import_graph("pkg", tmp_path)
    assert graph == {"pkg": {"pkg.a", "pkg.b"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.c"}, "pkg.c": {"pkg.a"}}
    assert find_cycle(graph) == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]
    write(tmp_path, {"pkg/c.py": "from pkg import A\n"})  # the package's re-export: an edge to __init__
    assert find_cycle(import_graph("pkg", tmp_path)) == ["pkg", "pkg.a", "pkg.b", "pkg.c", "pkg"]
    write(tmp_path, {"pkg/c.py": "import os\n"})
    assert find_cycle(import_graph("pkg", tmp_path)) is None


def test_the_stage_check_sees_a_function_local_import(tmp_path):
    write(
        tmp_path,
        {
            "stages/__init__.py": "from . import common, a, b  # the registry\n",
            "stages/common.py": "",
            "stages/a.py": "from stages.common import x\n",
            "stages/b.py": "from stages import common\n\n\ndef plan():\n    from stages.a import helper\n",
        },
    )
    assert stage_imports_of_stages(tmp_path) == ["stages/b.py:5 imports stages.a"]


# `cache_schema/` reads top-down: each module imports only modules below it in this order (the
# bottom first). A module added to the folder must be placed here.
CACHE_SCHEMA_ORDER = [
    "cache_schema",
    "cache_schema.errors",
    "cache_schema.storage.errors",
    "cache_schema.storage.scratch",
    "cache_schema.storage.base",
    "cache_schema.storage.lease",
    "cache_schema.storage.local",
    "cache_schema.storage.memory",
    "cache_schema.storage.object",
    "cache_schema.storage.path",
    "cache_schema.storage.staging",
    "cache_schema.storage",
    "cache_schema.node_cache",
    "cache_schema.layout",
    "cache_schema.dtypes",
    "cache_schema.codecs",
    "cache_schema.checkpoints",
    "cache_schema.tables",
    "cache_schema.records",
    "cache_schema.targets",
    "cache_schema.artifact",
    "cache_schema.predictions",
    "cache_schema.bundle",
    "cache_schema.integrity",
    "cache_schema.sharding",
    "cache_schema.segments",
    "cache_schema.latents",
    "cache_schema.features",
    "cache_schema.shards",
]


def upward_imports(graph: dict[str, set[str]], order: list[str]) -> list[str]:
    """`a imports b` for every import of a module placed above the importer in `order`."""
    rank = {name: i for i, name in enumerate(order)}
    return sorted(f"{a} imports {b}" for a, targets in graph.items() for b in targets if rank[b] > rank[a])


def test_cache_schema_reads_top_down():
    graph = import_graph("cache_schema")
    assert sorted(graph) == sorted(CACHE_SCHEMA_ORDER), "place new cache_schema modules in CACHE_SCHEMA_ORDER"
    assert find_cycle(graph) is None
    assert upward_imports(graph, CACHE_SCHEMA_ORDER) == []


def test_the_order_check_sees_an_upward_import():
    graph = {"p.low": {"p.high"}, "p.high": set()}
    assert upward_imports(graph, ["p.low", "p.high"]) == ["p.low imports p.high"]
    assert upward_imports(graph, ["p.high", "p.low"]) == []
