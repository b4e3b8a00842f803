"""The layout's rules, checked on the source: imports run one way, functions stay short,
no private name crosses a module, the public API is typed, old import paths still work.

Each check parses the package with :mod:`ast`; none imports a module to inspect it, so a
broken module fails its own tests, not these.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import lac_casadi
from lac_casadi._legacy import MOVED

PACKAGE = Path(lac_casadi.__file__).resolve().parent

# The pipeline, left to right (DESIGN.md). A module may import from its own folder and from
# folders of a lower rank, never from a higher one. The package's __init__ re-exports the API
# and is exempt.
RANK = {
    "errors": 0,
    "geometry": 0,
    "toml_io": 0,
    "paths": 0,
    "_legacy": 0,
    "robots": 1,
    "symbolic": 2,
    "nlp": 3,
    "codegen": 4,
    "control": 5,
    "sim": 6,
    "tasks": 7,
    "viz": 8,
    "experiments": 9,
    "ros": 9,
    "cli": 10,
}
MAX_FUNCTION_LINES = 100


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, names, line) for every import that runs (TYPE_CHECKING blocks excluded)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, list[str], int]] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.ImportFrom):
                if child.level:
                    base = name.split(".")
                    if not is_pkg:
                        base = base[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    mod = ".".join(base + ([child.module] if child.module else []))
                else:
                    mod = child.module or ""
                names = [a.name for a in child.names]
                if mod.startswith("lac_casadi"):
                    # `from pkg import submodule` imports the submodule
                    subs = [f"{mod}.{n}" for n in names if f"{mod}.{n}" in MODULES]
                    found.extend((s, [], child.lineno) for s in subs)
                    found.append((mod, [n for n in names if f"{mod}.{n}" not in MODULES], child.lineno))
            elif isinstance(child, ast.Import):
                found.extend((a.name, [], child.lineno) for a in child.names if a.name.startswith("lac_casadi"))
            visit(child)

    visit(tree)
    return found


def _folder(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_every_folder_has_a_rank():
    folders = {_folder(m) for m in MODULES if m != "lac_casadi"}
    assert folders <= set(RANK), f"folders without a place in the pipeline: {sorted(folders - set(RANK))}"


def test_imports_follow_the_pipeline():
    wrong = []
    for name, imports in GRAPH.items():
        if name == "lac_casadi":
            continue
        here = RANK[_folder(name)]
        for target, _, line in imports:
            if target == "lac_casadi" or _folder(target) == _folder(name):
                continue
            if RANK[_folder(target)] > here:
                wrong.append(f"{MODULES[name].relative_to(PACKAGE.parent)}:{line} imports {target}")
    assert not wrong, "imports against the pipeline's direction:\n" + "\n".join(wrong)


def test_no_import_cycles():
    edges = {
        name: {t for t, _, _ in imports if t in MODULES and t != name and not name.startswith(t + ".")}
        for name, imports in GRAPH.items()
    }
    # a package's __init__ re-exports its modules; an edge into it counts as an edge into each
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def dfs(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                dfs(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            dfs(node)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_private_names_cross_modules():
    wrong = []
    for name, imports in GRAPH.items():
        for target, names, line in imports:
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    wrong.append(f"{MODULES[name].relative_to(PACKAGE.parent)}:{line} imports {target}.{n}")
    assert not wrong, "private names imported from another module:\n" + "\n".join(wrong)


def _functions(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def test_no_function_over_100_lines():
    long = []
    for path in MODULES.values():
        for fn in _functions(ast.parse(path.read_text(encoding="utf-8"))):
            n = fn.end_lineno - fn.lineno + 1
            if n > MAX_FUNCTION_LINES:
                long.append(f"{path.relative_to(PACKAGE.parent)}:{fn.lineno} {fn.name} ({n} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)


def _public_functions():
    for path in MODULES.values():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        exported: set[str] = set()
        for node in tree.body:
            targets = node.targets if isinstance(node, ast.Assign) else []
            if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
                exported = {e.value for e in node.value.elts if isinstance(e, ast.Constant)}
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name in exported:
                yield path, node
            elif isinstance(node, ast.ClassDef) and node.name in exported:
                for item in node.body:
                    if isinstance(item, ast.FunctionDef) and (not item.name.startswith("_") or item.name == "__init__"):
                        yield path, item


def test_public_api_is_typed():
    untyped = []
    for path, fn in _public_functions():
        args = fn.args.posonlyargs + fn.args.args + fn.args.kwonlyargs
        args = [a for a in args if a.arg not in ("self", "cls")]
        args += [a for a in (fn.args.vararg, fn.args.kwarg) if a is not None]
        missing = [a.arg for a in args if a.annotation is None]
        if fn.returns is None and fn.name != "__init__":
            missing.append("return")
        if missing:
            untyped.append(f"{path.relative_to(PACKAGE.parent)}:{fn.lineno} {fn.name}: {', '.join(missing)}")
    assert not untyped, "public functions without type hints:\n" + "\n".join(untyped)


def test_typed_marker_ships():
    assert (PACKAGE / "py.typed").is_file()


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_import_paths_reexport(old):
    assert importlib.import_module(old) is importlib.import_module(MOVED[old])


def test_readme_is_read_in_five_minutes():
    """The README is the newcomer's page (at most 300 lines); the rest lives in docs/."""
    readme = PACKAGE.parent / "README.md"
    lines = readme.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines; move detail into docs/"
    for page in ("architecture", "robots", "nlp", "codegen", "runtime", "experiments", "performance"):
        assert f"docs/{page}.md" in readme.read_text(encoding="utf-8"), f"the README links docs/{page}.md"
        assert (PACKAGE.parent / "docs" / f"{page}.md").is_file()
