"""The package's layering (docs/architecture.md): imports between its parts point one way.

A static scan of every ``import`` in ``torchrl_lpt/`` (lazy ones inside functions included), so a new
edge that closes a cycle fails here before it surprises an import order at run time.
"""
import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "torchrl_lpt"
PACKAGES = {"data", "envs", "generators", "modules", "baselines"}
# entry points: nothing imports them, they may reach any layer
EXEMPT = {"torchrl_lpt.data.__main__"}
# (importer, imported) unit pairs that must never appear
FORBIDDEN = [
    ("data", "envs"), ("data", "generators"), ("envs", "generators"),
    *[("modules", unit) for unit in ("data", "envs", "generators", "baselines", "objectives", "actor", "train")],
]


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _unit(module: str) -> str:
    """``torchrl_lpt.data.sources`` -> ``data``; ``torchrl_lpt.train`` -> ``train``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "torchrl_lpt"


def _imports(path: Path, module: str):
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("torchrl_lpt"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("torchrl_lpt"):
                # `from . import minari_io` names a module of the package
                yield from ([f"{target}.{a.name}" for a in node.names] if not node.module else [target])


def unit_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        if module in EXEMPT or any(module.startswith(e + ".") for e in EXEMPT):
            continue
        src = _unit(module)
        for target in _imports(path, module):
            dst = _unit(target)
            if dst not in (src, "torchrl_lpt"):
                graph.setdefault(src, set()).add(dst)
    return graph


def _cycle(graph):
    state: dict[str, int] = {}

    def visit(node, trail):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return trail[trail.index(nxt):] + [nxt] if nxt in trail else [node, nxt]
            if nxt not in state and (found := visit(nxt, trail + [nxt])):
                return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start, [start])):
            return found
    return None


def test_the_package_graph_has_no_cycle():
    graph = unit_graph()
    assert {"envs", "generators", "train"} <= set(graph), graph  # the scan sees the packages
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


@pytest.mark.parametrize("importer,imported", FORBIDDEN)
def test_no_upward_import(importer, imported):
    assert imported not in unit_graph().get(importer, set()), f"torchrl_lpt.{importer} imports torchrl_lpt.{imported}"


def test_the_generators_sit_above_envs_and_data():
    graph = unit_graph()
    assert {"envs", "data"} <= graph["generators"]


def test_the_loop_builds_through_the_factory_and_the_checkpoint_module():
    graph = unit_graph()
    assert {"factory", "checkpoint", "chains"} <= graph["train"]
    assert "train" not in graph.get("factory", set()) | graph.get("checkpoint", set())
    assert "presets" not in graph.get("config", set())  # presets import the schema, not the other way


@pytest.mark.parametrize("package,absent", [
    ("torchrl_lpt.data", ("torchrl_lpt.envs", "torchrl_lpt.generators")),
    ("torchrl_lpt.envs.pointmaze", ("torchrl_lpt.generators",)),
    ("torchrl_lpt.modules", ("torchrl_lpt.data", "torchrl_lpt.envs", "torchrl_lpt.generators")),
])
def test_importing_a_layer_loads_nothing_above_it(package, absent):
    code = (f"import sys, {package}; "
            f"print(sorted({{m for m in sys.modules if m.startswith({absent!r})}}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT.parent).stdout.strip()
    assert out == "[]", f"importing {package} loaded {out}"


def module_graph() -> dict[str, set[str]]:
    """``module -> modules it imports`` over the package's modules (lazy imports included; a name imported
    from a module counts as that module)."""
    paths = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        for target in _imports(path, module):
            while target not in paths and "." in target:
                target = target.rsplit(".", 1)[0]
            if target != module and target in paths:
                graph.setdefault(module, set()).add(target)
    return graph


def test_no_two_modules_import_each_other_even_through_others():
    graph = module_graph()
    assert {"torchrl_lpt.data.memmap", "torchrl_lpt.data.trajectories"} <= set(graph)  # the scan sees modules
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


@pytest.mark.parametrize("old", ["torchrl_lpt.data.sources", "torchrl_lpt.data.generators",
                                 "torchrl_lpt.envs.connect_four_policies", "torchrl_lpt.envs.connect_four_solver"])
def test_the_old_import_paths_are_gone(old):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)


def test_no_module_re_exports_what_moved():
    """No compat shim: no module-level ``__getattr__`` that forwards names, no module replacing itself in
    ``sys.modules`` (``envs/__init__``'s lazy loader of its own submodules is the one ``__getattr__``)."""
    for path in sorted(ROOT.rglob("*.py")):
        text = path.read_text()
        assert "sys.modules[__name__]" not in text, path
        tree = ast.parse(text)
        getattrs = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "__getattr__"]
        if getattrs:
            assert _module_name(path) == "torchrl_lpt.envs", f"{path} forwards names through __getattr__"
    from torchrl_lpt import config, data

    for name in ("PRESETS", "get_preset", "preset_for", "fit_horizon"):
        assert not hasattr(config, name), name
    assert not hasattr(data.minari_io, "load_minari_dataset")


def test_the_readers_sit_below_the_dataset():
    """A reader yields Episodes: it imports neither the dataset nor what is built on it (nor the old path)."""
    readers = sorted((ROOT / "data" / "readers").glob("*.py"))
    assert {p.stem for p in readers} >= {"minari", "ted", "hdf5"}
    above = tuple(f"torchrl_lpt.data.{m}" for m in ("trajectories", "sampling", "memmap", "sources", "references"))
    for path in readers:
        for target in _imports(path, _module_name(path)):
            assert not target.startswith(above), f"{path.name} imports {target}"


def test_the_benchmarks_share_common_and_never_import_each_other():
    bench = ROOT.parent / "benchmarks"
    for path in sorted(bench.glob("*.py")):
        if path.name == "run.py":  # the driver: it runs every bench_* module
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                name = node.module or ""
                names = [name] + [f"{name}.{a.name}" for a in node.names]
                assert not any(n.split(".")[-1].startswith("bench_") for n in names), \
                    f"{path.name} imports {name or '.'}{[a.name for a in node.names]}: shared parts go in common.py"


def test_connect_four_is_one_subpackage():
    from torchrl_lpt.envs import connect_four
    from torchrl_lpt.envs.connect_four import env

    assert connect_four.ConnectFourEnv is env.ConnectFourEnv
