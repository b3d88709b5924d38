"""The package layout: the module-level import graph of ``swarmcal`` has no cycle."""

import ast
from pathlib import Path

import swarmcal

ROOT = Path(swarmcal.__file__).parent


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
