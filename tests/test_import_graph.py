"""The package's import graph: no circles, and no module imports one of a higher layer (`LAYERS`).

Every import counts, those inside functions too (a lazy import is still a dependency). A new module must be
placed in `LAYERS`, so where it sits is a decision, not an accident.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "mopa_jax"

# Lowest first, one layer a folder (the package root split in three: its foundations, its device core, its front
# ends); a module may import its own layer (without circles) and the layers below it.
_M = "mopa_jax"
_T = f"{_M}.training"
LAYERS: list[set[str]] = [
    # the root's foundations: paths, names, presets, sharding, the action map, the replay buffer, the environment
    # of spawned children
    {_M, f"{_M}.quiet_imports", f"{_M}.paths", f"{_M}.names", f"{_M}.config", f"{_M}.parallel", f"{_M}.action_space",
     f"{_M}.replay", f"{_M}.cpu_children"},
    # planner/: the motion planner (OMPL + CPU MuJoCo collision checks) and its process pool
    {f"{_M}.planner", f"{_M}.planner.spec", f"{_M}.planner.path", f"{_M}.planner.collision",
     f"{_M}.planner.planner", f"{_M}.planner.pool"},
    # envs/: the tasks
    {f"{_M}.envs", f"{_M}.envs.lean", f"{_M}.envs.base", f"{_M}.envs.planar", f"{_M}.envs.twin",
     f"{_M}.envs.sawyer_mjcf", f"{_M}.envs.push2d", f"{_M}.envs.reach2d", f"{_M}.envs.sawyer",
     f"{_M}.envs.sawyer_push", f"{_M}.envs.sawyer_lift", f"{_M}.envs.sawyer_assembly", f"{_M}.envs.scripted",
     f"{_M}.envs.render"},
    # agents/: the networks, SAC and TD3
    {f"{_M}.agents", f"{_M}.agents.agent", f"{_M}.agents.networks", f"{_M}.agents.sac", f"{_M}.agents.td3"},
    # the root's device core: IK, the action modes, the batched rollout
    {f"{_M}.ik", f"{_M}.action_modes", f"{_M}.rollout"},
    # training/: the host loop (its config, the compiled device programs, the collector, the evaluator, the planner
    # round trip, metrics, status, checkpoints, videos, the run dir, the train and evaluate commands)
    {_T, f"{_T}.train_config", f"{_T}.programs", f"{_T}.planner_link", f"{_T}.metrics", f"{_T}.status",
     f"{_T}.checkpoint", f"{_T}.video", f"{_T}.run_dir", f"{_T}.collect", f"{_T}.evaluator", f"{_T}.train",
     f"{_T}.evaluate"},
    # the root's front ends: the two commands' entry points, the Gymnasium wrapper, the plots
    {f"{_M}.train", f"{_M}.evaluate", f"{_M}.gym", f"{_M}.plot"},
]


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The package modules that the file at `path` imports (`from a import b` counts `a.b` if it is a module)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def graph() -> dict[str, set[str]]:
    files = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(f) for f in files}
    return {module_name(f): imports_of(f, modules) for f in files}


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_sees_a_circle_and_a_relative_import():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []
    assert "mopa_jax.envs.base" in graph()["mopa_jax.envs"]


def test_no_circles():
    assert circles(graph()) == []


def test_every_module_has_a_layer_and_imports_only_its_own_or_lower_layers():
    edges = graph()
    layer_of = {m: i for i, layer in enumerate(LAYERS) for m in layer}
    assert sorted(set(edges) - set(layer_of)) == [], "place these modules in LAYERS"
    assert sorted(set(layer_of) - set(edges)) == [], "LAYERS names modules that do not exist"
    upward = sorted(f"{a} (layer {layer_of[a]}) -> {b} (layer {layer_of[b]})"
                    for a, targets in edges.items() for b in targets if layer_of[b] > layer_of[a])
    assert upward == []
