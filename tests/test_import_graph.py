"""The package's structure: no import cycles between its modules, no over-long functions.

Both tests read the source with :mod:`ast` (nothing is imported), so they cover every module of
``fdvla_gym``, including ones whose optional dependencies are not installed.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import fdvla_gym

PACKAGE = "fdvla_gym"
ROOT = Path(fdvla_gym.__file__).parent
MAX_FUNCTION_LINES = 80
LONG_MARK = "long:"

# Known offenders in code another engineer (helper A, issue 12: ``train.py`` -> ``train/``,
# ``agents/**``) is still refactoring: each entry names one pending item of A's and is removed
# when that item lands (the stale-entry tests below fail for an entry that is fixed). Nothing
# outside A's files may be listed. Both lists are empty: A's known offenders (train.train,
# VLAConfig.__post_init__, DP3Config._validate, vla.config <-> vla.backbone) are fixed.
PENDING_CYCLES: frozenset[frozenset[str]] = frozenset()
PENDING_LONG_FUNCTIONS: frozenset[str] = frozenset()


def _modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file (packages by their ``__init__``)."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def _resolve(module: str, target: str | None, level: int) -> str | None:
    """The absolute name of an import's module (``from .x import y``: ``level`` dots)."""
    if level == 0:
        return target
    base = module.split(".") if _is_package(module) else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _known(name: str | None) -> str | None:
    """``name`` or its closest enclosing package that is a module of ours (else ``None``)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str, tree: ast.Module) -> Iterator[tuple[str, ast.stmt, bool]]:
    """(imported module of ours, statement, at module level) for every import in ``tree``.

    ``from pkg import sub`` counts as importing ``pkg.sub`` when that is a module. Imports
    under ``if TYPE_CHECKING:`` are skipped (they never run).
    """
    top = set()
    for node in tree.body:
        top.add(id(node))
        if isinstance(node, (ast.If, ast.Try)):  # a guarded import still runs at import time
            if not (isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)):
                top.update(id(n) for n in ast.walk(node))
    skipped = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for n in ast.walk(node)
    }
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (name := _known(alias.name)) and name.startswith(PACKAGE):
                    yield name, node, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node.module, node.level)
            if not base or not (base == PACKAGE or base.startswith(PACKAGE + ".")):
                continue
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                name = sub if sub in MODULES else _known(base)
                if name:
                    yield name, node, id(node) in top


def _graph(module_level_only: bool) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for target, _, at_top in _imports(module, tree):
            if target != module and (at_top or not module_level_only):
                graph[module].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a path ``a -> b -> ... -> a``) per strongly connected component."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_path_through(graph, comp) for comp in components]


def _path_through(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """A shortest cycle from the component's first module back to itself (breadth first)."""
    start, members = comp[0], set(comp)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    return [*paths[v], start]
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    nxt.append(w)
        frontier = nxt
    return comp  # pragma: no cover - a strongly connected component always has a cycle


def _report(cycles: list[list[str]]) -> str:
    return "import cycles:\n" + "\n".join("  " + " -> ".join(c) for c in cycles)


def test_no_module_level_import_cycle() -> None:
    cycles = [c for c in _cycles(_graph(module_level_only=True))
              if frozenset(c) not in PENDING_CYCLES]  # fmt: skip
    assert not cycles, _report(cycles)


def test_no_import_cycle_through_function_level_imports() -> None:
    """Deferred (function-level) imports may not close a cycle either: a cycle there is a
    layering error that only shows at run time (e.g. a module importing a caller's helpers)."""
    cycles = [c for c in _cycles(_graph(module_level_only=False))
              if frozenset(c) not in PENDING_CYCLES]  # fmt: skip
    assert not cycles, _report(cycles)


def test_the_graph_sees_relative_and_submodule_imports() -> None:
    tree = ast.parse("from . import spec\nfrom .envs import registration\nimport fdvla_gym.rollout")
    found = {name for name, _, _ in _imports("fdvla_gym.cli", tree)}
    assert found == {"fdvla_gym.spec", "fdvla_gym.envs.registration", "fdvla_gym.rollout"}
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c", "a"]]


def _functions(tree: ast.Module) -> Iterator[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef]]:
    def walk(node: ast.AST, prefix: str) -> Iterator:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{prefix}{child.name}", child
                yield from walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                yield from walk(child, f"{prefix}{child.name}.")
            else:
                yield from walk(child, prefix)

    yield from walk(tree, "")


def _has_reason(lines: list[str], node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """A ``# long: <reason>`` comment on the line before the ``def`` (above its decorators), or
    in the function's head: from the ``def`` line to its first body line."""
    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
    candidates = [lines[first - 2] if first >= 2 else ""]
    candidates += lines[node.lineno - 1 : node.body[0].lineno]
    return any("#" in c and LONG_MARK in c.split("#", 1)[1] for c in candidates)


def test_no_function_over_80_lines_without_a_reason() -> None:
    offenders = []
    for module, path in MODULES.items():
        source = path.read_text()
        lines = source.splitlines()
        for name, node in _functions(ast.parse(source)):
            length = node.end_lineno - node.lineno + 1
            key = f"{module}:{name}"
            if length > MAX_FUNCTION_LINES and not _has_reason(lines, node):
                if key not in PENDING_LONG_FUNCTIONS:
                    offenders.append(f"{key} ({path}:{node.lineno}, {length} lines)")
    assert not offenders, (
        f"functions over {MAX_FUNCTION_LINES} lines without a '# {LONG_MARK} <reason>' comment "
        "on the line before the def or on its first body line:\n  " + "\n  ".join(offenders)
    )


def test_the_pending_cycles_are_still_cycles() -> None:
    """An allow-list entry whose cycle is gone must be removed."""
    found = {frozenset(c) for c in _cycles(_graph(module_level_only=False))}
    stale = sorted(sorted(c) for c in PENDING_CYCLES if c not in found)
    assert not stale, f"remove these from PENDING_CYCLES (fixed): {stale}"


def test_the_pending_allow_list_names_real_functions() -> None:
    """An allow-list entry whose function is gone (or short now) must be removed."""
    present = {}
    for module, path in MODULES.items():
        for name, node in _functions(ast.parse(path.read_text())):
            present[f"{module}:{name}"] = node.end_lineno - node.lineno + 1
    stale = sorted(k for k in PENDING_LONG_FUNCTIONS if present.get(k, 0) <= MAX_FUNCTION_LINES)
    assert not stale, f"remove these from PENDING_LONG_FUNCTIONS (fixed or gone): {stale}"


def test_a_long_comment_is_the_only_excuse() -> None:
    body = "".join(f"    x{i} = {i}\n" for i in range(90))
    for source, excused in [
        ("def f():\n" + body, False),
        ("# long: a table of ninety constants\ndef f():\n" + body, True),
        ("def f():  # long: on the def line\n" + body, True),
        ("def f():\n" + body[:-1] + "  # long: at the end is too late\n", False),
        ("def f():\n    # long: a table of ninety constants\n" + body, True),
        (
            "@staticmethod\n# long: under the decorator is not before the def\ndef f():\n" + body,
            False,
        ),
    ]:
        tree = ast.parse(source)
        (_, node), *_ = _functions(tree)
        assert _has_reason(source.splitlines(), node) is excused, source.splitlines()[:2]
