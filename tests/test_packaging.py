"""Packaging and layering: what is installed, and which library module may import which."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path


def _run(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_reference_problems_import_as_sqpbmpc_problems_from_outside_the_checkout(tmp_path):
    proc = _run("from sqpbmpc.problems import orbit_problem, navigation_problem; "
                "print(orbit_problem(1).problem.n_switches)", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "1"


def test_no_top_level_problems_package_is_installed(tmp_path):
    proc = _run("import problems", tmp_path)
    assert proc.returncode != 0
    assert "No module named 'problems'" in proc.stderr


# ---------------------------------------------------------------------------- layering
ROOT = Path(__file__).resolve().parents[1]
#: The layers above the core: they may import the reference problems; the core may not import them.
UPPER = ("sqpbmpc.experiments", "sqpbmpc.problems", "sqpbmpc.cli", "sqpbmpc.__main__")


def _modules() -> dict[str, Path]:
    """Every module of the installed package, by dotted name (problems/ is sqpbmpc.problems)."""
    mods = {}
    for base, prefix in ((ROOT / "sqpbmpc", "sqpbmpc"), (ROOT / "problems", "sqpbmpc.problems")):
        for path in base.rglob("*.py"):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([prefix] + parts)] = path
    return mods


def _imports(name: str, path: Path, known) -> set[str]:
    """The library modules that a module imports, at any depth of its code (function-level imports too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def test_the_core_never_imports_the_reference_problems_or_the_experiments():
    graph = _graph()
    core = [m for m in graph if not m.startswith(UPPER) and m != "sqpbmpc"]
    assert "sqpbmpc.sqp" in core and "sqpbmpc.problems.orbit" not in core
    bad = {m: sorted(t for t in graph[m] if t.startswith(UPPER)) for m in core}
    assert not {m: t for m, t in bad.items() if t}


def test_no_import_cycles_between_library_modules():
    graph = {m: {t for t in ts if t != "sqpbmpc"} for m, ts in _graph().items() if m != "sqpbmpc"}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert "sqpbmpc.problem" in graph["sqpbmpc.sqp"]
    assert not cycles, f"import cycles: {cycles}"


def test_every_library_exception_is_raised_somewhere():
    from sqpbmpc import exceptions

    raised = set()
    for path in _modules().values():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and isinstance(node.exc.func, ast.Name):
                raised.add(node.exc.func.id)
    assert "InvalidArgumentError" in raised
    assert not set(exceptions.__all__) - raised, "defined but never raised"
