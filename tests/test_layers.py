"""The house: each package imports only from the layers below it, and no import hides inside a function.

Layers, lowest first: ``files`` (the atomic write) and ``stop`` (signals), ``game`` (the exact model),
``inference``, ``envs`` (TorchRL layers, which feed the inference modules), ``policies``, ``training``
(AdaptDQN's trainer), ``evaluation``, then the app: ``run`` (a run's context and outputs), ``algos`` (the
training phase of each algorithm), ``report`` and ``theory`` (the paper's theorems on the game), and
``bench`` on top.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "rp_torchrl"
LAYERS = {"files": -1, "stop": -1, "game": 0, "inference": 1, "envs": 2, "policies": 3, "training": 4, "evaluation": 5,
          "run": 6, "algos": 7, "report": 7, "theory": 7, "cli": 7, "bench": 8}
MODULES = sorted(p for p in PACKAGE.rglob("*.py"))


def _layer_of(path: Path) -> str:
    part = path.relative_to(PACKAGE).parts[0]
    return part[:-3] if part.endswith(".py") else part


def _imported_layers(path: Path) -> list[tuple[int, str]]:
    """(line, layer) of every import of another part of rp_torchrl in the module."""
    tree = ast.parse(path.read_text())
    here = path.relative_to(PACKAGE).parts[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = here[: len(here) - node.level + 1] if node.level > 1 else here
            target = (*base, *(node.module or "").split("."))
            target = [t for t in target if t]
            if not target:  # "from . import x": the names are the modules
                target = [node.names[0].name]
            out.append((node.lineno, target[0][:-3] if target[0].endswith(".py") else target[0]))
        elif isinstance(node, (ast.Import, ast.ImportFrom)) and not getattr(node, "level", 0):
            names = [node.module] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
            for name in names:
                if name and name.startswith("rp_torchrl."):
                    out.append((node.lineno, name.split(".")[1]))
    return out


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_only_point_down(path):
    layer = _layer_of(path)
    if layer == "__init__":
        return
    bad = [(line, target) for line, target in _imported_layers(path)
           if target in LAYERS and target != layer and LAYERS[target] >= LAYERS[layer]]
    assert not bad, f"{path.relative_to(PACKAGE)} ({layer}) imports from layers not below it: {bad}"


@pytest.mark.parametrize("path", [p for p in MODULES if _layer_of(p) != "bench"],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_import_hides_inside_a_function(path):
    """A deferred import of the project's own code is how a cycle hides; there are none (bench sections,
    which import whole areas on demand, excepted)."""
    tree = ast.parse(path.read_text())
    hidden = [node.lineno for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
              for node in ast.walk(fn) if isinstance(node, ast.ImportFrom) and node.level]
    assert not hidden, f"{path.relative_to(PACKAGE)}: imports of the project inside functions at lines {hidden}"
