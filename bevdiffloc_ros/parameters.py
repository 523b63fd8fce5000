"""The node's ROS parameters, built from the core's one declaration (``bevdiffloc_core.params.PARAMS``).

Every entry of ``PARAMS`` is declared with its default, its one-line doc as the description, what it
allows as ``additional_constraints`` (``ros2 param describe``) and its ``read_only`` flag; the values the
node starts with (``-p``, ``--params-file``) are validated together, and an update is validated before it
applies (``LocalizerParams.validate``: the same rules and messages as the offline tools).
"""

from __future__ import annotations

from rclpy.node import Node

from bevdiffloc_core.params import PARAMS, LocalizerParams, default_of

__all__ = ["declare_parameters", "plain", "changes_of"]


def plain(value):
    """rclpy parameter values -> plain Python (arrays become lists of float)."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return [float(v) for v in value]
    return value


def declare_parameters(node: Node) -> LocalizerParams:
    """Declare every parameter of ``PARAMS`` on ``node``; returns the validated values it started with.

    Raises ParamError (a value is invalid) or rclpy's InvalidParameterTypeException (wrong type).
    """
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for p in PARAMS:
        desc = ParameterDescriptor(description=p.doc, additional_constraints=f"must be {p.allowed()}",
                                   read_only=p.read_only)
        values[p.name] = plain(node.declare_parameter(p.name, default_of(p.name), desc).value)
    params = LocalizerParams(**values)
    params.validate()
    return params


def changes_of(parameters) -> dict:
    """{name: plain value} of the localizer's parameters among rclpy ``Parameter`` objects."""
    names = LocalizerParams.names()
    return {p.name: plain(p.value) for p in parameters if p.name in names}
