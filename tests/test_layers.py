"""The core's layers: imports run one way, down, with no circle; the control mathematics
imports nothing but numpy, scipy and the standard library; the core imports no adapter.

Read from the source (every import statement, also those inside functions), so a lazy
import cannot hide a dependency: ``importlib.import_module("fleetctl.x")`` and
``__import__("fleetctl.x")`` with a literal name count as imports, and a name taken from
the lazy ``fleetctl`` package (``from fleetctl import X``, ``fleetctl.X``) as an import of
the module ``fleetctl._EXPORTS`` loads it from. Every exported name comes from a layer no
higher than ``sinks``, so an adapter using the public names reaches nothing above it."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "fleetctl"

#: Bottom to top. A module may import its own layer and the layers below it.
LAYERS = {
    "base": 0,  # fleetctl, errors, reasons, types, registry
    "control": 1,
    "config": 2,
    "sinks": 3,
    "session": 4,
    "audit": 5,
    "agents": 5,
    "cli": 6,
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str:
    if module == "fleetctl.__main__":
        return "cli"  # ``python -m fleetctl`` is the command line
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else "base"


def _exports(init: Path) -> dict[str, str]:
    """{name: module} of the lazy ``fleetctl`` package, read from its ``_EXPORTS`` literal."""
    for node in ast.parse(init.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            return {name: module for module, names in ast.literal_eval(node.value).items() for name in names}
    raise AssertionError(f"{init} has no _EXPORTS")


EXPORTS = _exports(PACKAGE / "__init__.py")
LOADERS = {"import_module", "__import__"}


def _loaded(node: ast.Call) -> str | None:
    """The module an ``importlib.import_module("…")`` or ``__import__("…")`` call loads."""
    name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
    if name in LOADERS and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
        return node.args[0].value
    return None


def _from_fleetctl(node: ast.ImportFrom) -> list[str]:
    """What ``from fleetctl import a, b`` imports: submodules, and lazy names' real modules."""
    out = []
    for a in node.names:
        if (PACKAGE / a.name).is_dir() or (PACKAGE / f"{a.name}.py").exists():
            out.append(f"fleetctl.{a.name}")
        elif a.name in EXPORTS:
            out.append(EXPORTS[a.name])
    return out


def _imports_in(source: str) -> list[tuple[str, int]]:
    """(imported module, line) for every import in ``source`` outside ``if TYPE_CHECKING:``."""
    tree = ast.parse(source)
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for n in ast.walk(node)}
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, node.lineno))
            if node.module == "fleetctl":
                out += [(m, node.lineno) for m in _from_fleetctl(node)]
        elif isinstance(node, ast.Call) and (loaded := _loaded(node)):
            out.append((loaded, node.lineno))
        elif isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "fleetctl" and node.attr in EXPORTS:
            out.append((EXPORTS[node.attr], node.lineno))  # `import fleetctl` then fleetctl.X
    return out


def _imports(path: Path) -> list[tuple[str, int]]:
    return _imports_in(path.read_text(encoding="utf-8"))


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _core_imports(module: str) -> list[tuple[str, int]]:
    return [(m, line) for m, line in _imports(MODULES[module]) if m == "fleetctl" or m.startswith("fleetctl.")]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_run_down_the_layers(module):
    mine = LAYERS[_layer(module)]
    upward = [f"{m} (line {line}, layer {_layer(m)})" for m, line in _core_imports(module)
              if m != "fleetctl" and LAYERS[_layer(m)] > mine]
    assert not upward, f"{module} (layer {_layer(module)}) imports above itself: {upward}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_the_core_imports_no_adapter_and_no_tool(module):
    bad = [m for m, _ in _imports(MODULES[module]) if m.split(".")[0] in ("fleetctl_adapters", "tools", "tests")]
    assert not bad, f"{module} imports {bad}"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _layer(m) == "control"))
def test_control_is_numpy_scipy_and_the_standard_library(module):
    allowed = set(sys.stdlib_module_names) | {"numpy", "scipy"}
    bad = [m for m, _ in _imports(MODULES[module])
           if m.split(".")[0] not in allowed and not m.startswith("fleetctl.control")]
    assert not bad, f"{module} imports {bad}"


def test_no_module_imports_itself_back_through_others():
    graph = {m: {i for i, _ in _core_imports(m) if i in MODULES and i != m} for m in MODULES}
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(m: str, path: list[str]) -> list[str] | None:
        state[m] = 1
        for nxt in sorted(graph[m]):
            if state.get(nxt) == 1:
                return path + [m, nxt]
            if nxt not in state and (cycle := visit(nxt, path + [m])):
                return cycle
        state[m] = 2
        return None

    for m in sorted(MODULES):
        if m not in state and (cycle := visit(m, [])):
            start = cycle.index(cycle[-1])
            pytest.fail("import circle: " + " → ".join(cycle[start:]))


def test_the_checks_see_a_violation():
    """The scanner is not blind: the loop's module imports the gate and the law."""
    imported = {m for m, _ in _core_imports("fleetctl.session.loop")}
    assert {"fleetctl.session.gate", "fleetctl.control.law"} <= imported
    assert LAYERS[_layer("fleetctl.cli.app")] > LAYERS[_layer("fleetctl.session.loop")]


@pytest.mark.parametrize("name", sorted(EXPORTS))
def test_every_public_name_comes_from_a_low_layer(name):
    """Adapters import only ``fleetctl``'s names; none may load a layer above ``sinks``."""
    module = EXPORTS[name]
    assert module in MODULES, f"fleetctl.{name}: no module {module}"
    assert LAYERS[_layer(module)] <= LAYERS["sinks"], f"fleetctl.{name} comes from {module} (layer {_layer(module)})"


def test_the_checks_see_a_loaded_module_and_a_lazy_name():
    """The scanner is not blind to imports that are calls, or to names of the lazy package."""
    source = (
        "import importlib\n"
        "from importlib import import_module\n"
        "import fleetctl\n"
        "from fleetctl import SimClock, __version__\n"
        "def later(name):\n"
        "    importlib.import_module('fleetctl.cli.app')\n"
        "    import_module('fleetctl.audit.report')\n"
        "    __import__('fleetctl.agents.world', fromlist=['x'])\n"
        "    importlib.import_module(name)  # not a literal: not read\n"
        "    return fleetctl.RobotLinkBase\n"
    )
    found = dict(_imports_in(source))
    assert {"fleetctl.cli.app": 6, "fleetctl.audit.report": 7, "fleetctl.agents.world": 8}.items() <= found.items()
    assert found[EXPORTS["SimClock"]] == 4 and EXPORTS["SimClock"] == "fleetctl.clock"
    assert found[EXPORTS["RobotLinkBase"]] == 10 and EXPORTS["RobotLinkBase"] == "fleetctl.interfaces"
    assert "__version__" not in EXPORTS  # the package's own attribute, not a lazy name
    assert LAYERS[_layer("fleetctl.cli.app")] > LAYERS["sinks"]  # so a sink doing this would fail
