"""Helpers of the localizer node tests: a random small checkpoint, the node on its own executor thread,
and ways to feed it and watch its state (never a sleep: every wait is on a state, with a deadline)."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import torch
from ros_helpers import Collector

from bevdiffloc_core.pointcloud import pointcloud_to_cdr


def random_checkpoint(path):
    """A random-init ``small`` checkpoint at ``path`` (seeded), with bounds around the test clouds."""
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    save_checkpoint(path, BEVDiffLoc(get_preset("small")), pose_stats=PoseCodec([0.0, 0.0], [30.0, 30.0]),
                    map_info={"frame_id": "map", "bounds": [-60.0, -60.0, 60.0, 60.0]})
    return path


@contextmanager
def node_running(graph, estimator, overrides):
    """A LocalizerNode with ``estimator`` and the parameter ``overrides`` on its own executor thread in
    ``graph``'s context; destroyed on exit."""
    from rclpy.parameter import Parameter

    from bevdiffloc_ros.executor import make_executor
    from bevdiffloc_ros.localizer import LocalizerNode

    torch.set_num_threads(1)
    node = LocalizerNode(estimator=estimator, context=graph.context,
                         parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    executor = make_executor(node, context=graph.context)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        executor.shutdown()
        node.destroy_node()


def matched(graph, collector: Collector) -> Collector:
    """``collector`` once its subscription has matched the node's publisher (a message published
    before that would never arrive)."""
    topic = collector.sub.topic_name
    graph.wait_until(lambda: collector.sub.get_publisher_count() > 0, 60.0, f"the node's {topic} publisher")
    return collector


def idle(node) -> bool:
    """Every scan that arrived was taken from the queue (or skipped), and every tuple localised."""
    s = node.stats()
    return s["processed"] + s["skipped"] == s["frames_in"] and s["tuples_done"] == s["tuples_ready"]


class Gate:
    """Stands in for one of the estimator's methods: records every call as it starts and, while
    closed, holds it until :meth:`open` (so a test sees the node's state with that stage busy)."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.calls: list[tuple] = []
        self._open = threading.Event()
        self._open.set()

    def close(self) -> None:
        self._open.clear()

    def open(self) -> None:
        self._open.set()

    def __call__(self, *args, **kwargs):
        self.calls.append(args)
        self._open.wait(120.0)
        return self.fn(*args, **kwargs)


def publish_each(graph, node, pub, messages) -> None:
    """Publish ``messages`` one after the other, each once the node has received the one before (the
    node's input queue, not the transport's history, decides what is kept)."""
    for msg in messages:
        target = node.stats()["frames_in"] + 1
        pub.publish(pointcloud_to_cdr(msg))
        graph.wait_until(lambda target=target: node.stats()["frames_in"] >= target, 60.0,
                         lambda target=target: f"the node to receive scan {target} (stats {node.stats()})")


class Feeder:
    """Publishes one message at a time and waits until the node has handled it (no skips)."""

    def __init__(self, graph, node, pub):
        self.graph, self.node, self.pub = graph, node, pub

    def send(self, msg) -> None:
        before = self.node.stats()
        data = msg if isinstance(msg, bytes) else pointcloud_to_cdr(msg)
        self.pub.publish(data)
        def handled() -> bool:  # taken from the queue (or skipped), and its tuple (if any) localised
            s = self.node.stats()
            return (s["processed"] + s["skipped"] > before["processed"] + before["skipped"]
                    and s["tuples_done"] == s["tuples_ready"])

        self.graph.wait_until(handled, 60.0,
                              lambda: f"the node to handle the message (stats {self.node.stats()})")


def stamp_of(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def features(est, clouds):
    from bevdiffloc_core.pointcloud import read_xyz

    return [est.encode(read_xyz(c)) for c in clouds]
