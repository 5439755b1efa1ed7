"""The code map holds: each room imports only what docs/architecture.md allows it to,
there is no import cycle, and no module reaches into another's private names."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[1]
STAGES = PROJECT / "stages"


def module_name(path):
    rel = path.relative_to(PROJECT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules():
    return {module_name(p): p for root in ("stages", "shapesil_cli") for p in (PROJECT / root).rglob("*.py")}


def imports_of(path):
    """(module imported, names taken from it, line) for every import, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, (), node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            out.append((base, tuple(a.name for a in node.names), node.lineno))
    return out


def resolve_targets(base, names, known):
    """The project modules an import statement loads."""
    hits = []
    if base in known:
        hits.append(base)
    for n in names:  # ``from stages.geometry import poses`` loads a module
        if f"{base}.{n}" in known:
            hits.append(f"{base}.{n}")
    return hits


def room(mod):
    """The room a module lives in, as the code map names them."""
    if mod.startswith("shapesil_cli"):
        return "cli"
    parts = mod.split(".")
    if mod in ("stages", "stages.errors", "stages.stage_options"):
        return "base"
    if len(parts) >= 2 and parts[1] in ("geometry", "formats", "robot", "sim"):
        return parts[1]
    return "pipeline"


# room -> the rooms it may import (docs/architecture.md)
ALLOWED = {
    "base": {"base"},
    "geometry": {"base", "geometry"},
    "formats": {"base", "geometry", "formats"},
    "pipeline": {"base", "geometry", "formats", "pipeline"},
    "robot": {"base", "geometry", "formats", "pipeline", "robot"},
    "sim": {"base", "geometry", "formats", "pipeline", "robot", "sim"},
    "cli": {"base", "geometry", "formats", "pipeline", "robot", "sim", "cli"},
}


def graph():
    known = modules()
    edges = {}
    for mod, path in known.items():
        for base, names, line in imports_of(path):
            for target in resolve_targets(base, names, known):
                if target != mod:
                    edges.setdefault(mod, []).append((target, names, line))
    return known, edges


def test_every_import_points_down_the_map():
    known, edges = graph()
    bad = []
    for mod, targets in edges.items():
        for target, _, line in targets:
            if room(target) not in ALLOWED[room(mod)]:
                bad.append(f"{known[mod].relative_to(PROJECT)}:{line}: {room(mod)} module {mod} imports "
                           f"{room(target)} module {target}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    known, edges = graph()
    adj = {m: sorted({t for t, _, _ in edges.get(m, []) if not known[t].name == "__init__.py"}) for m in known}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in adj.get(m, []):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(known):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_nothing_private_is_used_across_modules():
    known, edges = graph()
    bad = []
    for mod, targets in edges.items():
        for target, names, line in targets:
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{known[mod].relative_to(PROJECT)}:{line}: imports {target}.{n}")
    # attribute access on an imported module: ``batch._something``
    for mod, path in known.items():
        aliases = {}
        for base, names, _ in imports_of(path):
            for n in names:
                if f"{base}.{n}" in known:
                    aliases[n] = f"{base}.{n}"
        text = path.read_text()
        for alias, target in aliases.items():
            for m in re.finditer(rf"\b{re.escape(alias)}\._[a-z]\w*", text):
                bad.append(f"{path.relative_to(PROJECT)}: uses {target} private {m.group(0)}")
    assert not bad, "\n".join(bad)


def test_code_map_names_every_package():
    text = (PROJECT / "docs" / "architecture.md").read_text()
    packages = sorted({module_name(p.parent) for p in STAGES.rglob("__init__.py")} | {"shapesil_cli"})
    missing = [p for p in packages if f"`{p.replace('.', '/')}/`" not in text]
    assert not missing, f"docs/architecture.md does not describe {missing}"
    modules_listed = re.findall(r"`(stages/[\w/]+\.py)`", text)
    assert modules_listed, "the code map lists no modules"
    for m in modules_listed:
        assert (PROJECT / m).is_file(), f"docs/architecture.md names {m}, which does not exist"
    for p in STAGES.rglob("*.py"):
        if p.name != "__init__.py":
            rel = p.relative_to(PROJECT).as_posix()
            assert rel in modules_listed, f"{rel} is missing from the code map in docs/architecture.md"


SIM_HARDWARE = ("stages.sim.sim_hardware", "stages.sim.krl_controller", "stages.sim.kvp_server")


@pytest.mark.parametrize("module", SIM_HARDWARE)
def test_simulated_hardware_imports_nothing_of_the_robot_client(module):
    """The simulated controller, gateway, KukaVarProxy and camera are an oracle of the robot client: they are
    written from the KRL program and the protocols, so they import nothing from stages.robot (not its
    constants, value parsers or drivers), not even indirectly through another project module."""
    known, edges = graph()
    assert module in known, f"{module} is gone: update SIM_HARDWARE"
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        for target, _, line in edges.get(m, []):
            if target.startswith("stages.robot"):
                pytest.fail(f"{known[m].relative_to(PROJECT)}:{line}: {m} imports {target} (reached from {module})")
            if target not in seen:
                seen.add(target)
                todo.append(target)
    assert set(SIM_HARDWARE) >= {m for m in known if m.startswith("stages.sim.") and
                                 any(w in m for w in ("hardware", "controller", "kvp", "gateway"))}


@pytest.mark.parametrize("product", ["stages.fit", "stages.carve", "stages.refine", "stages.reconstruct"])
def test_fit_path_imports_no_robot_or_plotting_stack(product):
    """``fit`` runs on a machine without a robot stack: importing the pipeline pulls in none of it."""
    import subprocess
    import sys

    code = (f"import sys, {product}; heavy = [m for m in ('OpenOPC', 'Pyro4', 'py_openshowvar', 'requests', 'matplotlib', 'dask') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=PROJECT)
    assert out.stdout.strip() == ""


def test_no_product_function_is_longer_than_80_lines():
    """Issue 21: a function that solves, retries, polishes and searches in one body is split by job.
    Product code only (the simulators and test equipment in stages/sim are apart): at most 80 lines from
    its ``def`` to its last line, docstring included."""
    root = PROJECT
    long = []
    for path in sorted([*root.joinpath("stages").rglob("*.py"), *root.joinpath("shapesil_cli").rglob("*.py")]):
        if "sim" in path.relative_to(root).parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80:
                long.append(f"{path.relative_to(root)}::{node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long
