"""The code stays ruff- and mypy-clean."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_is_clean():
    result = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--output-format", "concise", "."],
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy_is_clean():
    result = subprocess.run(
        [sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


def _module_ast(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), str(path))


def _declared_api(module: str) -> set[str] | None:
    """A module's `__all__`, or None for a package folder without code of its own."""
    base = ROOT / module.replace(".", "/")
    path = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
    for node in _module_ast(path).body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return set(ast.literal_eval(node.value)) if node.value is not None else set()
    return None


def test_every_module_declares_its_api_and_others_import_only_from_it():
    """Each module of the package says what it offers (`__all__`); the package and the
    benchmarks import only those names (or submodules) from each other, never a private one."""
    modules = sorted((ROOT / "capture_service").rglob("*.py"))
    names = {p: ".".join(p.relative_to(ROOT).with_suffix("").parts) for p in modules}
    undeclared = [
        str(p.relative_to(ROOT))
        for p in modules
        if p.name != "__main__.py" and _declared_api(names[p]) is None
    ]
    assert undeclared == [], f"modules without __all__: {undeclared}"
    wrong = []
    for path in [*modules, *sorted((ROOT / "benchmarks").glob("*.py"))]:
        for node in ast.walk(_module_ast(path)):
            if not (isinstance(node, ast.ImportFrom) and (node.module or "").startswith("capture_service")):  # fmt: skip
                continue
            assert node.module is not None
            api = _declared_api(node.module)
            for alias in node.names:
                name = alias.name
                submodule = (ROOT / node.module.replace(".", "/") / name).exists() or (
                    ROOT / node.module.replace(".", "/") / f"{name}.py"
                ).exists()
                if submodule:
                    continue
                dunder = name.startswith("__") and name.endswith("__")  # __version__
                if dunder:
                    continue
                if name.startswith("_") or (api is not None and name not in api):
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.module}.{name}")
    assert wrong == [], "imports of names a module does not offer:\n" + "\n".join(wrong)
