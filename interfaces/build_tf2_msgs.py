#!/usr/bin/env python3
"""Make ``tf2_msgs`` (``tf2_msgs/msg/TFMessage``, what the node publishes on ``/tf``) importable in a venv.

tf2_msgs has no wheel on PyPI. ``make setup`` runs this after its pip installs:

* If ``from tf2_msgs.msg import TFMessage`` already works in the venv's Python as it is run (a sourced
  ROS 2 Jazzy install, or an earlier build from the same definition), it says which one and does nothing.
* Otherwise it installs the pinned build wheels (``interfaces/requirements-build.txt``, with
  ``requirements.txt`` as constraints), points the message wheels' exported CMake files at this
  machine's Python and numpy headers (the wheels name the folders of the machine they were built on),
  builds ``interfaces/tf2_msgs`` with CMake in ``build/tf2_msgs_venv`` and installs it into the venv
  (about 30 s on 2 cores), then checks the import and the type hash against the published Jazzy value.

The CMake and pip output goes to ``log/build_tf2_msgs.txt``; only a few lines of progress are printed.
Needs CMake >= 3.16, make and a C/C++ compiler (only when it builds). Standard library only.

    python interfaces/build_tf2_msgs.py [--venv PATH] [--force] [--check]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PACKAGE_DIR = HERE / "tf2_msgs"
BUILD_REQUIREMENTS = HERE / "requirements-build.txt"
CONSTRAINTS = ROOT / "requirements.txt"
BUILD_DIR = ROOT / "build" / "tf2_msgs_venv"
LOG_PATH = ROOT / "log" / "build_tf2_msgs.txt"
MARKER = Path("share") / "tf2_msgs" / "bevdiffloc_build.json"  # under the venv: what was built from what
TYPE_NAME = "tf2_msgs/msg/TFMessage"
# The type hash of tf2_msgs/msg/TFMessage in ROS 2 Jazzy (REP 2016, RIHS01).
JAZZY_TYPE_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
# Environment of a sourced ROS install or workspace: kept out of the build so that only the venv's
# generators, CMake packages and Python modules are used.
SOURCED_VARS = ("PYTHONPATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH", "COLCON_PREFIX_PATH",
                "AMENT_CURRENT_PREFIX", "ROS_DISTRO", "ROS_VERSION", "ROS_PYTHON_VERSION")

# Prints one JSON line: where tf2_msgs comes from and whether its type support loads.
PROBE = r"""
import json, sys
try:
    import tf2_msgs
    from tf2_msgs.msg import TFMessage
    TFMessage.__class__.__import_type_support__()
    loaded = TFMessage.__class__._TYPE_SUPPORT is not None
    print(json.dumps({"file": tf2_msgs.__file__, "type_support": loaded}))
except Exception as exc:
    print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
"""

# Prints the folders the exported CMake files must name on this machine.
INCLUDES = r"""
import json, sysconfig
import numpy
print(json.dumps({"python": sysconfig.get_paths()["include"], "numpy": numpy.get_include()}))
"""

# The manylinux build machine's folders, for any CPython 3.x: /opt/python/cp311-cp311/include/python3.11
# and /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include (numpy 1: numpy/core).
BUILD_HOST_PYTHON = re.compile(r"/opt/python/cp3\d+-cp3\d+t?/include/python3\.\d+t?")
BUILD_HOST_NUMPY = re.compile(
    r"/opt/python/cp3\d+-cp3\d+t?/lib/python3\.\d+t?/site-packages/numpy/(?:_core|core)/include")


class BuildError(RuntimeError):
    pass


def say(text: str) -> None:
    print(f"tf2_msgs: {text}", flush=True)


def source_digest() -> str:
    """SHA-1 of what the build is made from: the package's files and the pins (not their comments)."""
    h = hashlib.sha1()
    pins = sorted(line.split("#")[0].strip() for line in BUILD_REQUIREMENTS.read_text().splitlines())
    h.update("\n".join(p for p in pins if p).encode() + b"\0")
    files = [PACKAGE_DIR / "package.xml", PACKAGE_DIR / "CMakeLists.txt"]
    files += sorted((PACKAGE_DIR / "msg").glob("*.msg"))
    for path in files:
        h.update(str(path.relative_to(HERE)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in SOURCED_VARS}
    env.pop("PYTHONHOME", None)
    return env


def probe(python: Path, env: dict[str, str] | None = None) -> dict:
    proc = subprocess.run([str(python), "-c", PROBE], capture_output=True, text=True, env=env, timeout=120)
    lines = proc.stdout.strip().splitlines()
    try:
        return json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        return {"error": (proc.stderr.strip() or proc.stdout.strip() or f"exit {proc.returncode}")[-500:]}


def inside(path: str | Path, prefix: Path) -> bool:
    try:
        Path(path).resolve().relative_to(prefix.resolve())
        return True
    except ValueError:
        return False


def read_marker(venv: Path) -> dict:
    try:
        return json.loads((venv / MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def write_marker(venv: Path, content: dict) -> None:
    path = venv / MARKER
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=1) + "\n")


class Runner:
    """Runs the build's commands with their output appended to the log file."""

    def __init__(self, log_path: Path, env: dict[str, str]) -> None:
        self.log_path = log_path
        self.env = env
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log_path.write_text(f"build_tf2_msgs.py {time.strftime('%Y-%m-%d %H:%M:%S')}\n")

    def __call__(self, what: str, cmd: list[str], cwd: Path | None = None) -> None:
        with self.log_path.open("a") as log:
            log.write(f"\n== {what}\n$ {' '.join(cmd)}\n")
            log.flush()
            t0 = time.monotonic()
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                cwd=cwd, env=self.env).returncode
            log.write(f"== {what}: exit {rc} after {time.monotonic() - t0:.1f} s\n")
        if rc != 0:
            raise BuildError(f"{what} failed (exit {rc})")


def fix_cmake_paths(venv: Path, python: Path, env: dict[str, str]) -> int:
    """Rewrite the build machine's Python/numpy include folders in ``venv/share/*/cmake/*.cmake``.

    Idempotent (a fixed file no longer names them). Returns how many files were changed.
    """
    proc = subprocess.run([str(python), "-c", INCLUDES], capture_output=True, text=True, env=env, timeout=120)
    if proc.returncode != 0:
        raise BuildError(f"could not ask {python} for its include folders:\n{proc.stderr.strip()}")
    inc = json.loads(proc.stdout.strip().splitlines()[-1])
    if not (Path(inc["python"]) / "Python.h").is_file():
        raise BuildError(f"no Python.h in {inc['python']}: install the development headers of {python} "
                         "(e.g. the python3.X-dev package of its version)")
    changed = 0
    leftover: list[str] = []
    for path in sorted(venv.glob("share/*/cmake/*.cmake")):
        text = path.read_text()
        if "/opt/python/" not in text:
            continue
        new = BUILD_HOST_NUMPY.sub(lambda _m: inc["numpy"], text)
        new = BUILD_HOST_PYTHON.sub(lambda _m: inc["python"], new)
        if new != text:
            path.write_text(new)
            changed += 1
        if "/opt/python/" in new:
            leftover.append(str(path))
    if leftover:
        say(f"warning: {len(leftover)} CMake file(s) still name /opt/python/ (first: {leftover[0]})")
    return changed


def check_installed(venv: Path, python: Path, env: dict[str, str]) -> str:
    """The built package imports in the venv and its type hash is Jazzy's; returns the module's file."""
    found = probe(python, env)
    if "error" in found:
        raise BuildError(f"built, but `from tf2_msgs.msg import TFMessage` fails in {python}: "
                         f"{found['error']}")
    if not found.get("type_support"):
        raise BuildError(f"built, but TFMessage's type support does not load in {python}")
    if not inside(found["file"], venv):
        raise BuildError(f"built, but {python} imports tf2_msgs from {found['file']}, not from {venv}")
    desc = venv / "share" / "tf2_msgs" / "msg" / "TFMessage.json"
    try:
        hashes = {h["type_name"]: h["hash_string"] for h in json.loads(desc.read_text())["type_hashes"]}
    except (OSError, KeyError, json.JSONDecodeError) as exc:
        raise BuildError(f"built, but {desc} is missing or unreadable: {exc}") from exc
    if hashes.get(TYPE_NAME) != JAZZY_TYPE_HASH:
        raise BuildError(f"built, but the type hash of {TYPE_NAME} is {hashes.get(TYPE_NAME)}, not Jazzy's "
                         f"{JAZZY_TYPE_HASH}: interfaces/tf2_msgs/msg/TFMessage.msg differs from upstream")
    return found["file"]


def build(venv: Path, python: Path) -> None:
    for tool in ("cmake", "make"):
        if shutil.which(tool) is None:
            raise BuildError(f"`{tool}` is not installed (building tf2_msgs needs CMake >= 3.16, make and a "
                             "C/C++ compiler, e.g. `apt install cmake g++`)")
    if shutil.which("c++") is None and shutil.which("g++") is None and shutil.which("clang++") is None:
        raise BuildError("no C++ compiler found (building tf2_msgs needs one, e.g. `apt install g++`)")
    env = clean_env()
    run = Runner(LOG_PATH, env)
    t0 = time.monotonic()
    # Until the build has been checked, the marker says so: a failed or interrupted build is redone.
    write_marker(venv, {"source": str(PACKAGE_DIR), "digest": None, "state": "incomplete"})

    say(f"installing the pinned build wheels ({BUILD_REQUIREMENTS.relative_to(ROOT)}) into {venv}")
    pip = [str(python), "-m", "pip", "install", "-q", "-r", str(BUILD_REQUIREMENTS)]
    if CONSTRAINTS.is_file():
        pip += ["-c", str(CONSTRAINTS)]
    run("pip install", pip)

    n = fix_cmake_paths(venv, python, env)
    if n:
        say(f"pointed {n} exported CMake file(s) at this machine's Python and numpy headers")

    say(f"building {PACKAGE_DIR.relative_to(ROOT)} in {BUILD_DIR.relative_to(ROOT)} (about 30 s)")
    shutil.rmtree(BUILD_DIR, ignore_errors=True)  # a clean configure: the cache names one venv
    run("cmake configure", [
        "cmake", "-S", str(PACKAGE_DIR), "-B", str(BUILD_DIR),
        f"-DCMAKE_INSTALL_PREFIX={venv}", f"-DCMAKE_PREFIX_PATH={venv}", "-DBUILD_TESTING=OFF",
        f"-DPython3_EXECUTABLE={python}",
    ])
    run("cmake build", ["cmake", "--build", str(BUILD_DIR), "-j", str(max(1, min(os.cpu_count() or 2, 8)))])
    run("cmake install", ["cmake", "--install", str(BUILD_DIR)])

    where = check_installed(venv, python, env)
    write_marker(venv, {"source": str(PACKAGE_DIR), "digest": source_digest(), "state": "built",
                        "type_hash": JAZZY_TYPE_HASH, "built": time.strftime("%Y-%m-%dT%H:%M:%S")})
    say(f"built and installed in {time.monotonic() - t0:.0f} s: {where} "
        f"(type hash {JAZZY_TYPE_HASH[:15]}..., Jazzy's)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--venv", type=Path, default=None,
                    help="the virtual environment to build into (default: this interpreter's, sys.prefix)")
    ap.add_argument("--force", action="store_true", help="build even if tf2_msgs is importable already")
    ap.add_argument("--check", action="store_true",
                    help="only say whether a build is needed (exit 0: no, 1: yes); never builds")
    args = ap.parse_args(argv)

    if args.venv is None:
        if sys.prefix == sys.base_prefix:
            print(f"tf2_msgs: {sys.executable} is not a virtual environment's Python: run this with the "
                  "venv's python (.venv/bin/python) or give --venv", file=sys.stderr)
            return 2
        venv = Path(sys.prefix)
    else:
        venv = args.venv
    venv = venv.absolute()
    python = venv / "bin" / "python"
    if not python.exists():
        print(f"tf2_msgs: no {python}: --venv must name a virtual environment", file=sys.stderr)
        return 2

    reason = "--force"
    if not args.force:
        found = probe(python)  # as the venv is run here: a sourced ROS install's tf2_msgs counts
        if "error" in found:
            reason = f"not importable ({found['error']})"
        elif not found.get("type_support"):
            reason = f"{found['file']} imports but its type support does not load"
        elif not inside(found["file"], venv):
            say(f"using the installed tf2_msgs ({found['file']}); nothing to build")
            return 0
        else:
            marker = read_marker(venv)
            if not marker:
                say(f"already in the venv ({found['file']}, not built by this script); nothing to build")
                return 0
            if marker.get("digest") == source_digest():
                say(f"already built into the venv from interfaces/tf2_msgs ({found['file']}); nothing to do")
                return 0
            if marker.get("state") == "incomplete":
                reason = "the last build did not finish"
            else:
                reason = "interfaces/tf2_msgs or its pinned build wheels changed since the last build"
    if args.check:
        say(f"a build is needed: {reason}")
        return 1
    say(f"building it into {venv}: {reason}")
    try:
        build(venv, python)
    except BuildError as exc:
        print(f"tf2_msgs: FAILED: {exc}", file=sys.stderr)
        if LOG_PATH.is_file():
            tail = LOG_PATH.read_text(errors="replace").splitlines()[-15:]
            print("\n".join(f"  | {line}" for line in tail), file=sys.stderr)
            print(f"tf2_msgs: the full output is in {LOG_PATH}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
