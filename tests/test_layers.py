"""The package's layers run one way, and nothing imports in a circle.

    schemas  <  cores  <  wiring (registry, pipeline)  <  shells  <  simulator  <  CLI, launcher, benchmarks

A module may import only from its own layer or the ones below it; cores are pure (no zenoh, no
sockets, no clock, no threads); and no chain of imports, at module level or inside a function,
comes back to where it started. Every package directory is one the wheel installs.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from tests.conftest import REPO

# where each installed package's source lives in the checkout (pyproject's package-dir)
SOURCE_ROOTS = {
    "rfidnav": "rfidnav",
    "rfidnav.benchmarks": "benchmarks",
    "rfidnav.deploy": "deploy",
    "rfidnav.schemas": "schemas",
    "rfidnav.services": "services",
    "rfidnav.sim": "sim",
}
LAYERS = ("schemas", "cores", "wiring", "shells", "simulator", "top")
# the asyncio LLRP client is a shell over the codec; the EM4325 driver polls its chip over a transport
SHELL_MODULES = {"rfidnav.services.reader_gateway.llrp_client", "rfidnav.services.vehicle_io.em4325"}
IO_MODULES = {"zenoh", "socket", "asyncio", "time", "threading", "subprocess", "selectors"}


def layer(module: str) -> str:
    parts = module.split(".")
    if module.startswith(("rfidnav.schemas", "rfidnav.deploy")):
        return "schemas"
    if module.startswith("rfidnav.services."):
        if module in SHELL_MODULES or parts[-1] == "main" or module.startswith("rfidnav.services.shell"):
            return "shells"
        if module in ("rfidnav.services.registry", "rfidnav.services.pipeline"):
            return "wiring"
        return "cores"
    if module == "rfidnav.services":
        return "cores"
    if module.startswith("rfidnav.sim"):
        return "simulator"
    return "top"


def modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for package, folder in SOURCE_ROOTS.items():
        for path in (REPO / folder).rglob("*.py"):
            relative = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in relative.parts if p != "__init__"]
            found[".".join([package, *parts])] = path
    return found


def imports(module: str, path: Path, known: set[str]) -> set[str]:
    """Every rfidnav module (or package) that ``module`` imports anywhere in its file."""
    out: set[str] = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name in known:
                out.add(name)
    out.discard(module)
    return out


def external_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    found |= {
        n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and not n.level
    }
    return found


def graph() -> dict[str, set[str]]:
    found = modules()
    known = set(found)
    return {m: imports(m, p, known) for m, p in found.items()}


def test_layers_point_down():
    upward = [
        f"{m} ({layer(m)}) imports {d} ({layer(d)})"
        for m, deps in graph().items()
        for d in sorted(deps)
        if LAYERS.index(layer(d)) > LAYERS.index(layer(m))
    ]
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    edges = graph()
    # Tarjan's strongly connected components: any component of two or more modules is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for dep in edges[node]:
            # a package's __init__ importing its own submodules is not a cycle of layers
            if dep.startswith(node + "."):
                continue
            if dep not in index:
                visit(dep)
                low[node] = min(low[node], low[dep])
            elif dep in on_stack:
                low[node] = min(low[node], index[dep])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    assert not cycles, cycles


def test_cores_do_no_io():
    impure = {
        m: sorted(external_imports(p) & IO_MODULES) for m, p in modules().items() if layer(m) in ("schemas", "cores")
    }
    assert not {m: bad for m, bad in impure.items() if bad}


def test_the_wheel_installs_every_package_directory():
    declared = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {m for m, p in modules().items() if p.name == "__init__.py"}
    assert on_disk <= declared, sorted(on_disk - declared)
    for package in declared - on_disk:  # data-only directories (profiles, sites, scenarios, ...)
        root = next(p for p in sorted(SOURCE_ROOTS, key=len, reverse=True) if package.startswith(p))
        folder = REPO / SOURCE_ROOTS[root] / Path(*package[len(root) + 1 :].split("."))
        assert folder.is_dir() and not list(folder.glob("*.py")), package


def test_the_layer_rules_catch_a_violation():
    assert layer("rfidnav.services.ranging.core") == "cores"
    assert layer("rfidnav.services.ranging.main") == "shells"
    assert layer("rfidnav.sim.world") == "simulator"
    assert LAYERS.index(layer("rfidnav.sim.world")) > LAYERS.index(layer("rfidnav.services.common.config"))
