"""The package's layout: no import cycle, each layer imports only the layers below it, no pickle anywhere."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "imrl_jax"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(path: Path) -> set[str]:
    """The imrl_jax modules `path` imports anywhere (at the top or inside a function)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from pkg import name`: the submodule pkg.name where there is one, else pkg itself
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODULES else node.module
                     for a in node.names]
        else:
            continue
        out |= {n for n in names if n in MODULES}
    return out


GRAPH = {m: _imports(p) - {m} for m, p in MODULES.items()}


def test_the_import_walk_sees_the_package():
    assert {"imrl_jax.agents.skill_agent", "imrl_jax.runtime.lanes", "imrl_jax.files"} <= set(MODULES)
    assert "imrl_jax.runtime.lanes" in GRAPH["imrl_jax.runtime.tasks"]  # an edge it must find


def test_no_import_cycle_inside_the_package():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(m, path):
        state[m] = 1
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def _layer(m: str) -> str:
    return m.split(".")[1] if m.count(".") >= 1 else ""


# What each layer may import from the package (besides itself): the domains and learners know nothing of the
# agents, the agents nothing of the runtime that runs them fast.
ALLOWED = {
    "envs": {"envs", "config", "ops"},
    "learn": {"learn", "envs", "config", "ops"},
    "motivation": {"motivation", "learn", "envs", "config", "ops"},
    "graph": {"graph", "learn", "envs", "config", "ops"},
    "agents": {"agents", "graph", "motivation", "learn", "envs", "config", "ops", "files"},
}


def test_each_layer_imports_only_the_layers_below_it():
    bad = [(m, n) for m, deps in GRAPH.items() if _layer(m) in ALLOWED
           for n in deps if _layer(n) not in ALLOWED[_layer(m)]]
    assert not bad, bad


def test_no_pickle_in_the_package_nor_the_experiments():
    for path in [*PKG.rglob("*.py"), *(ROOT / "experiments").rglob("*.py")]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                assert not any(a.name in ("pickle", "cPickle", "dill", "cloudpickle") for a in node.names), path
            if isinstance(node, ast.ImportFrom):
                assert node.module not in ("pickle", "dill", "cloudpickle"), path
        assert "allow_pickle=True" not in path.read_text(), path


def test_no_experiment_script_imports_another_or_edits_sys_path():
    scripts = {p.stem for p in (ROOT / "experiments").rglob("*.py")}
    for path in (ROOT / "experiments").rglob("*.py"):
        text = path.read_text()
        assert "sys.path" not in text and "spec_from_file_location" not in text, path
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                assert node.module.split(".")[0] not in scripts | {"experiments"}, (path, node.module)
            if isinstance(node, ast.Import):
                assert not {a.name.split(".")[0] for a in node.names} & (scripts | {"experiments"}), path
