"""The package's layering, read from the source (imports inside functions included): no module
imports a layer above its own, pretraining does not import fine-tuning, and importing the
settings loads neither the native extension nor torch. ``make lint`` runs this file too."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "compass"

# Lowest first. A module may import its own layer and those below it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("compass", "compass.errors", "compass._loader", "compass.__version__", "compass.utils", "compass.geometry"),
    # The presets (compass.methods) are a table of graphs: the data checks read which streams each needs.
    ("compass.data", "compass.checkpoint", "compass.metrics", "compass.synth", "compass.plots", "compass.tasks",
     "compass.losses", "compass.models", "compass.linear_probe", "compass.methods"),
    ("compass.config", "compass.training", "compass.runs", "compass.probe", "compass.loop", "compass.weights", "compass.inference"),
    ("compass.pretrain", "compass.pretrain_cli", "compass.finetune", "compass.eval", "compass.export", "compass.features"),
    ("compass.experiments",),
)
# Pairs of the same layer that must stay apart: (importer prefix, imported prefix).
APART = (("compass.pretrain", "compass.finetune"), ("compass.probe", "compass.finetune"),
         ("compass.finetune", "compass.pretrain"))


def layer(module: str) -> int:
    """The layer of `module`: that of the longest prefix listed."""
    best, found = -1, -1
    for k, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, found = len(name), k
    if found < 0:
        raise AssertionError(f"{module}: in no layer of tests/test_layers.py")
    return found


def sources() -> dict[str, ast.Module]:
    """Each module of the package by name, parsed."""
    return {".".join(("compass", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__"):
            ast.parse(path.read_text(), str(path)) for path in sorted(PACKAGE.rglob("*.py"))}


def imports() -> dict[str, set[str]]:
    """Each module of the package and the package modules it imports."""
    graph: dict[str, set[str]] = {}
    for module, tree in sources().items():
        deps: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "compass":
                deps.add(node.module)
                if node.module == "compass":  # from compass import _loader
                    deps |= {f"compass.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.split(".")[0] == "compass"}
        graph[module] = deps
    return graph


def test_no_module_imports_a_higher_layer() -> None:
    # The package itself is the public facade: it re-exports the weight loaders (compass.weights),
    # imported when first used, so that nothing below depends on them.
    upward = [f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})"
              for m, deps in imports().items() if m != "compass" for d in sorted(deps) if layer(d) > layer(m)]
    facade = imports()["compass"] - {"compass", "compass.errors", "compass.inference", "compass.weights"}  # the last two for types only
    assert not facade, f"compass/__init__.py imports {sorted(facade)}"
    assert not upward, "\n".join(upward)


# The only imports of package modules inside functions, each for a reason an import at the top
# cannot meet: (module, imported).
DEFERRED = {
    ("compass", "compass"),  # the facade: `import compass` loads no torch; the loaders and encode on first use
    ("compass.data.settings", "compass"),  # importing the settings leaves the native extension unloaded
    ("compass.utils.provenance", "compass"),  # the build's commit from the extension, only where git has none
}


def test_package_modules_are_imported_at_the_top_of_a_module() -> None:
    inside: set[tuple[str, str]] = set()
    for module, tree in sources().items():
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                inside |= {(module, n.module) for n in ast.walk(fn) if isinstance(n, ast.ImportFrom) and n.module
                           and n.module.split(".")[0] == "compass"}
    assert inside <= DEFERRED, f"imports inside functions: {sorted(inside - DEFERRED)}"


def test_no_import_cycles() -> None:
    # `from compass.synth import scenes` imports the module compass.synth.scenes, not the package.
    trees = sources()
    graph: dict[str, set[str]] = {}
    for module, tree in trees.items():
        deps: set[str] = set()
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom) and n.module and n.module.split(".")[0] == "compass":
                subs = {f"{n.module}.{a.name}" for a in n.names} & set(trees)
                deps |= subs if len(subs) == len(n.names) else {n.module} | subs
        graph[module] = deps - {module}
    graph.pop("compass", None)  # the facade (its deferred re-exports are DEFERRED above)
    seen: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles: list[str] = []

    def visit(m: str, path: list[str]) -> None:
        seen[m] = 1
        for d in sorted(graph.get(m, ())):
            if seen.get(d) == 1:
                cycles.append(" -> ".join([*path[path.index(d):], d]))
            elif d not in seen:
                visit(d, [*path, d])
        seen[m] = 2

    for m in sorted(graph):
        if m not in seen:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_pretraining_and_fine_tuning_stay_apart() -> None:
    crossing = [f"{m} imports {d}" for m, deps in imports().items() for d in sorted(deps)
                for a, b in APART if m.startswith(a) and d.startswith(b)]
    assert not crossing, "\n".join(crossing)


def test_the_layer_map_knows_every_module() -> None:
    for module in imports():
        layer(module)


@pytest.mark.parametrize("module", ["compass.config", "compass.data.settings", "compass.tasks"])
def test_importing_settings_loads_neither_the_extension_nor_torch(module: str) -> None:
    code = (f"import sys, {module}; "
            "print(sorted(m for m in ('compass._loader', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"importing {module} loaded {out.strip()}"
