"""The house's rules (issue 28), read from the source: no import circle
between Tiepoint's modules, no private name taken across modules, no
function over 100 lines, a thin command line."""

import ast
from pathlib import Path

import tiepoint

ROOT = Path(tiepoint.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _target(mod: str, path: Path, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    base = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _graph():
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and (t := _target(m, p, node)) and t.startswith("tiepoint"):
                for a in node.names:
                    edges[m].add(f"{t}.{a.name}" if f"{t}.{a.name}" in mods else t)
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        private.append(f"{m} imports {a.name} from {t}")
            elif isinstance(node, ast.Import):
                edges[m] |= {a.name for a in node.names if a.name in mods}
    return mods, edges, private


def test_no_import_circle():
    """Every import, at module level or in a function, points one way:
    Tarjan's strongly connected components of the import graph are single
    modules."""
    _, edges, _ = _graph()
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v] - {v}:
            if w not in edges:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert circles == []


def test_no_private_name_is_imported_across_modules():
    assert _graph()[2] == []


def test_no_function_over_100_lines():
    long = []
    for m, p in _modules().items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 100:
                long.append(f"{m}.{node.name}: {node.end_lineno - node.lineno + 1} lines")
    assert long == []


def test_the_command_line_only_parses():
    """The command line imports the library, never the other way round."""
    mods, edges, _ = _graph()
    up = [f"{m} imports {t}" for m, ts in edges.items() if not m.startswith(("tiepoint.cli", "tiepoint.__main__"))
          for t in ts if t.startswith("tiepoint.cli")]
    assert up == []


def test_the_command_line_is_thin():
    """Issue 28's goal: the command line under 700 lines (it was 1,075),
    and no command catches the library's errors itself: ``cli.main`` maps
    them to their exit status in one place."""
    files = sorted((ROOT / "cli").glob("*.py"))
    lines = sum(len(p.read_text().splitlines()) for p in files)
    assert lines < 700, f"{lines} lines in tiepoint/cli"
    catching = [f"{p.name}:{node.lineno}" for p in files if p.name != "__init__.py"
                for node in ast.walk(ast.parse(p.read_text())) if isinstance(node, ast.ExceptHandler)]
    assert catching == []
