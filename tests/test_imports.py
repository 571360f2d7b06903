"""The package's import graph has no cycles, counting imports inside functions too (a cycle
broken by a lazy import is still a cycle: the modules cannot be understood apart)."""
import ast
import pathlib


def _modules(pkg_dir: pathlib.Path) -> dict[str, pathlib.Path]:
    out = {}
    for p in pkg_dir.rglob("*.py"):
        name = ".".join(p.relative_to(pkg_dir.parent).with_suffix("").parts)
        out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = p
    return out


def _imported(mod: str, path: pathlib.Path, node, mods) -> list[str]:
    """The package modules an import statement of ``mod`` names."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    if node.level:
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join(pkg + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    # "from pkg import name" imports the submodule pkg.name if there is one, else pkg
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]


def import_graph(pkg_dir: pathlib.Path) -> dict[str, set[str]]:
    """Edges ``m -> t`` for every import (at any depth) in module ``m`` of a module ``t`` of
    the package and of the packages above ``t`` (their ``__init__`` runs first), except
    ``m``'s own packages (already importing when ``m`` runs)."""
    mods = _modules(pkg_dir)
    graph = {m: set() for m in mods}
    for m, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for t in _imported(m, path, node, mods):
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                while t and t != pkg_dir.name:
                    if t != m and not m.startswith(t + "."):
                        graph[m].add(t)
                    t = t.rpartition(".")[0]
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_detection_finds_a_lazy_cycle():
    g = {"p.a": {"p.b"}, "p.b": {"p.a"}, "p.c": {"p.a"}}
    assert cycles(g) == [["p.a", "p.b"]]


def test_no_import_cycles():
    pkg = pathlib.Path(__file__).resolve().parent.parent / "cryptinfer"
    found = cycles(import_graph(pkg))
    assert found == [], f"import cycles: {found}"
