"""The package layout: the module-level import graph of ``swarmcal`` has no cycle, every dotted
``swarmcal.`` name in the sources and docs exists, and docs/format.md is the shared spec."""

import ast
import re
from pathlib import Path

import pytest

import swarmcal

ROOT = Path(swarmcal.__file__).parent
REPO = Path(__file__).resolve().parents[1]


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[str]]:
    """Module -> the swarmcal modules it imports at module level (function-level imports are lazy)."""
    modules = {module_name(p): p for p in ROOT.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.parse(path.read_text()).body:
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("swarmcal"):
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("swarmcal")]
            deps |= {t for t in targets if t in modules and t != name}
        graph[name] = deps
    return graph


def test_the_import_graph_is_acyclic():
    graph = imports()
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            # a package's __init__ re-exporting its submodules is not a cycle through them
            if m.startswith(d + ".") or d.startswith(m + "."):
                continue
            assert state.get(d) != 1, " -> ".join(path + [d])
            if d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])


def _names(body: list) -> dict:
    """The names a module or class body defines -> their node (None for imports and assignments)."""
    out = {}
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out[node.name] = node
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out |= {(a.asname or a.name).split(".")[0]: None for a in node.names}
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                out |= {n.id: None for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.If, ast.Try)):
            out |= _names(node.body + getattr(node, "orelse", []) + [n for h in getattr(node, "handlers", [])
                                                                    for n in h.body])
    return out


def resolves(dotted: str) -> bool:
    """Whether ``swarmcal.a.b.name`` names a module of the package, or something its source defines."""
    modules = {module_name(p): p for p in ROOT.rglob("*.py")}
    parts = dotted.split(".")
    k = max(i for i in range(1, len(parts) + 1) if ".".join(parts[:i]) in modules)
    body = ast.parse(modules[".".join(parts[:k])].read_text()).body
    for part in parts[k:]:
        names = _names(body)
        if part not in names:
            return False
        if not isinstance(names[part], ast.ClassDef):
            return True   # a function's or a value's attributes: not checked
        body = names[part].body
    return True


def test_every_dotted_swarmcal_name_in_the_sources_and_docs_exists():
    texts = list(ROOT.rglob("*.py")) + list((REPO / "docs").glob("*.md")) + [REPO / "README.md"]
    stale = [f"{path.name}: {name}" for path in texts
             for name in dict.fromkeys(re.findall(r"\bswarmcal(?:\.\w+)+", path.read_text()))
             if not name.endswith((".py", ".md", ".json", ".csv")) and not resolves(name)]
    assert not stale, stale


def test_the_format_in_docs_is_the_specs():
    """docs/format.md is the dataset format of the project's shared spec, verbatim."""
    from conftest import SHARED

    spec = SHARED / "spec" / "dataset-format.md"
    if not spec.is_file():
        pytest.skip(f"no shared spec at {spec} to compare docs/format.md with")
    assert (REPO / "docs" / "format.md").read_text() == spec.read_text()


def all_imports(module: str) -> set[str]:
    """The swarmcal modules a module imports anywhere (at module level or in a function)."""
    path = ROOT.parent / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = path.with_suffix("") / "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("swarmcal"):
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("swarmcal")}
    return out


def test_the_engine_and_the_factors_stay_apart():
    """The engine (``gbp``) never imports the catalogue of factors (each factor carries its compiled
    linearisation), and ``lie`` and ``factors`` know nothing of graphs."""

    def within(name: str, package: str) -> bool:
        return name == package or name.startswith(package + ".")

    for module in imports():
        deps = all_imports(module)
        if within(module, "swarmcal.gbp"):
            assert not [d for d in deps if within(d, "swarmcal.factors")], module
        if within(module, "swarmcal.lie") or within(module, "swarmcal.factors"):
            assert not [d for d in deps if within(d, "swarmcal.gbp") or within(d, "swarmcal.team")], module
