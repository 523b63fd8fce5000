"""The node's ROS parameters, built from the core's one declaration (``bevdiffloc_core.params``).

Every field of ``LocalizerParams`` is declared with its default, its one-line description and
``read_only`` for the names in ``READ_ONLY``; the values the node starts with (``-p``,
``--params-file``) are validated together, and an update is validated before it applies.
"""

from __future__ import annotations

from rclpy.node import Node

from bevdiffloc_core.params import DESCRIPTIONS, READ_ONLY, LocalizerParams

__all__ = ["declare_parameters", "plain", "changes_of"]


def plain(value):
    """rclpy parameter values -> plain Python (arrays become lists of float)."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return [float(v) for v in value]
    return value


def declare_parameters(node: Node) -> LocalizerParams:
    """Declare every LocalizerParams field on ``node``; returns the validated values it started with.

    Raises ParamError (a value is invalid) or rclpy's InvalidParameterTypeException (wrong type).
    """
    from rcl_interfaces.msg import ParameterDescriptor

    defaults = LocalizerParams()
    values = {}
    for name in LocalizerParams.names():
        desc = ParameterDescriptor(description=DESCRIPTIONS.get(name, ""), read_only=name in READ_ONLY)
        values[name] = plain(node.declare_parameter(name, getattr(defaults, name), desc).value)
    params = LocalizerParams(**values)
    params.validate()
    return params


def changes_of(parameters) -> dict:
    """{name: plain value} of the localizer's parameters among rclpy ``Parameter`` objects."""
    names = LocalizerParams.names()
    return {p.name: plain(p.value) for p in parameters if p.name in names}
