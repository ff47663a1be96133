"""The import direction of the README's Layout: no module imports one above it (imports inside functions
count too), so that the engine never depends on files, reports or the command line."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Each layer may import itself and the layers listed before it.
LAYERS = [
    ("base", ("calib.errors", "calib.units", "calib.frames", "calib.inputs")),
    ("robots", ("calib.robots",)),
    ("engine", ("identification",)),
    ("data", ("calib.tables", "calib.measurements", "calib.misreadings", "calib.importers", "calib.programs",
              "calib.rigid_body", "calib.result", "calib.pose_lists", "calib.fileio", "calib.iso",
              "calib.virtual_cell")),
    ("report", ("calib.report",)),
    ("workflows", ("calib.workflows",)),
    ("cli", ("calib.cli", "calib")),
]


def _layer(module: str) -> int:
    best = None
    for k, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (k, len(p))
    assert best is not None, f"{module} is in no layer of the README's Layout"
    return best[0]


def _modules():
    for folder in ("calib", "identification"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
            yield ".".join(parts), path


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


@pytest.mark.parametrize("module, path", list(_modules()), ids=[m for m, _ in _modules()])
def test_no_module_imports_a_layer_above_it(module, path):
    own = _layer(module)
    for name in _imports(path):
        if name.split(".")[0] not in ("calib", "identification"):
            continue
        if name == "calib" and module != "calib":
            continue  # `from calib import __version__`
        assert _layer(name) <= own, f"{module} ({LAYERS[own][0]}) imports {name} ({LAYERS[_layer(name)][0]})"
