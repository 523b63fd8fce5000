"""Running ROS 2 processes side by side: an isolated environment, start in a process group, stop by SIGINT.

Used by the live demo, the benchmark and the tests (REFERENCE §10): every process of one graph gets
the same ``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (nothing leaves the machine)
and the Fast DDS shared-memory profile ``config/fastdds_shm.xml`` (large clouds in one piece).
Children start in their own session so a SIGINT to the group stops them and whatever they spawned.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = [
    "PACKAGE",
    "REPO_ROOT",
    "shm_profile_path",
    "ros_env",
    "executable",
    "start_process",
    "stop_process",
]

PACKAGE = "bevdiffloc_ros"
REPO_ROOT = Path(__file__).resolve().parents[1]
SHM_PROFILE_NAME = "fastdds_shm.xml"


def shm_profile_path() -> Path:
    """Path of the shared-memory Fast DDS profile: the source tree's ``config/`` or an install's share/.

    Raises FileNotFoundError naming the places searched.
    """
    candidates = [REPO_ROOT / "config" / SHM_PROFILE_NAME]
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / "share" / PACKAGE / "config" / SHM_PROFILE_NAME)
    candidates.append(REPO_ROOT / "install" / PACKAGE / "share" / PACKAGE / "config" / SHM_PROFILE_NAME)
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"{SHM_PROFILE_NAME} not found (looked in {', '.join(str(c) for c in candidates)}); "
        "run from the source tree or `make setup` so the installed package has it"
    )


def ros_env(domain_id: int, *, shm: bool = True, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for one isolated local ROS graph.

    domain_id: ROS_DOMAIN_ID (0-101 keeps Fast DDS's default port mapping valid). shm: add the
    shared-memory profile (FASTRTPS_/FASTDDS_DEFAULT_PROFILES_FILE) and force rmw_fastrtps_cpp.
    base: starting environment (default ``os.environ``).
    """
    if not 0 <= int(domain_id) <= 101:
        raise ValueError(f"ROS_DOMAIN_ID must be in 0..101, got {domain_id}")
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
    env["PYTHONUNBUFFERED"] = "1"
    if shm:
        profile = str(shm_profile_path())
        env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = profile
    return env


def executable(name: str, *, prefer_install: bool = True) -> tuple[list[str], str]:
    """Command line prefix for one of the package's executables and where it came from.

    Looks for the colcon-installed ``install/bevdiffloc_ros/lib/bevdiffloc_ros/NAME`` (what
    ``ros2 run`` runs; also found under each AMENT_PREFIX_PATH entry), then the console script next
    to this interpreter, then falls back to ``python -m bevdiffloc_ros.NAME``.
    Returns (argv prefix, description).
    """
    found: list[Path] = []
    if prefer_install:
        found.append(REPO_ROOT / "install" / PACKAGE / "lib" / PACKAGE / name)
        for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
            if prefix:
                found.append(Path(prefix) / "lib" / PACKAGE / name)
    for path in found:
        if path.is_file() and os.access(path, os.X_OK):
            return [str(path)], f"colcon install ({path})"
    script = Path(sys.executable).parent / name
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)], f"virtual environment ({script})"
    which = shutil.which(name)
    if which:
        return [which], f"PATH ({which})"
    return [sys.executable, "-m", f"{PACKAGE}.{name}"], f"python -m {PACKAGE}.{name}"


def _exit_on_sigterm() -> None:
    """SIGTERM to this process raises SystemExit (where it is still the default), so the ``finally`` that
    stops its children runs: they live in sessions of their own, which a SIGTERM to the parent does
    not reach, and would otherwise go on running (a node, and its map's process, holding a GiB)."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _raise_exit)


def _raise_exit(signum, _frame) -> None:
    raise SystemExit(128 + signum)


def start_process(cmd: Sequence[str], *, env: Mapping[str, str] | None = None,
                  log_path: str | os.PathLike | None = None, cwd: str | os.PathLike | None = None,
                  ) -> subprocess.Popen:
    """Start ``cmd`` in a new session (its own process group), output to ``log_path`` (or inherited).
    From then on a SIGTERM to this process raises SystemExit, so a ``try: ... finally: stop_process``
    around the child stops it."""
    _exit_on_sigterm()
    out = open(log_path, "wb") if log_path is not None else None  # noqa: SIM115 - owned by the child
    try:
        return subprocess.Popen(list(cmd), env=dict(env) if env is not None else None, cwd=cwd,
                                stdout=out, stderr=subprocess.STDOUT if out else None,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    finally:
        if out is not None:
            out.close()


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """Stop a child started by ``start_process``: SIGINT to its group, then SIGTERM, then SIGKILL.

    Returns its exit code (negative for a signal, as ``Popen.returncode``).
    """
    if proc.poll() is not None:
        return proc.returncode
    for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            return proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
    return proc.wait()
