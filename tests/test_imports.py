"""The project's import structure, read statically (``ast``) from every .py file of the project's code.

* ``bevdiffloc_core`` needs no ROS: none of its modules imports rclpy, a rosidl package, a ROS
  message or service package (``*_msgs``, ``*_srvs``, ``rcl_interfaces``, ...), a ROS launch or
  ament package, or ``bevdiffloc_ros`` (rosbags, a plain Python library, is allowed).
* No import cycle among the project's modules (``bevdiffloc_core``, ``bevdiffloc_ros``, ``tools``,
  ``bench``). Every import counts: at module level, inside a function, under ``if TYPE_CHECKING``,
  and ``importlib.import_module`` of a constant name. A cycle through a lazy import works at run time
  but is still two modules that each need the other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bevdiffloc_core", "bevdiffloc_ros", "tools", "bench")
# ROS Python packages by name; *_msgs, *_srvs, *_interfaces, rosidl* and tf2* are matched by pattern
ROS_PACKAGES = frozenset({
    "rclpy", "rcl_interfaces", "builtin_interfaces", "launch", "launch_ros", "launch_testing",
    "ament_index_python", "rpyutils", "message_filters", "rosbag2_py", "ros2cli", "bevdiffloc_ros",
})


def _is_ros(name: str) -> bool:
    top = name.split(".")[0]
    return (top in ROS_PACKAGES or top.startswith(("rosidl", "tf2")) or top.endswith(("_msgs", "_srvs"))
            or top.endswith("_interfaces"))


def _module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _module_files()


def _imports(module: str, path: Path) -> list[tuple[str, int]]:
    """(imported name, line) of every import in the file, with relative imports made absolute.

    ``from X import Y`` gives ``X.Y`` where that is a module of the project, else ``X``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                found.append((sub if sub in MODULES else source, node.lineno))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            found.append((node.args[0].value, node.lineno))
    return found


def _project_module(name: str) -> str | None:
    """The project module an imported name loads (the longest prefix that is one), or None."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def _loaded_by(module: str, target: str) -> set[str]:
    """What importing ``target`` from ``module`` runs: ``target`` and the ``__init__`` of each package
    above it, except the packages above ``module`` (already loaded, or loading, when ``module`` runs)."""
    parts = target.split(".")
    above = {".".join(parts[:n]) for n in range(1, len(parts))} & set(MODULES)
    mine = module.split(".")
    return {target} | (above - {".".join(mine[:n]) for n in range(1, len(mine) + 1)})


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules importing it runs (any import, see the module docstring)."""
    graph = {}
    for module, path in MODULES.items():
        targets = {_project_module(name) for name, _ in _imports(module, path)}
        loaded = set().union(*(_loaded_by(module, t) for t in targets if t is not None))
        graph[module] = loaded - {module}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each holds at least one cycle),
    sorted, each as a sorted list of modules (Tarjan's algorithm, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return sorted(out)


def _cycle_in(component: list[str], graph: dict[str, set[str]]) -> list[str]:
    """One cycle through the component's first module (shortest, by breadth-first search)."""
    members = set(component)
    start = component[0]
    paths = {start: [start]}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for child in sorted(graph[node] & members):
            if child == start:
                return paths[node] + [start]
            if child not in paths:
                paths[child] = paths[node] + [child]
                queue.append(child)
    raise AssertionError(f"no cycle through {start} in {component}")


def test_the_project_modules_are_found():
    assert {"bevdiffloc_core.checkpoint", "bevdiffloc_ros.localizer", "tools.direction_split",
            "bench.bench_model"} <= set(MODULES)
    graph = import_graph()
    assert "bevdiffloc_core.model.network" in graph["bevdiffloc_core.checkpoint"]
    assert "bevdiffloc_core.model" in graph["bevdiffloc_core.checkpoint"]  # the package's __init__ runs first
    assert "bevdiffloc_core" not in graph["bevdiffloc_core.checkpoint"]  # its own package: already loading
    assert "bevdiffloc_core.model" in graph["bench.bench_model"]  # `from bevdiffloc_core.model import ...`
    assert "bevdiffloc_core" in graph["bench.bench_model"]
    assert "bevdiffloc_core.train.config" in graph["bevdiffloc_core.train.e2e.state"]  # relative import


def test_the_core_imports_no_ros():
    offending = [f"{path.relative_to(ROOT)}:{line}: {name}"
                 for module, path in MODULES.items() if module.split(".")[0] == "bevdiffloc_core"
                 for name, line in _imports(module, path) if _is_ros(name)]
    assert not offending, ("bevdiffloc_core must run without ROS; these imports need it:\n"
                           + "\n".join(offending))


def test_the_cycle_finder_finds_lazy_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert import_cycles(graph) == [["a", "b", "c"]]
    assert _cycle_in(["a", "b", "c"], graph) == ["a", "b", "c", "a"]


def test_no_import_cycle_among_the_project_modules():
    graph = import_graph()
    cycles = import_cycles(graph)
    text = "\n".join(" -> ".join(_cycle_in(c, graph)) + (f"  (component of {len(c)} modules: {', '.join(c)})"
                                                         if len(c) > 2 else "") for c in cycles)
    assert not cycles, f"{len(cycles)} import cycle(s) among the project's modules:\n{text}"


@pytest.mark.parametrize("name, ros", [
    ("rclpy.node", True), ("sensor_msgs.msg", True), ("std_srvs.srv", True), ("rosidl_runtime_py", True),
    ("bevdiffloc_ros.localizer", True), ("rosbags.typesys", False), ("numpy", False)])
def test_ros_names(name, ros):
    assert _is_ros(name) == ros
