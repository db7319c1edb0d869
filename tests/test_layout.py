"""Imports flow one way: recipes -> {envs, demos} -> torchrl_demo -> torchrl/tensordict."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"recipes", "envs", "demos", "tests", "bench"}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_library_never_imports_top_level_folders():
    files = sorted((ROOT / "torchrl_demo").rglob("*.py"))
    assert files
    bad = {str(f.relative_to(ROOT)): imported_roots(f) & FORBIDDEN for f in files}
    assert not {k: v for k, v in bad.items() if v}


def test_public_api_is_declared():
    import importlib

    for name in [
        "torchrl_demo.collectors",
        "torchrl_demo.data",
        "torchrl_demo.envs",
        "torchrl_demo.modules",
        "torchrl_demo.objectives",
        "torchrl_demo.record",
        "torchrl_demo.testing",
        "torchrl_demo.trainers",
    ]:
        module = importlib.import_module(name)
        assert module.__all__, name
        for symbol in module.__all__:
            assert hasattr(module, symbol), f"{name}.{symbol}"
