"""The localizer's parameters as files and flags: the ROS 2 parameter file the node, the launch file and
the offline tools read (:func:`load_params_file`), the tools' flags (:func:`add_param_flags`,
:func:`params_from_args`: a flag overrides the file) and ``config/localizer.yaml`` itself, generated from
``params.PARAMS``::

    python -m bevdiffloc_core.param_files --write-yaml config/localizer.yaml   # --check compares
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bevdiffloc_core.params import _BY_NAME, OFFLINE_PARAMS, PARAMS, LocalizerParams, ParamError, default_of

__all__ = ["load_params_file", "add_param_flags", "params_from_args", "params_yaml", "check_type"]


def check_type(name: str, value, default, source: str):
    """``value`` with the type ROS would give the parameter (floats may not be written as ints)."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, float)
    elif isinstance(default, list):
        ok = isinstance(value, list) and all(isinstance(v, float) for v in value)
        value = list(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        kind = "a list of floats (write 0.0, not 0)" if isinstance(default, list) else (
            f"a {type(default).__name__}" + (" (write 1.0, not 1)" if isinstance(default, float) else ""))
        raise ParamError(f"parameter {name} = {value!r} in {source} is invalid: must be {kind}")
    return value


def load_params_file(path: str | Path, node_name: str = "localizer") -> dict:
    """Parameter values of a ROS 2 parameter file (``/**`` and ``[/]node_name`` sections, in file order).

    Returns {name: value} for the names set in the file (a subset of :class:`LocalizerParams`).
    Raises ParamError naming the file for a missing/unparsable file, an unknown name or a value of
    the wrong type (the same rule as ROS: a float must be written with a decimal point).
    """
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ParamError(f"parameter file {path} is not a mapping; expected '/**: ros__parameters: ...'")
    values: dict = {}
    for key, section in doc.items():
        if str(key).strip("/") not in ("**", node_name):
            continue
        params = (section or {}).get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(params, dict):
            raise ParamError(f"parameter file {path}: section {key!r} has no 'ros__parameters' mapping")
        for name, value in params.items():
            if name not in _BY_NAME:
                raise ParamError(f"unknown parameter {name} in {path}; known: {', '.join(_BY_NAME)}")
            values[name] = check_type(name, value, default_of(name), str(path))
    return values


def add_param_flags(parser: argparse.ArgumentParser, names=OFFLINE_PARAMS) -> None:
    """Add ``--params-file`` and one flag per parameter (``--num-samples`` for ``num_samples``...).

    Flags default to None (= the file's value, else the parameter's default); ``base_to_sensor``
    takes six numbers. Read them back with :func:`params_from_args`.
    """
    group = parser.add_argument_group(
        "localizer parameters",
        "the node's parameters (config/localizer.yaml); a flag overrides --params-file")
    group.add_argument("--params-file", type=Path, default=None,
                       help="ROS 2 parameter file of the localizer node, e.g. config/localizer.yaml")
    for name in names:
        p, default = _BY_NAME[name], default_of(name)
        flag = "--" + name.replace("_", "-")
        text = f"{p.doc} (default {default!r})"
        if p.type is bool:
            group.add_argument(flag, type=_parse_bool, default=None, metavar="true|false", help=text)
        elif p.type is list:
            group.add_argument(flag, type=float, nargs=len(default), default=None, metavar="V", help=text)
        else:
            metavar = "{" + ",".join(map(str, p.choices)) + "}" if p.choices else None
            group.add_argument(flag, type=p.type, default=None, metavar=metavar, help=text)


def _parse_bool(text: str) -> bool:
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def params_from_args(args: argparse.Namespace, names=OFFLINE_PARAMS) -> LocalizerParams:
    """Validated LocalizerParams: defaults, then ``args.params_file``, then the flags that were given."""
    values = load_params_file(args.params_file) if getattr(args, "params_file", None) else {}
    for name in names:
        flag = getattr(args, name, None)
        if flag is not None:
            values[name] = [float(v) for v in flag] if isinstance(flag, list) else flag
    params = LocalizerParams(**values)
    params.validate()
    return params


_YAML_HEADER = """\
# Default parameters of the bevdiffloc localizer node, generated from PARAMS in bevdiffloc_core/params.py:
# edit the table there, then run  python -m bevdiffloc_core.param_files --write-yaml config/localizer.yaml
# Use:  ros2 run bevdiffloc_ros localizer --ros-args --params-file config/localizer.yaml
#       ros2 launch bevdiffloc_ros localizer.launch.py   (this file, installed)
#       bag_to_poses BAG --out DIR --params-file config/localizer.yaml   (the same poses offline)
# "/**" applies to the node whatever its name or namespace. Floats must be written with a decimal point
# (ROS parameters are typed: `tuple_spacing: 1` would be an integer and is refused). Units: m, rad, s.
/**:
  ros__parameters:
"""


def _yaml_value(value) -> str:
    import yaml

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        mantissa, e, exponent = repr(value).partition("e")  # YAML 1.1 floats need a point: 1.0e-05
        return mantissa + ("" if "." in mantissa else ".0") + e + exponent
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(float(v)) for v in value) + "]"
    if isinstance(value, str) and (value == "" or yaml.safe_load(value) != value or ": " in value):
        return json.dumps(value)
    return str(value)


def params_yaml() -> str:
    """The text of ``config/localizer.yaml``: every parameter with its default, its doc as the comment."""
    lines = ((f"    {p.name}: {_yaml_value(p.default)}", p.doc) for p in PARAMS)
    return _YAML_HEADER + "".join(f"{line.ljust(36) if len(line) < 36 else line + '  '}# {doc}\n"
                                  for line, doc in lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bevdiffloc_core.param_files",
                                     description="Print or write the localizer's parameter file (PARAMS).")
    parser.add_argument("--write-yaml", type=Path, metavar="PATH",
                        help="write the ROS 2 parameter file there, e.g. config/localizer.yaml")
    parser.add_argument("--check", action="store_true",
                        help="with --write-yaml: write nothing, exit 1 when PATH differs from PARAMS")
    args = parser.parse_args(argv)
    text, path = params_yaml(), args.write_yaml
    if path is None:
        if args.check:
            parser.error("--check needs --write-yaml PATH")
        sys.stdout.write(text)
    elif args.check:
        if (path.read_text(encoding="utf-8") if path.is_file() else None) != text:
            print(f"{path} differs from PARAMS; run: python -m bevdiffloc_core.param_files --write-yaml "
                  f"{path}", file=sys.stderr)
            return 1
        print(f"{path} is up to date")
    else:
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
