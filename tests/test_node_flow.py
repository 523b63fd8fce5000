"""The localizer node under load (random model, isolated domain): the input queue keeps the newest scans
and skips the rest before any work is spent on them, and the pipelined encoder waits for a slow
denoiser. The stages are held with gates, so the counts are exact whatever the host's speed."""

from __future__ import annotations

from clouds import DT, T0, cloud
from node_helpers import Feeder, Gate, idle, publish_each, stamp_of


def test_skip_to_newest_never_queues_and_never_encodes_skipped_scans(running):
    """While the worker encodes one scan, the queue keeps the newest MAX_PENDING scans and skips the
    rest, none of which is ever encoded."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from bevdiffloc_ros.localizer import MAX_PENDING

    graph, node, est = running
    burst = graph.node.create_publisher(PointCloud2, "/points",
                                        QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    graph.wait_until(lambda: burst.get_subscription_count() > 0, 60.0, "the node to subscribe")
    graph.wait_until(lambda: idle(node), 60.0, "the node to finish the earlier tests' scans")
    gate = Gate(est.code_batch)  # the encoder stage, which takes scans from the input queue
    est.code_batch = gate
    n = 15
    base = T0 + 200 * 10**9
    try:
        before = node.stats()
        gate.close()
        publish_each(graph, node, burst, [cloud(500, base)])
        graph.wait_until(lambda: len(gate.calls) == 1, 60.0, "the worker to start encoding the first scan")
        publish_each(graph, node, burst, [cloud(500 + i, base + i * DT) for i in range(1, n)])
        held, encoding = node.stats(), len(gate.calls)  # all n arrived while the first was being encoded
        gate.open()
        graph.wait_until(lambda: idle(node), 60.0,
                         lambda: f"the node to drain its queue (stats {node.stats()})")
        after = node.stats()
    finally:
        gate.open()
        est.code_batch = gate.fn
        graph.node.destroy_publisher(burst)
    assert held["frames_in"] - before["frames_in"] == n
    assert held["processed"] == before["processed"] and encoding == 1  # the worker was busy
    assert held["skipped"] - before["skipped"] == n - 1 - MAX_PENDING  # the newest MAX_PENDING wait
    assert after["processed"] - before["processed"] == 1 + MAX_PENDING
    assert after["skipped"] - before["skipped"] == n - 1 - MAX_PENDING
    assert sum(len(points_list) for points_list, in gate.calls) == 1 + MAX_PENDING  # skipped: never encoded


def test_pipelined_encoder_waits_for_a_slow_denoiser_and_skips_input_instead(running, poses):
    """Pipelining and back-pressure: while the denoiser localises one tuple the encoder prepares the
    next, and while that one waits for the denoiser the encoder takes no new scan, so the input skips
    scans instead of encoding tuples that would only be replaced; the newest scans are posed."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from bevdiffloc_ros.localizer import MAX_PENDING

    graph, node, est = running
    assert node.params.pipelined
    burst = graph.node.create_publisher(PointCloud2, "/points",
                                        QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    graph.wait_until(lambda: burst.get_subscription_count() > 0, 60.0, "the node to subscribe")
    graph.wait_until(lambda: idle(node), 60.0, "the node to finish the earlier tests' scans")
    encoder, denoiser = Gate(est.code_batch), Gate(est.estimate)
    est.code_batch, est.estimate = encoder, denoiser
    base = T0 + 300 * 10**9
    filling = [base + i * DT for i in range(4)]  # 0.0 .. 0.3 s: no full tuple yet
    first = base + 4 * DT  # 0.4 s: the tuple (0.0, 0.2, 0.4)
    k = 10
    stamps = [first + (i + 1) * DT // 5 for i in range(k)]  # then a 50 Hz sensor: 0.42 .. 0.60 s

    def state() -> str:
        return (f"stats {node.stats()}, encoder calls {len(encoder.calls)}, "
                f"denoiser calls {len(denoiser.calls)}")

    try:
        feed = Feeder(graph, node, burst)
        for i, stamp in enumerate(filling):
            feed.send(cloud(600 + i, stamp))
        start = len(poses)
        before = node.stats()
        denoiser.close()
        publish_each(graph, node, burst, [cloud(604, first)])
        graph.wait_until(lambda: len(denoiser.calls) == 1, 60.0,
                         lambda: f"the first tuple to reach the denoiser; {state()}")
        publish_each(graph, node, burst, [cloud(605, stamps[0])])  # encoded while the first is denoised
        graph.wait_until(lambda: node.stats()["processed"] == before["processed"] + 2, 60.0,
                         lambda: f"the second tuple to wait for the denoiser; {state()}")
        encoded = len(encoder.calls)
        publish_each(graph, node, burst, [cloud(606 + i, stamp) for i, stamp in enumerate(stamps[1:])])
        held, encoded_held = node.stats(), len(encoder.calls)
        denoiser.open()
        graph.wait_until(lambda: idle(node) and len(poses) >= start + 4, 60.0,
                         lambda: f"the node to pose the newest scans; {state()}, poses {len(poses) - start}")
        after = node.stats()
    finally:
        denoiser.open()
        est.code_batch, est.estimate = encoder.fn, denoiser.fn
        graph.node.destroy_publisher(burst)
    # one tuple in the denoiser, one waiting for it: the encoder took none of the later scans
    assert held["tuples_ready"] - held["tuples_done"] == 2
    assert held["processed"] == before["processed"] + 2 and encoded_held == encoded
    assert held["skipped"] - before["skipped"] == k - 1 - MAX_PENDING  # the newest MAX_PENDING waited
    assert after["processed"] - before["processed"] == 2 + MAX_PENDING
    assert after["skipped"] - before["skipped"] == k - 1 - MAX_PENDING
    # the two tuples, then the newest two scans (0.58: 0.38 -> 0.4, 0.18 -> 0.2; 0.60: 0.4, 0.2)
    assert [stamp_of(m) for m in poses.messages[start:]] == [first, stamps[0], stamps[-2], stamps[-1]]
    assert after["tuples_ready"] - before["tuples_ready"] == 4 == len(denoiser.calls)
