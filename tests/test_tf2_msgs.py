"""tf2_msgs: Jazzy's TFMessage, from a sourced ROS install or built into .venv by ``make setup``.

* The type hash is the published Jazzy one (the generated type description, and what a publisher
  advertises to the graph), so the node's ``/tf`` is understood by any Jazzy tf2 listener.
* ``interfaces/build_tf2_msgs.py`` run again does nothing (``make setup`` stays seconds).
* A TFMessage published here is received by a second process with its own rclpy context, on a domain of
  this module's own (tests/ros_helpers.py).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip(
    "tf2_msgs.msg",
    reason="tf2_msgs is not importable: run `make setup` (it builds it into .venv from interfaces/tf2_msgs) "
           "or source a ROS 2 Jazzy install",
)

from rclpy.qos import QoSProfile  # noqa: E402
from ros_helpers import RosGraph, module_domain_id, start_process, stop_process  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "interfaces" / "build_tf2_msgs.py"
TYPE_NAME = "tf2_msgs/msg/TFMessage"
JAZZY_TYPE_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"

# The listener: its own process and rclpy context (ROS_DOMAIN_ID etc. from the environment it is given);
# waits for one TFMessage, then prints what it got and the publishers' advertised type hashes as JSON.
LISTENER = r"""
import json, sys, time
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from tf2_msgs.msg import TFMessage

topic, deadline_s = sys.argv[1], float(sys.argv[2])
ctx = Context()
rclpy.init(context=ctx)
node = rclpy.create_node("tf2_msgs_test_listener", context=ctx)
got = []
node.create_subscription(TFMessage, topic, got.append, QoSProfile(depth=100))
executor = SingleThreadedExecutor(context=ctx)
executor.add_node(node)
end = time.monotonic() + deadline_s
while not got and time.monotonic() < end:
    executor.spin_once(timeout_sec=0.05)
hashes = [str(i.topic_type_hash) for i in node.get_publishers_info_by_topic(topic)]
out = {"received": len(got), "hashes": hashes}
if got:
    t = got[0].transforms[0]
    out.update(n=len(got[0].transforms), frame_id=t.header.frame_id, child_frame_id=t.child_frame_id,
               sec=t.header.stamp.sec, nanosec=t.header.stamp.nanosec,
               translation=[t.transform.translation.x, t.transform.translation.y, t.transform.translation.z],
               rotation=[t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                         t.transform.rotation.w])
print(json.dumps(out), flush=True)
executor.shutdown()
node.destroy_node()
rclpy.shutdown(context=ctx)
"""


def _description_file() -> Path:
    """The imported tf2_msgs' installed type description, ``PREFIX/share/tf2_msgs/msg/TFMessage.json``."""
    import tf2_msgs

    module = Path(tf2_msgs.__file__).resolve()
    for prefix in module.parents:
        candidate = prefix / "share" / "tf2_msgs" / "msg" / "TFMessage.json"
        if candidate.is_file():
            return candidate
    pytest.fail(f"no share/tf2_msgs/msg/TFMessage.json above {module}")


def test_type_hash_is_jazzys():
    description = json.loads(_description_file().read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
    assert hashes[TYPE_NAME] == JAZZY_TYPE_HASH


def test_message_fields_and_type_support():
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    msg = TFMessage(transforms=[TransformStamped(child_frame_id="base_link")])
    assert msg.transforms[0].child_frame_id == "base_link"
    TFMessage.__class__.__import_type_support__()
    assert TFMessage.__class__._TYPE_SUPPORT is not None, "TFMessage's C type support did not load"


def test_setup_step_run_again_does_nothing():
    if sys.prefix == sys.base_prefix:
        pytest.skip(f"{sys.executable} is not a virtual environment's Python (the script builds into a venv)")
    check = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True,
                           timeout=300)
    assert check.returncode == 0, (
        "interfaces/build_tf2_msgs.py --check says a build is needed (run `make setup`):\n"
        f"{check.stdout}{check.stderr}")
    description = _description_file()
    before = description.stat().st_mtime_ns
    proc = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "nothing to" in proc.stdout, proc.stdout
    assert "building" not in proc.stdout, proc.stdout
    assert description.stat().st_mtime_ns == before, "the second run reinstalled tf2_msgs"


def test_a_tf_message_reaches_another_process(tmp_path):
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    t = TransformStamped()
    t.header.frame_id, t.child_frame_id = "map", "base_link"
    t.header.stamp.sec, t.header.stamp.nanosec = 1_700_000_000, 250_000_000
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = 1.5, -2.0, 0.25
    t.transform.rotation.z, t.transform.rotation.w = 0.6, 0.8
    msg = TFMessage(transforms=[t])

    graph = RosGraph(module_domain_id(__name__), "tf2_msgs_test_talker")
    try:
        pub = graph.node.create_publisher(TFMessage, "/tf", QoSProfile(depth=100))
        graph.node.create_timer(0.1, lambda: pub.publish(msg))  # until the listener has one
        log = tmp_path / "listener.txt"
        proc = start_process([sys.executable, "-c", LISTENER, "/tf", "120"], env=graph.env, log_path=log)
        try:
            graph.wait_until(lambda: proc.poll() is not None, timeout_s=180,
                             what=lambda: f"the listener to receive a TFMessage and exit; its output:\n"
                                          f"{log.read_text(errors='replace')[-3000:]}")
        finally:
            stop_process(proc)
    finally:
        graph.shutdown()

    text = log.read_text(errors="replace")
    assert proc.returncode == 0, text
    out = json.loads([line for line in text.splitlines() if line.startswith("{")][-1])
    assert out["received"] >= 1, f"the listener received nothing within its 120 s:\n{text}"
    assert out["n"] == 1
    assert (out["frame_id"], out["child_frame_id"]) == ("map", "base_link")
    assert (out["sec"], out["nanosec"]) == (1_700_000_000, 250_000_000)
    assert out["translation"] == [1.5, -2.0, 0.25]
    assert out["rotation"] == [0.0, 0.0, 0.6, 0.8]
    assert JAZZY_TYPE_HASH in out["hashes"], f"the publisher advertised {out['hashes']}"
