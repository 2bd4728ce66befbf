"""The package's layering: no import cycles, dependencies point one way (ARCHITECTURE.md).

The independent truth here is the source itself: every ``import`` statement
of every module under ``python/softpcc`` is parsed with :mod:`ast` (module
level and inside functions alike), without importing anything.
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "python" / "softpcc"

# lower layers first; a module may import only from its own layer or below
LAYERS = [
    {"softpcc", "softpcc.errors", "softpcc.paths", "softpcc.interrupt", "softpcc.native", "softpcc.outputs",
     "softpcc.csource"},
    {"softpcc.model"},
    {"softpcc.scenario", "softpcc.ik", "softpcc.fmi"},
    {"softpcc.loop"},
    {"softpcc.export", "softpcc.design"},
    {"softpcc.bench", "softpcc.cli"},
]


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[str, bool]]:
    """``(imported softpcc module, at module level)`` for each import in a file."""
    tree = ast.parse(path.read_text(), str(path))
    name = module_name(path)
    is_pkg = path.name == "__init__.py"
    top = set(id(n) for n in tree.body)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[:len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # "from softpcc.model import dynamics" imports softpcc.model.dynamics
            mods = [f"{mod}.{a.name}" if (PKG.parent / f"{mod}.{a.name}".replace(".", "/")).with_suffix(".py").exists()
                    or (PKG.parent / f"{mod}.{a.name}".replace(".", "/")).is_dir() else mod
                    for a in node.names]
        else:
            continue
        for m in mods:
            if m == "softpcc" or m.startswith("softpcc."):
                out.append((m, id(node) in top))
    return out


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in PKG.rglob("*.py")}


def layer_of(mod: str) -> int:
    best = None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if mod == prefix or mod.startswith(prefix + "."):
                if best is None or len(prefix) > best[1]:
                    best = (i, len(prefix))
    assert best is not None, f"{mod} belongs to no layer of tests/test_architecture.py"
    return best[0]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    colour, stack = {}, []

    def visit(u):
        colour[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if colour.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if colour.get(v) is None:
                c = visit(v)
                if c:
                    return c
        stack.pop()
        colour[u] = 2
        return None

    for u in sorted(graph):
        if colour.get(u) is None:
            c = visit(u)
            if c:
                return c
    return None


def import_graph(module_level_only: bool) -> dict[str, set[str]]:
    mods = all_modules()
    g = {}
    for name, path in mods.items():
        deps = set()
        for m, top in imports_of(path):
            if module_level_only and not top:
                continue
            # a package import resolves to its __init__; "softpcc" itself is the root
            while m not in mods and "." in m:
                m = m.rsplit(".", 1)[0]
            if m != name and m in mods and m != "softpcc":
                deps.add(m)
        g[name] = deps
    return g


def test_no_import_cycle_between_modules():
    cycle = find_cycle(import_graph(module_level_only=False))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_every_import_points_down_the_layers():
    bad = []
    for name, deps in import_graph(module_level_only=False).items():
        for d in deps:
            # a package's __init__ re-exports its own rooms
            if name != d.rsplit(".", 1)[0] and layer_of(d) > layer_of(name):
                bad.append(f"{name} (layer {layer_of(name)}) imports {d} (layer {layer_of(d)})")
    assert not bad, "\n".join(bad)


def test_the_checker_finds_a_planted_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert find_cycle(g) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("layer", range(len(LAYERS)))
def test_every_layer_has_modules(layer):
    assert any(layer_of(m) == layer for m in all_modules())


def test_no_name_is_used_that_is_never_defined():
    """pyflakes' undefined names over the package: a missing import fails here, not in a user's run.

    (A ``from softpcc import interrupt`` left out of ``design/study/run.py``
    broke every serial study while the module imported cleanly.)
    """
    from pyflakes.api import checkPath
    from pyflakes.reporter import Reporter
    import io

    out = io.StringIO()
    for path in sorted(PKG.rglob("*.py")):
        checkPath(str(path), Reporter(out, out))
    undefined = [line for line in out.getvalue().splitlines() if "undefined name" in line]
    assert not undefined, "\n".join(undefined)
