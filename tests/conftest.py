"""Fixtures of the localizer node tests that use the random model (test_localizer.py, test_node_flow.py):
``node_checkpoint``, ``running`` (one node per test module, on the module's own domain) and ``poses``.
A module that defines its own ``running`` (the shipped-model node tests) uses that one."""

from __future__ import annotations

import pytest
from node_helpers import matched, node_running, random_checkpoint
from ros_helpers import Collector, RosGraph, module_domain_id


@pytest.fixture(scope="module")
def node_checkpoint(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random_small.pt")


@pytest.fixture(scope="module")
def running(node_checkpoint, request):
    """(graph, node, estimator): a LocalizerNode with the random model on its own executor thread,
    reliable input QoS, on the test module's own domain."""
    from bevdiffloc_core.estimator import Estimator

    graph = RosGraph(module_domain_id(request.module.__name__), "localizer_test_helper")
    est = Estimator.from_checkpoint(node_checkpoint, threads=1)
    with node_running(graph, est, {"checkpoint": str(node_checkpoint), "qos": "reliable", "warn_period": 0.01,
                                   "diagnostics_period": 0.2, "relocalize_samples": 16,
                                   "relocalize_timeout": 120.0}) as node:
        yield graph, node, est
    graph.shutdown()


@pytest.fixture(scope="module")
def poses(running):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    return matched(running[0], Collector(running[0], PoseWithCovarianceStamped, "/pose"))
