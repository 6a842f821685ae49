"""Structure rules that a reorder or a new import would break silently: at most 10 positional
parameters per function, no import circles, compiled callees in the entry point's own package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_POSITIONAL = 10

#: Files still allowed more positional parameters (being rewritten elsewhere; empty this list once
#: they follow the rule). chained_env/ is checked without exceptions.
POSITIONAL_EXEMPT: list[str] = []  # (files allowed more than MAX_POSITIONAL; none since issue 16)


def _functions(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            yield getattr(node, "name", "<lambda>"), node.lineno, len(a.posonlyargs) + len(a.args) + (a.vararg is not None)


@pytest.mark.parametrize("package", ["chained_env", "baselines"])
def test_no_function_takes_more_than_ten_positional_parameters(package):
    """Keyword-only arguments and records instead: a reordered call is then a TypeError, not a silent
    wrong answer. (``self``/``cls`` count; ``*args`` counts as one.)"""
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in POSITIONAL_EXEMPT:
            continue
        for name, line, count in _functions(path):
            if count > MAX_POSITIONAL:
                bad.append(f"{rel}:{line} {name}() takes {count} positional parameters")
    assert not bad, "\n".join(bad)


def test_the_positional_check_can_fail(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f(a, b, c, d, e, f, g, h, i, j, k):\n    pass\ndef g(a, *, b, c, d, e, f, g, h, i, j, k):\n    pass\n")
    assert [(n, c) for n, _, c in _functions(f)] == [("f", 11), ("g", 1)]


def _imports(package: str) -> dict[str, set[str]]:
    """Module -> the modules of ``package`` it imports at module level or in functions."""
    graph = {}
    for path in sorted((ROOT / package).glob("*.py")):
        mod = f"{package}.{path.stem}" if path.stem != "__init__" else package
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package if node.level == 1 else None
                    target = f"{base}.{node.module}" if node.module else base
                    names = [f"{package}.{a.name}" for a in node.names] if not node.module else []
                    deps.update([target, *names])
                elif node.module and node.module.startswith(package):
                    deps.add(node.module)
                    deps.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith(package + "."))
        graph[mod] = {d for d in deps if d in {f"{package}.{p.stem}" for p in (ROOT / package).glob("*.py")} and d != mod}
    return graph


def test_no_import_circles_in_chained_env():
    graph = _imports("chained_env")
    graph.pop("chained_env", None)  # the package's __init__ re-exports; modules never import it
    for deps in graph.values():
        deps.discard("chained_env")
    seen, stack, cycles = set(), [], []

    def visit(m):
        if m in stack:
            cycles.append(stack[stack.index(m):] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            visit(d)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    assert not cycles, cycles


def test_baselines_use_only_the_public_jit_module():
    """Baselines compile through the public chained_env.jit: no private modules of chained_env
    (``_fused``, ``_rng``), and no private name of any of its modules."""
    bad = []
    for path in sorted((ROOT / "baselines").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("chained_env"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                if private or any(part.startswith("_") for part in node.module.split(".")):
                    bad.append(f"{path.name}: from {node.module} import {private or '...'}")
    assert not bad, bad
