"""The layering of docs/architecture.md, checked on the source: who may import whom, no cycles, a light top level."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "depthguided_torch"

#: layer -> the layers its modules may import (besides their own). Keep in step with docs/architecture.md.
ALLOWED = {
    "core": set(),
    "depth": {"core"},
    "matching": {"core", "depth"},
    "batch": {"core"},
    "viz": {"core"},
    "allocator": {"core"},
    "sfm": {"core", "depth", "matching", "batch"},
    "distributed": {"core", "depth", "matching", "batch", "sfm"},
    "api": {"core", "depth", "matching", "sfm", "allocator"},  # depthguided_torch/__init__.py
    "evaluation": {"api", "core", "depth", "matching", "batch", "viz", "sfm"},
    "cli": {"api", "core", "depth", "matching", "batch", "viz", "evaluation", "sfm", "distributed", "allocator"},
}
LIBRARY = {"core", "depth", "matching", "batch", "viz", "sfm", "distributed", "api", "allocator"}


def _module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> str:
    parts = module.split(".")
    return "api" if len(parts) == 1 else parts[1]


def _from_imports(path: Path, root: Path = PACKAGE):
    """``(node, module)`` for every ``from ... import`` of the package in ``path`` (relative ones
    resolved), and the file's parsed tree."""
    module = _module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "depthguided_torch":
                found.append((node, target))
    return found, tree


def _imports(path: Path, root: Path = PACKAGE):
    """(imported module, line, at module level) for every import of the package in ``path``."""
    from_imports, tree = _from_imports(path, root)
    top_level = {id(node) for node in tree.body}
    for node, target in from_imports:
        for alias in node.names:  # `from .pkg import x`: x may be a module
            candidate = f"{target}.{alias.name}"
            found = (root.parent / candidate.replace(".", "/")).with_suffix(".py").exists() or \
                (root.parent / candidate.replace(".", "/") / "__init__.py").exists()
            yield (candidate if found else target), node.lineno, id(node) in top_level
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "depthguided_torch":
                    yield alias.name, node.lineno, id(node) in top_level


def _sources(root: Path = PACKAGE):
    return sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)


def _violations(root: Path = PACKAGE):
    broken = []
    for path in _sources(root):
        here = _layer(_module_name(path, root))
        for target, line, _ in _imports(path, root):
            there = _layer(target)
            if there != here and there not in ALLOWED[here]:
                broken.append(f"{path.relative_to(root.parent)}:{line} ({here}) imports {target} ({there})")
    return broken


def test_every_module_belongs_to_a_known_layer():
    layers = {_layer(_module_name(p)) for p in _sources()}
    assert layers <= set(ALLOWED), f"modules outside the documented layers: {sorted(layers - set(ALLOWED))}"


def test_layers_import_only_what_they_may():
    broken = _violations()
    assert not broken, "import rule of docs/architecture.md broken:\n" + "\n".join(broken)


def test_the_library_never_imports_the_harness_or_the_cli():
    for path in _sources():
        if _layer(_module_name(path)) in LIBRARY:
            for target, line, _ in _imports(path):
                assert _layer(target) not in ("evaluation", "cli"), f"{path}:{line} imports {target}"


def test_no_import_cycles_between_modules():
    graph = {}
    for path in _sources():
        deps = set()
        for target, _, top in _imports(path):
            if top and target != _module_name(path):
                deps.add(target)
        graph[_module_name(path)] = deps
    # a package's __init__ runs when any of its modules is imported: depend on the parents too
    for module in list(graph):
        for dep in list(graph[module]):
            parts = dep.split(".")
            for i in range(1, len(parts)):
                parent = ".".join(parts[:i])
                if parent in graph and not module.startswith(parent + ".") and parent != module:
                    graph[module].add(parent)
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(dep):] + [dep]))
            if dep not in state:
                visit(dep, stack + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_import_is_light():
    """``import depthguided_torch`` loads torch, numpy and the library, never OpenCV, scikit-learn,
    matplotlib, kornia, SciPy, pycolmap, h5py, Ray or the harness."""
    code = ("import sys, depthguided_torch; "
            "heavy = ['cv2', 'sklearn', 'matplotlib', 'kornia', 'scipy', 'onnx', 'PIL', 'pycolmap', 'h5py', 'ray', "
            "'depthguided_torch.evaluation', 'depthguided_torch.cli']; "
            "print(','.join(m for m in heavy if m in sys.modules))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONSTARTUP"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env,
                         cwd=str(PACKAGE.parent))
    assert out.stdout.strip() == "", f"import depthguided_torch loaded {out.stdout.strip()}"


def test_the_rule_checker_sees_violations(tmp_path):
    """The checker itself can fail: in a copy of the layout, core importing the harness (relative and
    absolute) and depth importing matching are reported; allowed imports are not."""
    root = tmp_path / "depthguided_torch"
    for sub in ("core", "depth", "matching", "evaluation"):
        (root / sub).mkdir(parents=True)
        (root / sub / "__init__.py").write_text("")
    (root / "__init__.py").write_text("from .core import filter\n")
    (root / "core" / "filter.py").write_text("from ..evaluation import metrics\nimport depthguided_torch.evaluation.peers\n")
    (root / "depth" / "sources.py").write_text("def f():\n    from ..matching.features import x\n    from ..core import check\n")
    (root / "evaluation" / "metrics.py").write_text("from ..core.filter import run\n")
    broken = _violations(root)
    assert len(broken) == 3, broken
    assert any("core/filter.py:1" in b and "depthguided_torch.evaluation.metrics" in b for b in broken)
    assert any("core/filter.py:2" in b and "depthguided_torch.evaluation.peers" in b for b in broken)
    assert any("depth/sources.py:2" in b and "depthguided_torch.matching.features" in b for b in broken)


def _private_imports(root: Path = PACKAGE):
    """``path:line imports module.name`` for every import of another module's private name (one
    with a leading underscore) in the package under ``root``, module level or inside a function."""
    found = []
    for path in _sources(root):
        for node, target in _from_imports(path, root)[0]:
            found += [f"{path.relative_to(root.parent)}:{node.lineno} imports {target}.{a.name}"
                      for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    return found


def test_modules_use_each_others_public_names_only():
    """What one module takes from another is that module's public (non-underscore) names: a shared
    helper is named as such where it is defined, so its callers are visible and a private name can
    change without looking elsewhere (``__all__`` still lists only the user-facing API)."""
    assert _private_imports() == []


def test_the_private_import_checker_sees_violations(tmp_path):
    root = tmp_path / "depthguided_torch"
    (root / "core").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "core" / "__init__.py").write_text("")
    (root / "core" / "a.py").write_text("def _helper():\n    pass\n\n\ndef helper():\n    pass\n")
    (root / "core" / "b.py").write_text("from .a import _helper, helper\n\n\ndef f():\n    from depthguided_torch.core.a import _helper\n")
    assert _private_imports(root) == ["depthguided_torch/core/b.py:1 imports depthguided_torch.core.a._helper",
                                      "depthguided_torch/core/b.py:5 imports depthguided_torch.core.a._helper"]
