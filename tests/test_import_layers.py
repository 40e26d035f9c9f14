"""The package's imports go one way: no import circle, and no module imports one of a higher layer.

The imports are read with ``ast`` from every file of ``src/glissando`` (module level and inside
functions alike: a deferred import is still a dependency). :data:`LAYERS` is the one definition
of the layer order (docs/internals.md, "Layers"); a module may import its own layer's modules and
any lower layer's, and the modules of one layer must not import each other in a circle.

The package root ``glissando/__init__.py`` is left out: it holds ``__version__`` (read by
``glissando.errors``) and resolves ``glissando.Predictor`` on first use, so it is a facade above
every layer that every layer may read the version from.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
ROOT_PACKAGE = "glissando"

#: The layers, lowest first: (name, the modules in it, as dotted names or package prefixes).
#: Within the evaluation the steps are layered too: the protocols use the records, never the
#: reverse.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "foundation",
        (
            "glissando.errors",
            "glissando.categories",
            "glissando.devices",
            "glissando.outputs",
            "glissando.io_pickle",
        ),
    ),
    ("ops", ("glissando.ops",)),
    ("geometry", ("glissando.geometry",)),
    ("data", ("glissando.data", "glissando.synth")),
    (
        "model",
        (
            "glissando.model",
            "glissando.losses",
            "glissando.metrics",
            "glissando.weights",
            "glissando.export",
        ),
    ),
    (
        "inference",
        (
            "glissando.predict",
            "glissando.predict_inputs",
            "glissando.predict_io",
            "glissando.predict_camera",
            "glissando.predict_masks",
            "glissando.viz",
            "glissando.pages",
        ),
    ),
    ("training", ("glissando.train",)),
    ("evaluation: inference", ("glissando.evaluation.inference",)),
    ("evaluation: records", ("glissando.evaluation.records",)),
    (
        "evaluation: results pickles",
        ("glissando.evaluation.nocs_map", "glissando.evaluation.results"),
    ),
    (
        "evaluation: protocols",
        (
            "glissando.evaluation.baseline",
            "glissando.evaluation.pix3d",
            "glissando.evaluation.detections",
            "glissando.evaluation.occlusion",
            "glissando.evaluation.ground_truth_masks",
        ),
    ),
    (
        "evaluation: report",
        (
            "glissando.evaluation.figures",
            "glissando.evaluation.report",
            "glissando.evaluation.pages",
        ),
    ),
    ("evaluation: run", ("glissando.evaluation.run", "glissando.evaluation", "glissando.evaluate")),
    (
        "applications",
        (
            "glissando.demo",
            "glissando.reproduce",
            "glissando.app",
            "glissando.commands",
            "glissando.cli",
            "glissando.__main__",
        ),
    ),
)


def package_modules() -> dict[str, Path]:
    """``{dotted module name: file}`` of every module under ``src/glissando`` (a package is
    named by its ``__init__.py``)."""
    modules = {}
    for path in sorted((SRC / ROOT_PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def imported_modules(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that ``path`` imports: ``from P import name`` counts as ``P.name``
    when that is a module, else as ``P``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name in modules)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in modules:
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                found.add(child if child in modules else node.module)
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            raise AssertionError(f"{path}: relative import; the package imports absolutely")
    return found


def import_graph() -> dict[str, set[str]]:
    """``{module: the package modules it imports}``, the package root left out."""
    modules = package_modules()
    return {
        name: imported_modules(path, modules) - {name, ROOT_PACKAGE}
        for name, path in modules.items()
        if name != ROOT_PACKAGE
    }


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of the longest prefix naming ``module``."""
    best, best_length = None, -1
    for index, (_, members) in enumerate(LAYERS):
        for member in members:
            if (module == member or module.startswith(member + ".")) and len(member) > best_length:
                best, best_length = index, len(member)
    if best is None:
        raise AssertionError(f"{module}: in no layer; add it to LAYERS in {__file__}")
    return best


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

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
                circles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return circles


def test_every_module_has_a_layer():
    for module in import_graph():
        layer_of(module)


def test_no_import_circle():
    assert import_circles(import_graph()) == []


def test_no_module_imports_a_higher_layer():
    upward = [
        f"{module} ({LAYERS[layer_of(module)][0]}) imports {other} ({LAYERS[layer_of(other)][0]})"
        for module, imports in sorted(import_graph().items())
        for other in sorted(imports)
        if layer_of(other) > layer_of(module)
    ]
    assert upward == []


def test_the_checks_see_a_circle_and_an_upward_import():
    """The walker finds what it must refuse (a guard against a check that passes vacuously)."""
    assert import_circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = import_graph()
    assert "glissando.evaluation.records" in graph["glissando.evaluation.ground_truth_masks"]
    assert layer_of("glissando.ops.emd") < layer_of("glissando.train.module")
    assert layer_of("glissando.evaluation.records") < layer_of("glissando.evaluation.detections")
