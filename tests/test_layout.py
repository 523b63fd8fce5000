"""The package is what `ros2 run bevdiffloc_ros NAME` needs, built by colcon exactly as a user would.

`ros2 run PKG EXE` finds PKG's prefix through the ament index (AMENT_PREFIX_PATH + the marker file
share/ament_index/resource_index/packages/PKG) and executes PREFIX/lib/PKG/EXE. This test builds the
package with colcon into a temporary install space (no --symlink-install, so nothing depends on the
source tree's state), then resolves and runs every executable the way `ros2 run` would.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "bevdiffloc_ros"


def _executables() -> list[str]:
    """Executable names declared in setup.py's EXECUTABLES dict (parsed, not imported)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        targets = getattr(node, "targets", [])
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "EXECUTABLES" for t in targets):
            return [k.value for k in node.value.keys]
    raise RuntimeError("setup.py has no EXECUTABLES dict")


def _colcon() -> str:
    exe = shutil.which("colcon", path=str(Path(sys.executable).parent)) or shutil.which("colcon")
    if exe is None:
        pytest.fail("colcon is not installed: run `make setup` (it installs colcon-common-extensions)")
    return exe


@pytest.fixture(scope="module")
def install_space(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("colcon")
    cmd = [
        _colcon(), "--log-base", str(base / "log"), "build", "--paths", str(ROOT),
        "--build-base", str(base / "build"), "--install-base", str(base / "install"),
        "--event-handlers", "console_direct-",
    ]
    proc = subprocess.run(cmd, cwd=base, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout}\n{proc.stderr}"
    return base / "install"


def test_colcon_sees_an_ament_python_package():
    proc = subprocess.run([_colcon(), "list", "--paths", str(ROOT)], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"{PACKAGE}\t" in proc.stdout or f"{PACKAGE} " in proc.stdout
    assert "(ros.ament_python)" in proc.stdout, proc.stdout


def test_ament_index_resolves_the_prefix(install_space, monkeypatch):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(install_space / PACKAGE))
    prefix = Path(get_package_prefix(PACKAGE))
    assert prefix == install_space / PACKAGE
    share = Path(get_package_share_directory(PACKAGE))
    assert (share / "package.xml").is_file()
    assert (share / "config" / "localizer.yaml").is_file()
    assert (share / "config" / "fastdds_shm.xml").is_file()
    # `ros2 launch bevdiffloc_ros localizer.launch.py` finds the launch file in share/PKG/launch/
    assert (share / "launch" / "localizer.launch.py").is_file()
    assert (share / "rviz" / "localizer.rviz").is_file()  # rviz:=true and rviz2 -d find it here


def test_every_executable_runs_like_ros2_run(install_space):
    lib = install_space / PACKAGE / "lib" / PACKAGE
    names = _executables()
    assert "localizer" in names and "replay" in names and "bag_to_poses" in names
    site = next((install_space / PACKAGE / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(install_space / PACKAGE), PYTHONPATH=str(site))
    procs = {}
    for name in names:
        exe = lib / name
        assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} missing or not executable"
        procs[name] = subprocess.Popen([str(exe), "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True, env=env, cwd=install_space)
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, f"`ros2 run {PACKAGE} {name} --help` exited {proc.returncode}:\n{err}"
        assert "usage" in out.lower(), f"{name} --help printed no usage:\n{out}"


def test_package_xml_is_a_valid_format3_manifest():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / "package.xml"))
    pkg.validate()
    assert pkg.package_format == 3 and pkg.name == PACKAGE
    assert pkg.get_build_type() == "ament_python"
    deps = {d.name for d in pkg.exec_depends}
    assert {"rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "rosgraph_msgs"} <= deps


def test_core_library_never_imports_rclpy():
    offenders = []
    for path in (ROOT / "bevdiffloc_core").rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            if any(n == "rclpy" or n.startswith("rclpy.") for n in names):
                offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, f"bevdiffloc_core must not import rclpy: {offenders}"
