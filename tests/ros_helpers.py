"""Shared utilities for the ROS tests: one isolated graph per test module (REFERENCE §10).

* ``module_domain_id(name)``: a ROS_DOMAIN_ID of its own per test module (and per pytest process),
  so parallel runs do not hear each other; discovery stays on this machine
  (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and uses the shared-memory profile.
* ``RosGraph``: an rclpy context in this process joined to that domain, with a helper node and an
  executor; ``wait_until`` spins it until a condition holds and fails naming what it waited for at a
  generous deadline (discovery takes 0.1-2.7 s); tests wait on states like this, never on a time.
* Child processes start in their own session and are stopped with SIGINT to the process group
  (``bevdiffloc_ros.procs``).
"""

from __future__ import annotations

import os
import time
import zlib
from collections.abc import Callable

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from bevdiffloc_ros.procs import ros_env, start_process, stop_process

__all__ = ["module_domain_id", "RosGraph", "ros_env", "start_process", "stop_process", "Collector"]


def module_domain_id(name: str) -> int:
    """A domain id in 1..100 derived from the module name and this process id."""
    return 1 + (zlib.crc32(name.encode()) ^ os.getpid()) % 100


class RosGraph:
    """An rclpy context on an isolated domain, plus one helper node and its executor.

    The environment the middleware reads at start (discovery range, Fast DDS profile) is set in
    ``os.environ`` for the lifetime of the graph and restored by ``shutdown``.
    """

    def __init__(self, domain_id: int, node_name: str = "test_helper") -> None:
        self.domain_id = domain_id
        self.env = ros_env(domain_id)
        self._saved = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        """Spin the executor until ``predicate()`` is true or ``timeout_s`` passes; returns the predicate."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return bool(predicate())
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 60.0,
                   what: str | Callable[[], str] = "the condition") -> None:
        """Spin the executor until ``predicate()`` is true; AssertionError naming ``what`` (a text, or a
        callable giving one, e.g. the state at the deadline) when ``timeout_s`` passes first."""
        if not self.spin_until(predicate, timeout_s):
            text = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {text}")

    def spin_for(self, seconds: float) -> None:
        """Spin for a fixed time (used only to let in-flight messages arrive, never to measure)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def shutdown(self) -> None:
        """Destroy the node, shut the context down and restore the environment."""
        self.executor.shutdown()
        self.node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Collector:
    """Subscribes ``msg_type`` on ``topic`` in ``graph`` and keeps every message (raw bytes if raw)."""

    def __init__(self, graph: RosGraph, msg_type, topic: str, qos=None, raw: bool = False) -> None:
        from rclpy.qos import QoSProfile

        self.messages: list = []
        self.sub = graph.node.create_subscription(
            msg_type, topic, self.messages.append, qos if qos is not None else QoSProfile(depth=100), raw=raw)

    def __len__(self) -> int:
        return len(self.messages)
