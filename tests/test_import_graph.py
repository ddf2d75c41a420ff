"""depthcache_jax's import graph has no circle and no upward import.

The graph is read from the source, not from ``sys.modules``: every ``import`` / ``from ... import``
statement of every module under ``depthcache_jax/``, function-local and ``TYPE_CHECKING`` ones
included (a function-local import is still a dependency a reader has to follow), each resolved to
the most specific module it names (``from depthcache_jax.models import fast`` → ``models.fast``;
``from depthcache_jax import models`` → the ``models`` package's ``__init__``). The implicit import
of a parent package that Python performs is not an edge (as in import-linter).

"Upward" is defined by the layer lists below, lowest first. A module may import modules of its own
block and of lower layers; blocks written side by side in one layer (``(a, b)``) are independent:
neither imports the other. A pattern names a module and everything under it (``"models"`` covers
the ``models`` package and its submodules; ``"__init__"`` is ``depthcache_jax`` itself). Every
module must be placed in `PACKAGE_LAYERS`, so a new module has to say where it sits.

``python tests/test_import_graph.py`` prints the graph, one module and its imports a line.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "depthcache_jax"

#: The package, bottom to top. Note the real order of models and compressors: FastV's baseline
#: prunes inside the model's prefix pass (`compressors.fastv` reads `models.FastVPrune`), so
#: compressors sit above models; models and sim never import the compressor or each other, and
#: `rollout` is where they meet (DESIGN.md).
PACKAGE_LAYERS: list[tuple[tuple[str, ...], ...]] = [
    # foundations: static configs, state types, small helpers with no stage logic
    (
        (
            "config",
            "types",
            "segments",
            "sanitize",
            "branch",
            "overrides",
            "latency",
            "xla_flags",
            "mappings",
            "sharding",
            "progress",
        ),
    ),
    # the compressor's stages (Sec. III), one per module
    (("depth", "protection", "partition", "matching", "schedule", "auxiliary"),),
    # the step that composes them, the public API, and what reads only the core
    (("cache", "compact", "diagnostics", "__init__", "synthetic", "viz"),),
    # the VLA and the simulator: independent of each other
    (("models",), ("sim",)),
    # the one compact → model → attention path that the loop, the deployment loop and the
    # server share, beside the compressors (neither reads the other), and the jerk of the
    # executed commands (it reads the sim's action scale)
    (("compressors",), ("model_call",), ("smoothness",)),
    (("rollout", "token_augment"),),
    (("deploy",), ("training",)),
    (("serve",),),
    (("cli", "__main__"),),
]

#: Inside `models`: one public entry (`models.api`, re-exported by the package) dispatches on
#: ``ModelConfig.runtime`` to the two runtimes, which share their math through `models.common`
#: and never import each other.
MODEL_LAYERS: list[tuple[tuple[str, ...], ...]] = [
    (("models.config", "models.normalize", "models.tokenizer"),),
    (("models.gemma", "models.siglip"),),
    (("models.common",),),
    (("models.rtc",),),
    (("models.pi05",), ("models.fast",)),
    (("models.api", "models.checkpoint"),),
    (("models.__init__",),),
]

#: Inside `cli` (the main job): the flags and the report at the bottom, what the closed loop runs
#: (`cli.policy`, which ``experiments/`` also read) above them, the two runs side by side, and the
#: package's `main` on top.
CLI_LAYERS: list[tuple[tuple[str, ...], ...]] = [
    (("cli.args",), ("cli.report",)),
    (("cli.policy",),),
    (("cli.synthetic",), ("cli.closed_loop",)),
    (("cli.__init__",),),
    (("cli.__main__",),),
]


def module_names(package: pathlib.Path = PACKAGE) -> dict[str, pathlib.Path]:
    """Dotted name relative to the package (``"models.fast"``; ``"__init__"`` for the root,
    ``"models.__init__"`` for a subpackage's) → its file."""
    names = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).with_suffix("").parts
        names[".".join(parts)] = path
    return names


def imports_of(source: str, name: str, known: set[str], root: str = "depthcache_jax") -> set[str]:
    """The package modules ``source`` (module ``name``) imports, anywhere in its body."""
    package = name.rpartition(".")[0]  # ``models.fast`` → ``models``; ``models.__init__`` too

    def exact(dotted: str) -> str | None:
        """``depthcache_jax.a.b`` → ``a.b`` or ``a.b.__init__`` if that is a module, else None."""
        if dotted != root and not dotted.startswith(root + "."):
            return None
        relative = dotted[len(root) + 1 :]
        for candidate in (relative, f"{relative}.__init__".lstrip(".")):
            if candidate and candidate in known:
                return candidate
        return None

    def resolve(dotted: str) -> str | None:
        """The most specific module of ``dotted`` (``a.b.name`` → ``a.b``)."""
        while dotted:
            if (module := exact(dotted)) is not None:
                return module
            dotted = dotted.rpartition(".")[0]
        return None

    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = [root] + (package.split(".") if package else [])
                base = base[: len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # ``from pkg import sub`` imports the submodule when there is one, else pkg itself
            targets = [f"{module}.{alias.name}" for alias in node.names]
            targets = [target if exact(target) else module for target in targets]
        else:
            continue
        found.update(filter(None, map(resolve, targets)))
    found.discard(name)
    return found


def build_graph(package: pathlib.Path = PACKAGE) -> dict[str, set[str]]:
    """Module → the package modules it imports."""
    names = module_names(package)
    return {name: imports_of(path.read_text(), name, set(names)) for name, path in names.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def _matches(pattern: str, name: str) -> bool:
    if pattern.endswith("__init__"):
        return name == pattern
    return name == pattern or name.startswith(pattern + ".")


def placement(layers, name: str) -> tuple[int, int] | None:
    """``(layer, block)`` of ``name`` in ``layers``, or None when no pattern covers it."""
    for layer_index, layer in enumerate(layers):
        for block_index, block in enumerate(layer):
            if any(_matches(pattern, name) for pattern in block):
                return layer_index, block_index
    return None


def upward_imports(graph: dict[str, set[str]], layers) -> list[str]:
    """Each import that goes to a higher layer or across independent blocks of one layer."""
    found = []
    for name in sorted(graph):
        here = placement(layers, name)
        if here is None:
            continue
        for target in sorted(graph[name]):
            there = placement(layers, target)
            if there is None or there[0] < here[0] or there == here:
                continue
            kind = "upward" if there[0] > here[0] else "across independent blocks"
            found.append(f"{name} -> {target} ({kind}: layer {here} -> {there})")
    return found


def print_graph(graph: dict[str, set[str]]) -> None:
    for name in sorted(graph):
        print(f"{name} -> {' '.join(sorted(graph[name]))}")


# ---- tests ---------------------------------------------------------------------------------------


def test_the_parser_sees_function_local_and_relative_imports():
    source = (
        "import os\n"
        "from depthcache_jax.models.config import ModelConfig\n"
        "from . import gemma\n"
        "from ..cache import step\n"
        "def f():\n"
        "    from depthcache_jax.models import fast, get_config\n"
        "    import depthcache_jax.sim.render\n"
    )
    known = {"__init__", "cache", "models.__init__", "models.config", "models.fast"}
    known |= {"models.gemma", "models.pi05", "sim.__init__", "sim.render"}
    assert imports_of(source, "models.pi05", known) == {
        "models.config",
        "models.gemma",
        "cache",
        "models.fast",
        "models.__init__",  # get_config is a name of the package, not a module
        "sim.render",
    }


def test_the_checks_catch_a_circle_and_an_upward_import():
    graph = {"models.pi05": {"models.fast"}, "models.fast": {"models.pi05"}, "config": {"cli"}}
    assert cycles(graph) == [["models.fast", "models.pi05"]]
    assert len(upward_imports(graph, MODEL_LAYERS)) == 2  # the runtimes are independent blocks
    assert upward_imports(graph, PACKAGE_LAYERS) == [
        "config -> cli (upward: layer (0, 0) -> (8, 0))"
    ]


def test_graph_has_no_circle():
    graph = build_graph()
    assert "models.fast" in graph and "cli.__init__" in graph  # the package was found and read
    found = cycles(graph)
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_every_module_has_a_layer():
    graph = build_graph()
    assert [name for name in sorted(graph) if placement(PACKAGE_LAYERS, name) is None] == []
    models = [name for name in sorted(graph) if name.startswith("models.")]
    assert [name for name in models if placement(MODEL_LAYERS, name) is None] == []
    cli = [name for name in sorted(graph) if name.startswith("cli.")]
    assert [name for name in cli if placement(CLI_LAYERS, name) is None] == []


@pytest.mark.parametrize("layers", ["PACKAGE_LAYERS", "MODEL_LAYERS", "CLI_LAYERS"])
def test_no_upward_import(layers):
    found = upward_imports(build_graph(), globals()[layers])
    assert not found, f"imports against {layers}:\n" + "\n".join(found)


if __name__ == "__main__":
    print_graph(build_graph())
