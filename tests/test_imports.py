"""gipipe's own import graph has a direction: no module imports, directly or through others, a
module that imports it back.

The graph is read from the source with `ast`, counting every import statement wherever it
sits: an import inside a function still closes a loop, it only hides it until the function
runs. Imports under ``if TYPE_CHECKING:`` never run and are left out. Edges follow grimp's
convention: ``from gipipe.scene import loader`` is an edge to ``gipipe.scene.loader`` (a
submodule), ``from gipipe.scene import load_stage`` one to ``gipipe.scene`` (a name in it).

An import inside a function is kept only where the module it imports loads, at import time, a
dependency that must not load earlier: Mitsuba and Dr.Jit (a variant must be set first, and
``import gipipe`` must never load them), moderngl (a GL context), Dask, Playwright, or the slow
optional ones (pyvista, matplotlib, scipy, pandas). Everything else sits at the top of its module.

Run as a script (``python tests/test_imports.py``) it prints the loops and how many
package-internal imports sit inside functions.
"""
from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "gipipe"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

# Loops known to remain, each a set of modules a strongly connected component may stay within
# (it may shrink as the loop is taken apart, never grow, and no other loop may appear). None
# remains: a new loop is broken by moving the shared piece down, not by listing it here.
KNOWN_LOOPS: list[frozenset[str]] = []

# Third-party packages a module may load only when it runs: what justifies an import inside a
# function (module doc).
DEFERRED = frozenset({"mitsuba", "drjit", "moderngl", "dask", "distributed", "playwright",
                      "pyvista", "matplotlib", "scipy", "pandas"})
MAX_FUNCTION_LEVEL = 50


@dataclass(frozen=True)
class Import:
    importer: str       # dotted module name without the package prefix, e.g. "scene.loader"
    imported: str
    in_function: bool
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts) or "__init__"


def _modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _short(dotted: str) -> str | None:
    """'gipipe.scene.loader' -> 'scene.loader'; 'gipipe' -> '__init__'; None outside gipipe."""
    if dotted == PACKAGE:
        return "__init__"
    if dotted.startswith(PACKAGE + "."):
        return dotted[len(PACKAGE) + 1:]
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
            or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _walk(node: ast.AST, in_function: bool):
    """Yield (import node, in_function) for every import under ``node``, skipping
    ``if TYPE_CHECKING:`` bodies."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for other in child.orelse:
                yield from _walk_one(other, in_function)
            continue
        yield from _walk_one(child, in_function)


def _walk_one(node: ast.AST, in_function: bool):
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        yield node, in_function
        return
    inside = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
    yield from _walk(node, inside)


def imports() -> list[Import]:
    """Every package-internal import in gipipe/, one per imported module per statement."""
    modules = _modules()
    found: list[Import] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node, in_function in _walk(tree, False):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                for alias in node.names:
                    short = _short(alias.name)
                    if short is not None:
                        targets.append(short)
            else:
                if node.level:
                    base_parts = ([PACKAGE] + (package.split(".") if package != "__init__"
                                               else []))
                    base_parts = base_parts[:len(base_parts) - (node.level - 1)]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                short = _short(base)
                if short is None:
                    continue
                for alias in node.names:
                    sub = alias.name if short == "__init__" else f"{short}.{alias.name}"
                    targets.append(sub if sub in modules else short)
            for target in dict.fromkeys(targets):
                if target != name:
                    found.append(Import(name, target, in_function, node.lineno))
    return found


def deferred_at_import() -> dict[str, set[str]]:
    """Module -> the `DEFERRED` packages that importing it loads: its own top-level imports,
    those of the gipipe modules it imports at the top, and those of their parent packages
    (importing ``a.b`` runs ``a/__init__``), transitively."""
    modules = _modules()
    direct: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, in_function in _walk(tree, False):
            if in_function:
                continue
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if not node.level else [])
            direct[name] |= {n.split(".")[0] for n in names} & DEFERRED
    edges: dict[str, set[str]] = {name: set() for name in modules}
    for edge in imports():
        if not edge.in_function:
            edges[edge.importer].add(edge.imported)
    for name in modules:   # the parent packages that importing ``name`` runs first
        parts = name.split(".")
        edges[name] |= {".".join(parts[:i]) for i in range(1, len(parts))} & set(modules)
        if name != "__init__":
            edges[name].add("__init__")
    loaded: dict[str, set[str]] = {}

    def visit(name: str, seen: frozenset) -> set[str]:
        if name in loaded:
            return loaded[name]
        found = set(direct[name])
        for other in edges[name] - seen:
            found |= visit(other, seen | {name})
        loaded[name] = found
        return found

    for name in modules:
        visit(name, frozenset())
    return loaded


def loops(edges: list[Import]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    graph: dict[str, set[str]] = {}
    for edge in edges:
        graph.setdefault(edge.importer, set()).add(edge.imported)
        graph.setdefault(edge.imported, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph[node]):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph) + 100))
    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def describe(component: list[str], edges: list[Import]) -> str:
    """One loop in words: its modules and, for each edge inside it, where the import sits."""
    members = set(component)
    paths = _modules()
    inside = sorted({(e.importer, e.imported, e.line, e.in_function) for e in edges
                     if e.importer in members and e.imported in members})
    lines = [f"{{{', '.join(component)}}}:"]
    lines += [f"    {a} -> {b}  ({paths[a].relative_to(ROOT.parent)}:{line}"
              f"{', inside a function' if fn else ''})" for a, b, line, fn in inside]
    return "\n".join(lines)


def test_the_graph_sees_gipipe():
    """A graph that found nothing would pass the loop test trivially: the package's top
    layers import the ones below them."""
    edges = imports()
    pairs = {(e.importer, e.imported) for e in edges}
    assert ("cli.app", "scoring.score") in pairs
    assert ("scene", "scene.loader") in pairs
    assert any(e.in_function for e in edges) or len(edges) > 100


def test_no_new_import_loop():
    edges = imports()
    new = [c for c in loops(edges) if not any(set(c) <= known for known in KNOWN_LOOPS)]
    assert not new, ("import loops among gipipe's modules (break each by moving the shared "
                     "piece down into the lower module or a new one, not by hiding the "
                     "import in a function):\n" + "\n".join(describe(c, edges) for c in new))


def test_imports_inside_functions_defer_a_heavy_dependency():
    """Every package-internal import inside a function imports a module that loads one of the
    `DEFERRED` packages; fewer than `MAX_FUNCTION_LEVEL` such imports remain."""
    loaded = deferred_at_import()
    inside = [e for e in imports() if e.in_function]
    paths = _modules()
    needless = [f"{paths[e.importer].relative_to(ROOT.parent)}:{e.line} imports {e.imported}"
                for e in inside if not loaded[e.imported]]
    assert not needless, ("imports inside functions of modules that load nothing heavy (move "
                          "them to the top of the module):\n  " + "\n  ".join(needless))
    assert len(inside) < MAX_FUNCTION_LEVEL, f"{len(inside)} package-internal imports in functions"


def test_the_heavy_finder_sees_mitsuba():
    """The finder on the package itself: the ray module loads Mitsuba, ``import gipipe`` loads
    none of the deferred packages."""
    loaded = deferred_at_import()
    assert "mitsuba" in loaded["backends.mitsuba.rays"]
    assert not loaded["__init__"]


def test_no_private_name_is_imported_across_modules():
    """A leading underscore means "this module only": what a module offers its siblings is a
    public name (docs/contributing.md). Checked for imports (``from gipipe.x import _name``);
    the package's own dunders (``__version__``) are public."""
    crossings = []
    for name, path in _modules().items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, _ in _walk(tree, False):
            if not isinstance(node, ast.ImportFrom):
                continue
            if not node.level and _short(node.module or "") is None:
                continue
            crossings += [f"{path.relative_to(ROOT.parent)}:{node.lineno} imports {alias.name}"
                          for alias in node.names
                          if alias.name.startswith("_") and not alias.name.endswith("__")]
    assert not crossings, "private names imported from another module:\n  " + "\n  ".join(
        crossings)


def test_loop_finder_finds_a_loop():
    """The finder itself, on a hand-made graph: a -> b -> c -> a is one loop, d -> a none."""
    edges = [Import("a", "b", False, 1), Import("b", "c", True, 1), Import("c", "a", False, 1),
             Import("d", "a", False, 1)]
    assert loops(edges) == [["a", "b", "c"]]


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGPIPE, signal.SIG_DFL)   # quiet under `| head`
    edges = imports()
    found = loops(edges)
    print(f"{len(edges)} package-internal imports, {sum(e.in_function for e in edges)} inside "
          f"functions; {len(found)} loops")
    for component in found:
        print(describe(component, edges))
