"""launch/localizer.launch.py: compiles, and starts the installed localizer with the installed parameter file.

The ``launch`` packages are not installable from PyPI, so the file runs here against small stand-ins
for ``launch``, ``launch_ros`` and ``ament_index_python`` that record what it asks for; that the
colcon install holds the file is checked in test_layout.py.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch" / "localizer.launch.py"


class _Recorded:
    """Stands in for a launch class: keeps its arguments."""

    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and (self.args, self.kwargs) == (other.args, other.kwargs)


def _stand_ins(share: Path) -> dict[str, types.ModuleType]:
    mods = {}
    for name in ("launch", "launch.actions", "launch.conditions", "launch.substitutions", "launch_ros",
                 "launch_ros.actions", "ament_index_python", "ament_index_python.packages"):
        mods[name] = types.ModuleType(name)
    for module, cls in (("launch", "LaunchDescription"), ("launch.actions", "DeclareLaunchArgument"),
                        ("launch.conditions", "IfCondition"), ("launch.substitutions", "LaunchConfiguration"),
                        ("launch_ros.actions", "Node")):
        setattr(mods[module], cls, type(cls, (_Recorded,), {}))

    def get_package_share_directory(package: str) -> str:
        assert package == "bevdiffloc_ros"
        return str(share)

    mods["ament_index_python.packages"].get_package_share_directory = get_package_share_directory
    return mods


def _executables() -> list[str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        targets = getattr(node, "targets", [])
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "EXECUTABLES" for t in targets):
            return [k.value for k in node.value.keys]
    raise AssertionError("setup.py has no EXECUTABLES dict")


def test_launch_file_compiles_and_defines_the_entry_point():
    source = LAUNCH.read_text()
    tree = ast.parse(compile(source, str(LAUNCH), "exec", flags=ast.PyCF_ONLY_AST))
    names = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert names == ["generate_launch_description"]
    setup = (ROOT / "setup.py").read_text()
    assert 'glob("launch/*.launch.py")' in setup and 'f"share/{PACKAGE}/launch"' in setup


def test_launch_starts_the_installed_localizer_with_the_installed_parameter_file(monkeypatch, tmp_path):
    share = tmp_path / "install" / "bevdiffloc_ros" / "share" / "bevdiffloc_ros"
    mods = _stand_ins(share)
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("localizer_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    desc = module.generate_launch_description()
    actions = desc.args[0]
    Node, Arg = mods["launch_ros.actions"].Node, mods["launch.actions"].DeclareLaunchArgument
    Config = mods["launch.substitutions"].LaunchConfiguration
    nodes = [a for a in actions if isinstance(a, Node)]
    args = {a.args[0]: a.kwargs for a in actions if isinstance(a, Arg)}
    assert [n.kwargs["package"] for n in nodes] == ["bevdiffloc_ros", "rviz2"]
    node, rviz = nodes[0].kwargs, nodes[1].kwargs
    # rviz:=true starts RViz 2 with the installed display config (default: not started)
    assert args["rviz"]["default_value"] == "false"
    assert rviz["condition"] == mods["launch.conditions"].IfCondition(Config("rviz"))
    assert rviz["arguments"] == ["-d", str(share / "rviz" / "localizer.rviz")]
    assert (ROOT / "rviz" / "localizer.rviz").is_file()
    assert node["package"] == "bevdiffloc_ros" and node["executable"] == "localizer"
    assert node["executable"] in _executables()  # what colcon installs into lib/bevdiffloc_ros/
    assert node["parameters"] == [Config("params_file")]
    assert node["remappings"] == [("points", Config("points_topic"))]
    # the default parameter file is the installed copy of the repository's config/localizer.yaml
    default = Path(args["params_file"]["default_value"])
    assert default == share / "config" / "localizer.yaml"
    assert (ROOT / default.relative_to(share)).is_file()
    assert args["points_topic"]["default_value"] == "points"


def test_rviz_config_shows_the_map_transient_local_the_pose_covariance_hypotheses_and_tf():
    import yaml

    cfg = yaml.safe_load((ROOT / "rviz" / "localizer.rviz").read_text())
    manager = cfg["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    shown = {d["Class"].split("/")[-1]: d for d in manager["Displays"]}
    cloud = shown["PointCloud2"]["Topic"]
    # the node sends the map once, transient local: a volatile display would show nothing
    assert cloud["Value"] == "/map_cloud" and cloud["Durability Policy"] == "Transient Local"
    assert cloud["Reliability Policy"] == "Reliable"
    poses = [d for d in manager["Displays"] if d["Class"].endswith("PoseWithCovariance")]
    assert poses[0]["Topic"]["Value"] == "/pose" and poses[0]["Covariance"]["Value"] is True
    assert shown["PoseArray"]["Topic"]["Value"] == "/hypotheses" and "TF" in shown
    setup = (ROOT / "setup.py").read_text()
    assert 'glob("rviz/*.rviz")' in setup and 'f"share/{PACKAGE}/rviz"' in setup
