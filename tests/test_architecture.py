"""docs/ARCHITECTURE.md stays a true map: its picture (docs/scan_path.svg) is what
``python -m tools.draw_architecture`` draws today, and every path, module and link the page names exists.

Paths are the code spans that end in ``.py`` or hold a ``/``; one without a top folder may lie under
``bevdiffloc_core/`` or ``bevdiffloc_ros/`` (the page's convention). Left out: placeholders (``NAME``,
``OUT``, ``*``, ``<bag>``), ROS names (``/points``, ``sensor_msgs/msg/PointCloud2``) and the folders
that only a build or a run creates. Dotted names in the project's packages (``bevdiffloc_core.params``,
``tools.draw_architecture``) must be modules, packages or names defined at the top of one.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ARCHITECTURE.md"
SVG = ROOT / "docs" / "scan_path.svg"
COMMAND = "python -m tools.draw_architecture"
BASES = (ROOT, ROOT / "bevdiffloc_core", ROOT / "bevdiffloc_ros")
GENERATED = {"install", "build", "log", ".venv", "out", "runs", "data"}  # made by a build or a run
PACKAGES = ("bevdiffloc_core", "bevdiffloc_ros", "tools", "bench")
MODULE_NAME = re.compile(rf"(?<![\w.])(?:{'|'.join(PACKAGES)})(?:\.[a-z_][a-z0-9_]*)+(?![\w(])")


def _code_spans(text: str) -> list[str]:
    return re.findall(r"`([^`\n]+)`", text)


def _placeholder(part: str) -> bool:
    """``NAME``, ``convert_NAME.py``, ``OUT``: a word in capitals stands for a name."""
    return any(word.isupper() for word in part.split(".")[0].split("_"))


def _named_paths(text: str) -> set[str]:
    """The file and folder paths named in the page's code spans."""
    found = set()
    for span in _code_spans(text):
        for token in re.findall(r"[\w./*<>-]+", span):
            token = token.rstrip(".")
            if not ("/" in token or token.endswith(".py")) or token.startswith("/"):  # /points: a topic
                continue
            parts = [p for p in token.split("/") if p]
            if (not parts or re.search(r"[*<>]", token) or parts[0] in GENERATED
                    or "msg" in parts or "srv" in parts or any(_placeholder(p) for p in parts)):
                continue
            found.add(token)
    return found


def _missing_path(token: str) -> bool:
    return not any((base / token.rstrip("/")).exists() for base in BASES)


def _named_modules(text: str) -> set[str]:
    return {m.group(0) for span in _code_spans(text) for m in MODULE_NAME.finditer(span)}


def _is_module(name: str) -> bool:
    """A module or package of the project, or a name defined at the top of one."""
    path = ROOT.joinpath(*name.split("."))
    if path.with_suffix(".py").is_file() or (path / "__init__.py").is_file():
        return True
    parent = path.parent.with_suffix(".py")
    if not parent.is_file():
        parent = path.parent / "__init__.py"
    defined = rf"^(?:def |class )?{re.escape(path.name)}\b"
    return parent.is_file() and re.search(defined, parent.read_text(encoding="utf-8"), re.M) is not None


def test_the_committed_picture_is_the_one_the_script_draws(tmp_path):
    out = tmp_path / "scan_path.svg"
    run = subprocess.run([sys.executable, "-m", "tools.draw_architecture", "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, f"{COMMAND} failed:\n{run.stderr}"
    assert SVG.is_file(), f"docs/scan_path.svg is missing; run: {COMMAND}"
    assert out.read_text(encoding="utf-8") == SVG.read_text(encoding="utf-8"), (
        f"docs/scan_path.svg is not what tools/draw_architecture.py draws; run: {COMMAND}")


def test_the_picture_is_text_without_a_date():
    text = SVG.read_text(encoding="utf-8")
    assert "<text" in text and "<dc:date>" not in text
    assert "Localizer" in text and "MapStage" in text and "localize_frames" in text


def test_every_path_the_page_names_exists():
    paths = _named_paths(DOC.read_text(encoding="utf-8"))
    assert {"localizer.py", "mapping/stage.py", "docs/scan_path.svg"} <= paths
    missing = sorted(p for p in paths if _missing_path(p))
    where = ", ".join(str(b.relative_to(ROOT)) for b in BASES)
    assert not missing, f"docs/ARCHITECTURE.md names paths not found under {where}: {', '.join(missing)}"


def test_every_module_the_page_names_exists():
    modules = _named_modules(DOC.read_text(encoding="utf-8"))
    assert "tools.draw_architecture" in modules
    missing = sorted(m for m in modules if not _is_module(m))
    assert not missing, f"docs/ARCHITECTURE.md names modules that do not exist: {', '.join(missing)}"


def test_every_link_of_the_page_points_at_a_file():
    links = re.findall(r"\]\(([^)\s]+)\)", DOC.read_text(encoding="utf-8"))
    assert "scan_path.svg" in links
    missing = sorted(t for t in links if "://" not in t and not (DOC.parent / t.split("#")[0]).exists())
    assert not missing, f"docs/ARCHITECTURE.md links to files that do not exist: {', '.join(missing)}"


def test_the_finders_skip_placeholders_and_find_what_is_named():
    text = ("`datasets/NAME.py` `cli/convert_*` `OUT/<bag>/` `install/bevdiffloc_ros/lib/` `model.pt` "
            "`tools/map_eval.py`, `mapping/nowhere.py` `/ground_truth` `nav_msgs/msg/Odometry` "
            "`tests/test_NAME.py` `python -m tools.NAME` `bevdiffloc_core.params.PARAMS` "
            "`bevdiffloc_core.nowhere`")
    assert _named_paths(text) == {"tools/map_eval.py", "mapping/nowhere.py"}
    assert [p for p in sorted(_named_paths(text)) if _missing_path(p)] == ["mapping/nowhere.py"]
    assert _named_modules(text) == {"bevdiffloc_core.params", "bevdiffloc_core.nowhere"}
    assert _is_module("bevdiffloc_core.bags") and not _is_module("bevdiffloc_core.nowhere")
    assert _is_module("bevdiffloc_core.params.default_of")
    assert not _is_module("bevdiffloc_core.params.nowhere")
