"""The package's shape: no import circles, imports run one way between the stages, and a light ``import sceneloc``."""
import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sceneloc"

# cli -> benchmark / serve -> training -> localization -> network / mapping -> scenes -> foundations (CONTRIBUTING.md)
LAYERS = {"cli": 6, "benchmark": 5, "serve": 5, "training": 4, "localization": 3, "network": 2, "mapping": 2,
          "scenes": 1}
FOUNDATIONS = 0  # errors, files, geometry, options, runtime and the package itself


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> tuple[int, str]:
    """(rank, stage) of a sceneloc module: the stage is its subpackage, or "" for the foundations."""
    if module == "sceneloc.__main__":  # ``python -m sceneloc``: the entry point, above the CLI
        return 7, "__main__"
    parts = module.split(".")
    stage = parts[1] if len(parts) > 1 and parts[1] in LAYERS else ""
    return (LAYERS[stage] if stage else FOUNDATIONS), stage


def imports_of(path: Path, known: set[str]) -> set[str]:
    """The sceneloc modules a file imports, anywhere in it (a function-level import is an edge too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("sceneloc")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("sceneloc"):
            for a in node.names:  # `from sceneloc.network import int8` imports the module sceneloc.network.int8
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in known else node.module)
    return out


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {m: imports_of(p, set(files)) - {m} for m, p in files.items()}


def test_relative_imports_are_not_used():
    # absolute imports keep the graph readable from any file (ruff's TID252 says the same in CI)
    rel = [module_name(p) for p in PACKAGE.rglob("*.py")
           if any(isinstance(n, ast.ImportFrom) and n.level for n in ast.walk(ast.parse(p.read_text())))]
    assert rel == []


def test_no_import_circle():
    g = graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(g.get(m, ())):
            if n not in g:
                continue
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    assert cycles == []


def test_a_made_up_circle_is_found(tmp_path, monkeypatch):
    """The walker itself: two modules importing each other are reported."""
    pkg = tmp_path / "sceneloc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from sceneloc.b import x\n")
    (pkg / "b.py").write_text("def f():\n    from sceneloc import a\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    g = graph()
    assert g["sceneloc.a"] == {"sceneloc.b"} and g["sceneloc.b"] == {"sceneloc.a"}


def test_imports_run_one_way_between_stages():
    wrong = []
    for m, targets in graph().items():
        rank, stage = layer(m)
        for t in targets:
            t_rank, t_stage = layer(t)
            if t_stage != stage and t_rank >= rank and t != "sceneloc":
                wrong.append(f"{m} -> {t}")
    assert wrong == []


def test_import_sceneloc_does_not_import_torch():
    code = "import sys, sceneloc; sceneloc.__version__; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_numpy_huge_pages_off_unless_the_user_chose(monkeypatch):
    import numpy as np

    from sceneloc.runtime import numpy_without_hugepages

    monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")
    assert numpy_without_hugepages() is False  # the user's setting stands
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE")
    calls = []
    monkeypatch.setattr(np._core.multiarray, "_set_madvise_hugepage", lambda on: calls.append(on) or True)
    assert numpy_without_hugepages() is True and calls == [False]
