"""House rules on imports, read from the source with `ast` (nothing is imported or run).

- No stage imports another (docs/contributing.md): what a stage needs from an upstream comes from
  `cache_schema`. `stages.common` is the shared helpers, not a stage; `stages/__init__.py` is the
  registry that imports every stage so that they register, and is not a stage either.
- No import cycle among the modules of `vidihand/finetune/`: they read top-down (settings, then
  data and objective, then loop).
- The layers run one way: `vidihand/` imports neither Ray, Hydra, `pipeline` nor `stages`; no
  `pipeline` module imports `stages` but the composition root `pipeline/__main__.py`, which
  registers them (the pipeline reads `pipeline.stage.REGISTRY`); `pipeline/` reads top-down.
- No module imports another module's private (`_name`) name, nor reads one as `module._name`:
  what a second module needs is public, with a docstring, in the module that owns it.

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
    "cache_schema.storage.inputs",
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


# --------------------------------------------------------------------------- the layers

PACKAGES = ("cache_schema", "vidihand", "pipeline", "stages", "hydra_plugins")
# The composition root: `python -m pipeline` imports the stages here, and nowhere else in pipeline/.
COMPOSITION_ROOT = "pipeline.__main__"


def external_imports(folder: str, prefixes: tuple[str, ...], root: Path = REPO) -> list[str]:
    """`file:line imports module` for every import in `folder` of a module named by one of
    `prefixes` (a package and its submodules: `ray` matches `ray.train`, not `rayon`)."""
    found = []
    for path in sorted((root / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            else:
                continue
            found += [
                f"{path.relative_to(root)}:{node.lineno} imports {name}"
                for name in names
                if any(name == p or name.startswith(p + ".") for p in prefixes)
            ]
    return found


def pipeline_imports_of_stages(root: Path = REPO) -> list[str]:
    """`file:line imports module` for every import of a `stages` module by a `pipeline` module other
    than the composition root."""
    stage_modules = set(modules_under("stages", root))
    return [
        f"{path.relative_to(root)}:{line} imports {target}"
        for name, path in modules_under("pipeline", root).items()
        if name != COMPOSITION_ROOT
        for target, line in imported_modules(path, stage_modules, root).items()
    ]


def test_vidihand_imports_neither_ray_hydra_pipeline_nor_stages():
    bad = external_imports("vidihand", ("ray", "hydra", "omegaconf", "pipeline", "stages"))
    assert not bad, "vidihand/ is a plain library (docs/contributing.md): " + "; ".join(bad)


def test_pipeline_imports_no_stage_but_in_its_composition_root():
    bad = pipeline_imports_of_stages()
    assert not bad, (
        "pipeline/ reads the stages from pipeline.stage.REGISTRY; only pipeline/__main__.py imports them: "
        + "; ".join(bad)
    )
    assert "stages" in imported_modules(REPO / "pipeline" / "__main__.py", set(modules_under("stages")))


# `pipeline/` reads top-down, the bottom first: the run's plumbing, the stage contracts, the Ray
# runtime, what runs the DAG, the sweep, then the front ends (config, the CLI, the composition root).
PIPELINE_ORDER = [
    "pipeline",
    "pipeline.errors",
    "pipeline.actor_setup",
    "pipeline.ray_job",
    "pipeline.restarts",
    "pipeline.elastic",
    "pipeline.faults",
    "pipeline.paths",
    "pipeline.context",
    "pipeline.resources",
    "pipeline.shared_root",
    "pipeline.preflight",
    "pipeline.stage",
    "pipeline.identity",
    "pipeline.settings",
    "pipeline.trained",
    "pipeline.manifests",
    "pipeline.runtime",
    "pipeline.decoder_summary",
    "pipeline.report",
    "pipeline.dag",
    "pipeline.sweep.plan",
    "pipeline.sweep.record",
    "pipeline.sweep.display",
    "pipeline.sweep.launch",
    "pipeline.sweep.upstream",
    "pipeline.sweep",
    "pipeline.config",
    "pipeline.cli",
    "pipeline.__main__",
]


def test_pipeline_reads_top_down():
    graph = import_graph("pipeline")
    assert find_cycle(graph) is None, "import cycle in pipeline/: " + " -> ".join(find_cycle(graph))
    placed = {a: {b for b in targets if b in PIPELINE_ORDER} for a, targets in graph.items() if a in PIPELINE_ORDER}
    assert set(PIPELINE_ORDER) <= set(graph), "a module of PIPELINE_ORDER is gone: update the order"
    assert set(graph) <= set(PIPELINE_ORDER), "place new pipeline modules in PIPELINE_ORDER"
    assert upward_imports(placed, PIPELINE_ORDER) == []


# --------------------------------------------------------------------------- private names


def is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_uses(folders: tuple[str, ...] = PACKAGES, root: Path = REPO) -> list[str]:
    """`file:line uses module._name` for every private name of one of the repo's modules that another
    module imports (`from m import _name`) or reads through an imported module (`m._name`)."""
    modules: dict[str, Path] = {}
    for folder in folders:
        modules.update(modules_under(folder, root))
    ours = {name.split(".")[0] for name in modules}
    found = []
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        bound: dict[str, str] = {}  # local name -> the module of ours it is bound to
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.asname and alias.name in modules:
                        bound[alias.asname] = alias.name
            elif isinstance(node, ast.ImportFrom):
                source = node.module or ""
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                if source.split(".")[0] not in ours:
                    continue
                for alias in node.names:
                    if is_private(alias.name) and source != name:
                        found.append(f"{path.relative_to(root)}:{node.lineno} uses {source}.{alias.name}")
                    if f"{source}.{alias.name}" in modules:
                        bound[alias.asname or alias.name] = f"{source}.{alias.name}"
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and is_private(node.attr):
                module = bound.get(node.value.id)
                if module and module != name:
                    found.append(f"{path.relative_to(root)}:{node.lineno} uses {module}.{node.attr}")
    return sorted(set(found))


def test_no_module_uses_a_private_name_of_another():
    bad = private_uses()
    assert not bad, "a private name is used across modules; make it public where it is defined: " + "; ".join(bad)


def test_the_layer_checks_see_local_imports_and_roots(tmp_path):
    write(
        tmp_path,
        {
            "vidihand/__init__.py": "",
            "vidihand/a.py": "import os\nimport rayon\n\n\ndef f():\n    import ray.train\n",
            "vidihand/b.py": "from pipeline.stage import Stage\n",
            "pipeline/__init__.py": "",
            "pipeline/__main__.py": "import stages\n",
            "pipeline/cli.py": "def run():\n    from stages.decode import x\n",
            "pipeline/stage.py": "REGISTRY = {}\n",
            "stages/__init__.py": "from . import decode\n",
            "stages/decode.py": "from pipeline.stage import REGISTRY\n",
        },
    )
    assert external_imports("vidihand", ("ray", "pipeline"), tmp_path) == [
        "vidihand/a.py:6 imports ray.train",
        "vidihand/b.py:1 imports pipeline.stage",
    ]
    assert pipeline_imports_of_stages(tmp_path) == ["pipeline/cli.py:2 imports stages.decode"]


def test_the_private_check_sees_imports_and_attributes(tmp_path):
    write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "_hidden = 1\n__version__ = '1'\n\n\ndef _own():\n    return _hidden\n",
            "pkg/b.py": "from pkg.a import __version__, _hidden\nfrom os import _exit\n",
            "pkg/c.py": "from pkg import a\nimport pkg.a as alias\n\nx = a._hidden + alias._own() + a.__name__\n",
            "pkg/d.py": "from . import a\n\n\nclass D:\n    def f(self):\n        return self._x, a.public\n",
        },
    )
    assert private_uses(("pkg",), tmp_path) == [
        "pkg/b.py:1 uses pkg.a._hidden",
        "pkg/c.py:4 uses pkg.a._hidden",
        "pkg/c.py:4 uses pkg.a._own",
    ]
