"""``replay``: play a bag's topics into a ROS 2 graph at the recorded rate (rosbag2's ``ros2 bag play``
is not installable from PyPI; this covers what the localizer needs).

Messages are read through the core's bag opening (``bevdiffloc_core.bags.open_reader``: rosbags with
the package's typestore) and published as the raw CDR bytes stored in the bag (no
deserialisation; ROS 1 bags are converted to CDR), by rclpy publishers created for each topic's type.
Timing follows the bag's receive time: message ``k`` goes out ``(t_k - t_first) / rate`` seconds after
the start. ``/clock`` (rosgraph_msgs/Clock) carries the bag time, so nodes with ``use_sim_time:=true``
follow the bag. Cloud topics (sensor types) use sensor-data QoS (best effort, depth 5) unless
``--qos reliable``; other topics are reliable, ``/tf_static`` transient-local.

Examples::

    replay bags/sample_test                         # all topics, real time, /clock on
    replay bags/sample_test --rate 2 --loop --topics /points
    replay bags/sample_test --start 12.5 --wait-subscribers 1 --ros-args -r /points:=/velodyne_points

Large clouds between processes need the shared-memory profile (config/fastdds_shm.xml) in every
process: ``export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_shm.xml``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from bevdiffloc_core.bags import BagError, open_reader

__all__ = ["ReplayError", "ReplayOptions", "BagPlayer", "message_class", "plan", "main"]

SENSOR_TYPES = frozenset({
    "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/PointCloud", "sensor_msgs/msg/LaserScan",
    "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Imu",
})
CLOCK_TOPIC = "/clock"
_NS = 1_000_000_000


class ReplayError(ValueError):
    """The bag or an option cannot be played (the message names the bag/topic and the fix)."""


@dataclass
class ReplayOptions:
    """Playback settings (the same names as the command-line flags).

    rate: speed factor (2 = twice real time), > 0. loop: start again at the end (header stamps
    repeat, so subscribers see time jump back). start_offset_s: skip the first seconds of the bag.
    topics: topics to play (None = all). clock: publish /clock. clock_hz: /clock rate between
    messages. qos: "sensor_data" or "reliable" for sensor topics (clouds, scans, images, IMU).
    wait_subscribers: before playing, wait until this many subscribers are matched on every
    selected sensor topic (0 = do not wait), at most wait_timeout_s. loops: with loop, how many
    passes at most (None = until stopped).
    """

    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    topics: list[str] | None = None
    clock: bool = True
    clock_hz: float = 100.0
    qos: str = "sensor_data"
    wait_subscribers: int = 0
    wait_timeout_s: float = 30.0
    loops: int | None = None
    settle_s: float = 0.5
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ReplayError naming the bad option."""
        if not self.rate > 0:
            raise ReplayError(f"--rate must be > 0, got {self.rate}")
        if self.start_offset_s < 0:
            raise ReplayError(f"--start must be >= 0 seconds, got {self.start_offset_s}")
        if not self.clock_hz > 0:
            raise ReplayError(f"--clock-hz must be > 0, got {self.clock_hz}")
        if self.qos not in ("sensor_data", "reliable"):
            raise ReplayError(f"--qos must be 'sensor_data' or 'reliable', got {self.qos!r}")
        if self.wait_subscribers < 0:
            raise ReplayError(f"--wait-subscribers must be >= 0, got {self.wait_subscribers}")
        if self.loops is not None and self.loops < 1:
            raise ReplayError(f"--loops must be >= 1, got {self.loops}")


def message_class(msgtype: str):
    """The rclpy message class for a type name like ``sensor_msgs/msg/PointCloud2``.

    Raises ReplayError when the type's Python package is not installed.
    """
    parts = msgtype.split("/")
    if len(parts) == 2:  # ROS 1 style "pkg/Name"
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ReplayError(f"cannot parse message type {msgtype!r}; expected 'package/msg/Name'")
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise ReplayError(
            f"message type {msgtype!r} is not installed for Python ({exc}); install its interface "
            f"package (e.g. ros-jazzy-{pkg.replace('_', '-')}) or leave the topic out with --topics"
        ) from None


def plan(times_ns: list[int], *, rate: float = 1.0, loop: bool = False, loops: int | None = None,
         gap_s: float = 0.1) -> Iterator[tuple[float, int, int]]:
    """Wall-clock schedule of a playback, pure logic.

    times_ns: bag times of the messages to play, non-decreasing. Yields ``(wall_offset_s, index,
    pass)``: message ``index`` goes out ``wall_offset_s`` seconds after the start,
    ``(t_index - t_0) / rate`` in the first pass; with ``loop`` every further pass starts
    ``gap_s / rate`` after the previous one's last message. Stops after ``loops`` passes.
    """
    if not times_ns:
        return
    t0 = times_ns[0]
    span = (times_ns[-1] - t0) / _NS + gap_s
    n_pass = 0
    while True:
        base = n_pass * span / rate
        for i, t in enumerate(times_ns):
            yield base + (t - t0) / _NS / rate, i, n_pass
        n_pass += 1
        if not loop or (loops is not None and n_pass >= loops):
            return


class BagPlayer:
    """Publishes a bag's messages through ``node`` (an rclpy Node) following ``options``.

    Opening reads the bag's index, selects the topics and creates one publisher per topic; raises
    ReplayError for a missing/unreadable bag, an unknown topic or a type without Python bindings.
    """

    def __init__(self, node, bag: str | Path, options: ReplayOptions | None = None) -> None:
        from rclpy.qos import (
            DurabilityPolicy,
            QoSProfile,
            ReliabilityPolicy,
            qos_profile_sensor_data,
        )

        self.node = node
        self.options = options or ReplayOptions()
        self.options.validate()
        self.path = Path(bag)
        if not self.path.exists():
            raise ReplayError(f"bag {str(self.path)!r} does not exist; pass a rosbag2 folder, .mcap or .bag")
        try:  # the core's bag opening: the package's typestore, its list of read errors
            self._reader = open_reader(self.path)
        except BagError as exc:
            raise ReplayError(f"{exc}; pass a rosbag2 folder, .mcap or .bag") from exc
        all_topics = {c.topic: c.msgtype for c in self._reader.connections}
        wanted = self.options.topics
        if wanted:
            missing = [t for t in wanted if t not in all_topics]
            if missing:
                self.close()
                raise ReplayError(
                    f"bag {str(self.path)!r} has no topic {', '.join(missing)} "
                    f"(topics: {', '.join(sorted(all_topics))})"
                )
        self.start_ns = self._reader.start_time + round(self.options.start_offset_s * _NS)
        if self.start_ns > self._reader.end_time:
            length = (self._reader.end_time - self._reader.start_time) / _NS
            self.close()
            raise ReplayError(
                f"--start {self.options.start_offset_s} s is past the end of bag {str(self.path)!r} "
                f"({length:.2f} s long)"
            )
        self.topics = {t: m for t, m in all_topics.items() if not wanted or t in wanted}
        self._connections = [c for c in self._reader.connections if c.topic in self.topics]
        self.publishers = {}
        self.sensor_topics = []
        for topic, msgtype in sorted(self.topics.items()):
            cls = message_class(msgtype)
            if msgtype in SENSOR_TYPES:
                qos = (qos_profile_sensor_data if self.options.qos == "sensor_data"
                       else QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
                self.sensor_topics.append(topic)
            elif topic == "/tf_static":
                qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            else:
                qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            self.publishers[topic] = node.create_publisher(cls, topic, qos)
        self.clock_pub = None
        if self.options.clock:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=10))
        self.counts = {t: 0 for t in self.topics}
        self.passes = 0

    # -- reading
    def _messages(self) -> list[tuple[str, int, bytes]]:
        """(topic, bag time ns, CDR bytes) of the selected topics from the start offset on."""
        out = []
        for conn, t, raw in self._reader.messages(connections=self._connections, start=self.start_ns):
            data = bytes(raw) if self._reader.is2 else bytes(
                self._reader.typestore.ros1_to_cdr(raw, conn.msgtype))
            out.append((conn.topic, int(t), data))
        return out

    def wait_for_subscribers(self, stop: threading.Event | None = None) -> bool:
        """Block until every sensor topic has ``wait_subscribers`` subscribers (or the timeout).

        Returns True when they are there; then waits ``settle_s`` more so both sides have matched.
        """
        need = self.options.wait_subscribers
        topics = self.sensor_topics or list(self.publishers)
        if need <= 0 or not topics:
            return True
        deadline = time.monotonic() + self.options.wait_timeout_s
        while time.monotonic() < deadline and not (stop and stop.is_set()):
            if all(self.publishers[t].get_subscription_count() >= need for t in topics):
                time.sleep(self.options.settle_s)
                return True
            time.sleep(0.02)
        return False

    def _publish_clock(self, t_ns: int) -> None:
        if self.clock_pub is None:
            return
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        self.clock_pub.publish(Clock(clock=Time(sec=t_ns // _NS, nanosec=t_ns % _NS)))

    def play(self, stop: threading.Event | None = None, progress: Callable[[int], None] | None = None,
             ) -> dict[str, int]:
        """Publish the messages on schedule until the end (or ``stop`` is set); returns counts per topic."""
        import rclpy

        msgs = self._messages()
        times = [t for _, t, _ in msgs]
        tick = 1.0 / self.options.clock_hz
        start = time.monotonic()
        last_pass = -1
        for offset, i, n_pass in plan(times, rate=self.options.rate, loop=self.options.loop,
                                      loops=self.options.loops):
            if n_pass != last_pass:
                last_pass, self.passes = n_pass, n_pass + 1
            topic, t_ns, data = msgs[i]
            prev_t = times[i - 1] if i > 0 else t_ns
            # Sleep until due, publishing /clock ticks in between (bag time advancing with the wall).
            while True:
                if (stop is not None and stop.is_set()) or not rclpy.ok(context=self.node.context):
                    return dict(self.counts)
                remaining = start + offset - time.monotonic()
                if remaining <= 0:
                    break
                time.sleep(min(remaining, tick))
                remaining = start + offset - time.monotonic()
                bag_now = t_ns - round(max(remaining, 0.0) * self.options.rate * _NS)
                if remaining > 0 and prev_t < bag_now < t_ns:
                    self._publish_clock(bag_now)
            self._publish_clock(t_ns)
            self.publishers[topic].publish(data)
            self.counts[topic] += 1
            if progress is not None:
                progress(1)
        return dict(self.counts)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until reliable subscribers acknowledged everything published (True), at most
        ``timeout_s`` per publisher: a process that exits right after its last publish can otherwise
        take the last messages with it. Best-effort publishers return at once."""
        from rclpy.duration import Duration

        pubs = [*self.publishers.values(), *([self.clock_pub] if self.clock_pub is not None else [])]
        acked = [pub.wait_for_all_acked(Duration(seconds=timeout_s)) for pub in pubs]  # wait for each
        return all(acked)

    def total(self) -> int:
        """Messages one pass publishes (from the start offset on)."""
        return sum(1 for _ in self._reader.messages(connections=self._connections, start=self.start_ns))

    def close(self) -> None:
        """Close the bag (publishers belong to the node)."""
        if getattr(self._reader, "stack", None) is not None:
            self._reader.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="replay", description=__doc__.split("\n\n")[0],
        epilog="ROS arguments go after --ros-args (e.g. -r /points:=/lidar). See config/fastdds_shm.xml "
               "for large clouds.")
    p.add_argument("bag", help="rosbag2 folder, .mcap file or ROS 1 .bag")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1 = recorded rate)")
    p.add_argument("--loop", action="store_true", help="start again at the end (stamps jump back)")
    p.add_argument("--loops", type=int, default=None, help="with --loop: stop after this many passes")
    p.add_argument("--start", type=float, default=0.0, metavar="SECONDS",
                   help="skip the first SECONDS of the bag")
    p.add_argument("--topics", nargs="+", default=None, help="topics to play (default: all)")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    p.add_argument("--clock-hz", type=float, default=100.0, help="/clock rate between messages")
    p.add_argument("--qos", choices=("sensor_data", "reliable"), default="sensor_data",
                   help="QoS of sensor topics (clouds): sensor_data = best effort (default), reliable")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="wait until N subscribers are matched on the cloud topics before playing")
    p.add_argument("--wait-timeout", type=float, default=30.0, help="longest wait for subscribers, s")
    p.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true",
                   help="no progress (a bar on a terminal, a line every 5 s otherwise)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``replay``; returns the exit code (2 for bad arguments or an unreadable bag)."""
    import rclpy
    from rclpy.utilities import remove_ros_args

    full = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(["replay"] + full)[1:])
    options = ReplayOptions(rate=args.rate, loop=args.loop, loops=args.loops, start_offset_s=args.start,
                            topics=args.topics, clock=not args.no_clock, clock_hz=args.clock_hz,
                            qos=args.qos, wait_subscribers=args.wait_subscribers,
                            wait_timeout_s=args.wait_timeout)
    try:
        options.validate()
    except ReplayError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    rclpy.init(args=["replay"] + full)
    node = rclpy.create_node("bag_replay")
    player = None
    try:
        try:
            player = BagPlayer(node, args.bag, options)
        except ReplayError as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 2
        log = node.get_logger()
        log.info(f"playing {args.bag}: topics {', '.join(sorted(player.topics))} at rate {args.rate}"
                 f"{' (loop)' if args.loop else ''}, sensor QoS {args.qos}, /clock "
                 f"{'off' if args.no_clock else 'on'}")
        if options.wait_subscribers and not player.wait_for_subscribers():
            log.warning(f"fewer than {options.wait_subscribers} subscriber(s) on "
                        f"{', '.join(player.sensor_topics)} after {options.wait_timeout_s} s; playing anyway")
        from bevdiffloc_core.progress import progress as progress_bar

        total = None if args.loop else player.total()
        with progress_bar(total=total, unit="msg", desc="replay", disable=args.quiet) as bar:
            started = time.monotonic()
            counts = player.play(progress=bar.update)
        elapsed = time.monotonic() - started
        if not player.flush():
            log.warning("some reliable subscribers did not acknowledge the last messages within 2 s")
        summary = ", ".join(f"{t}: {n}" for t, n in sorted(counts.items()))
        log.info(f"published {sum(counts.values())} messages in {elapsed:.1f} s ({summary})")
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if player is not None:
            player.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
