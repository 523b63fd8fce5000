"""``localizer``: the ROS 2 node. PointCloud2 in (``points``), PoseWithCovarianceStamped out (``pose``).

    ros2 run bevdiffloc_ros localizer --ros-args -p checkpoint:=/path/model.pt -r points:=/velodyne_points
    ros2 run bevdiffloc_ros localizer --ros-args --params-file config/localizer.yaml

Every scan's pose is the pose of ``base_frame`` in ``map_frame`` at the scan's stamp. What a scan
becomes is decided by the core's ``bevdiffloc_core.localizer.Localizer``, the object ``bag_to_poses``
and ``evaluate`` use: this node only deserialises, feeds and publishes. Parameters:
``bevdiffloc_core.params`` (validated at start and for every ``ros2 param set``).

Executor: ``executor.LocalizerExecutor`` runs the subscription, timers and parameter services in
the spinning thread and only the ``relocalize`` service (which waits for the next scan) in a
thread of its own. Counters and ``/diagnostics``: ``diagnostics``. After the warm-up the start-up
heap (torch, rclpy, the model: about 200,000 objects) is moved out of the garbage collector's
reach (``gc.freeze``); a full collection over it took 94-195 ms, long enough to stall a scan.

Threads: the subscription only stores the raw message in a queue of at most ``MAX_PENDING`` (2) scans
(``MAX_PENDING_TRACKING``, 8, while tracking, where a scan is cheap and only the model check is long)
and wakes a worker; when inference is slower than the input, the oldest unprocessed scan is dropped
(``skipped``, never decoded): the queue never grows. With ``pipelined`` (default) the worker decodes
and codes (``Localizer.prepare``) and a second worker places the ready scan (``Localizer.finish``), so
scan k + 1 is coded while scan k is denoised or registered; while a scan waits for the second worker
the first takes no new one (back-pressure). While tracking, the model check runs on a third thread
(the core's ``localizer-check``) and a scan ``model_check_delay`` later takes its answer. A later
tuple that wants a skipped scan uses its nearest neighbour within ``tuple_fallback_tolerance``
(``substituted``). Bad input gets a rate-limited warning
naming the problem; the scan is skipped and the node goes on.

Outputs (messages: ``messages``): ``pose`` (reliable, depth 10), ``verified_pose``, ``hypotheses``,
optionally every pose on ``initialpose_topic``; service ``relocalize`` (std_srvs/Trigger): the next
scan with a tuple gets a global step with ``relocalize_samples`` samples, published on
``initialpose_topic`` (amcl's seed topic); ``/diagnostics`` every ``diagnostics_period`` s and a status
line every ``log_period`` s (frames in and out, skips, rejections, latency p50/p95, confidence).
Flagged estimates (outside the trained area, low confidence) get an inflated covariance and a warning.
"""

from __future__ import annotations

import os

# OpenMP threads that sleep at barriers instead of spinning, unless the user chose otherwise: on a
# robot the node shares its cores with drivers, and spinning threads that compete for cores make
# multi-threaded stages many times slower (measured). Must be set before torch loads OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import collections
import gc
import sys
import threading
import time
from dataclasses import dataclass

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from bevdiffloc_core.localizer import (
    BAD_CLOUD,
    BUFFERING,
    INTERNAL_ERROR,
    POSE,
    REJECTED,
    Result,
    load_localizer,
    stamp_ns_of,
)
from bevdiffloc_core.mapping.remote import RemoteVerifier
from bevdiffloc_core.params import LocalizerParams, ParamError, checkpoint_path
from bevdiffloc_ros.diagnostics import Counters, RateLimiter, buffer_warning, diagnostic_status, flag_warning
from bevdiffloc_ros.executor import make_executor
from bevdiffloc_ros.messages import diagnostics_message
from bevdiffloc_ros.outputs import NodeOutputs
from bevdiffloc_ros.parameters import changes_of, declare_parameters

__all__ = ["LocalizerNode", "main"]

NODE_NAME = "localizer"
MAX_PENDING = 2  # scans waiting for the worker; more: the oldest is skipped
# While tracking against a map a scan takes a few tens of ms, and the model check (about once a second)
# a few hundred: a deeper queue carries the scans that arrive during a check instead of skipping them,
# and drains within a few scans after it (at 20 Hz, 8 scans are 0.4 s).
MAX_PENDING_TRACKING = 8


@dataclass
class _Request:
    """A pending relocalisation request; the worker fills ``outcome`` and sets ``done``."""

    done: threading.Event
    outcome: Result | None = None


class LocalizerNode(Node):
    """The localizer node (see the module docstring). ``estimator``: a model to use instead of loading
    ``checkpoint`` (tests share one); ``node_kwargs`` go to rclpy's Node (``context``, ``cli_args``...).
    Raises ParamError for an invalid parameter (named), CheckpointError for an unloadable checkpoint.
    """

    def __init__(self, estimator=None, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self.params = declare_parameters(self)
        if estimator is None:
            self.checkpoint_path = str(checkpoint_path(self.params.checkpoint))
        else:
            self.checkpoint_path = self.params.checkpoint or "(estimator given in-process)"
        self.localizer = load_localizer(self.params, estimator, warmup=self.params.warmup)
        self.estimator, self.verifier = self.localizer.model, self.localizer.verifier
        if self.verifier is None:
            self.get_logger().info("map: none; publishing the model's poses, unverified")
        else:
            m = self.verifier.matcher
            where = ""
            if isinstance(self.verifier, RemoteVerifier):
                where = f", registered in process {self.verifier.pid}"
                self.verifier.log = self.get_logger().warning  # a restart of that process is told here
            self.get_logger().info(f"map: {m.map.path} ({len(m.map):,} points, prepared in "
                                   f"{m.build_seconds:.1f} s{where}); "
                                   f"tracking {'on' if self.params.tracking else 'off'}")
        self._log_parameters()
        if self.params.warmup:
            beside = " (beside the map's build)" if self.verifier is not None else ""
            self.get_logger().info(f"model warmed up in {self.localizer.warmup_seconds:.2f} s{beside}")
        # objects alive now (modules, the model) live as long as the node: keep them out of the
        # collector's full passes, which would otherwise stall a scan for 0.1-0.2 s every few seconds
        gc.collect()
        gc.freeze()

        # state shared by the subscription, the worker and the timers
        self.counters = Counters()
        self._lock = self.counters.lock
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending: collections.deque[tuple[bytes, float, int]] = collections.deque()
        self._ready: tuple[Result, float, _Request | None] | None = None  # for the denoise worker
        self._ready_wake = threading.Event()
        self._slot_free = threading.Event()  # no tuple is waiting for the denoiser
        self._slot_free.set()
        self._request: _Request | None = None
        self.last_outcome: Result | None = None
        self._warn = RateLimiter(self.params.warn_period)

        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        self._cloud_type = PointCloud2
        qos_in = (qos_profile_sensor_data if self.params.qos == "sensor_data"
                  else QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timers_group = MutuallyExclusiveCallbackGroup()
        self.outputs = NodeOutputs(self, lambda: self.params, self.verifier, self._timers_group, steady)
        if isinstance(self.verifier, RemoteVerifier):
            self.verifier.matcher.release_points()  # published; the map's process registers to its own
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
        self._input_group = MutuallyExclusiveCallbackGroup()
        self.subscription = self.create_subscription(PointCloud2, self.params.input_topic, self._on_cloud,
                                                     qos_in, raw=True, callback_group=self._input_group)
        self.service = self.create_service(Trigger, "relocalize", self._on_relocalize,
                                           callback_group=ReentrantCallbackGroup())
        self.create_timer(self.params.diagnostics_period, self._publish_diagnostics,
                          callback_group=self._timers_group, clock=steady)
        self.create_timer(self.params.log_period, self._log_status, callback_group=self._timers_group,
                          clock=steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._worker = threading.Thread(target=self._work, name="localizer-worker", daemon=True)
        self._worker.start()
        self._denoiser = None
        if self.params.pipelined:
            self._denoiser = threading.Thread(target=self._denoise_work, name="localizer-denoiser",
                                              daemon=True)
            self._denoiser.start()
        self.get_logger().info(
            f"listening on {self.subscription.topic_name} ({self.params.qos}), publishing "
            f"{self.outputs.pose_pub.topic_name} in frame {self.params.map_frame!r}")

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, parameters: list[Parameter]):
        from rcl_interfaces.msg import SetParametersResult

        changes = changes_of(parameters)
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = self.params.replace(**changes)
        except ParamError as exc:
            self.get_logger().warning(f"rejected parameter update: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            try:
                self.localizer.set_params(new)  # refuses what this model cannot do, changing nothing
            except ParamError as exc:
                self.get_logger().warning(f"rejected parameter update: {exc}")
                return SetParametersResult(successful=False, reason=str(exc))
            self.params = new
            self._warn.period_s = new.warn_period
        self.get_logger().info("parameters updated: " + ", ".join(f"{k}={v!r}" for k, v in changes.items()))
        return SetParametersResult(successful=True)

    def _log_parameters(self) -> None:
        p = self.params
        lines = [f"checkpoint: {self.checkpoint_path}"]
        lines += [f"{name}: {getattr(p, name)!r}" for name in LocalizerParams.names() if name != "checkpoint"]
        self.get_logger().info("parameters:\n  " + "\n  ".join(lines))

    # ------------------------------------------------------------------ input and worker
    def _on_cloud(self, raw: bytes) -> None:
        now = time.monotonic()
        c = self.counters
        with self._lock:
            index = c.frames_in  # the scan's position in the stream (tuple_spacing_frames)
            c.frames_in += 1
            c.last_input = now
            if len(self._pending) >= (MAX_PENDING_TRACKING if self.localizer.sequential else MAX_PENDING):
                self._pending.popleft()
                c.skipped += 1
            self._pending.append((raw, now, index))
        self._wake.set()

    def _work(self) -> None:
        while not self._stop.is_set():
            if not self._wake.wait(timeout=0.1):
                continue
            # back-pressure (pipelined): while a tuple still waits for the denoiser, encoding the next
            # scan would only replace it; the scan stays queued (the newest two are kept) instead
            if not self._slot_free.wait(timeout=0.1):
                continue
            with self._lock:
                item = self._pending.popleft() if self._pending else None
                if not self._pending:
                    self._wake.clear()
            if item is not None:
                try:
                    self._handle(*item)
                finally:
                    self.counters.add("processed")

    def _denoise_work(self) -> None:
        """Second stage of the pipelined node: localise the newest READY tuple, then publish."""
        while not self._stop.is_set():
            if not self._ready_wake.wait(timeout=0.1):
                continue
            with self._lock:
                item, self._ready = self._ready, None
                self._ready_wake.clear()
                self._slot_free.set()
            if item is not None:
                self._finish(*item)

    def _warn_once(self, key: str, text: str) -> None:
        ok, held = self._warn.allow(key)
        if ok:
            more = f" ({held} more like this since the last warning)" if held else ""
            self.get_logger().warning(f"{text}{more}")

    def _handle(self, raw: bytes, arrival: float, index: int) -> None:
        """Deserialise and feed one scan (first stage): counted, warned or handed to the denoiser."""
        from rclpy.serialization import deserialize_message

        try:
            msg = deserialize_message(raw, self._cloud_type)
        except Exception as exc:  # noqa: BLE001 - any undecodable message is skipped, never fatal
            self.counters.reject(BAD_CLOUD)
            self._warn_once(BAD_CLOUD, f"skipped a message on {self.subscription.topic_name} that is not a "
                            f"valid PointCloud2 ({len(raw)} bytes): {exc}")
            return
        request = self._request
        samples = self.params.relocalize_samples if request is not None else None
        try:
            with self._lock:
                localizer = self.localizer
            outcome = localizer.prepare_cloud(msg, index, num_samples=samples)
        except Exception as exc:  # noqa: BLE001 - a failing scan must not stop the node
            self.counters.reject(INTERNAL_ERROR)
            self._warn_once(INTERNAL_ERROR, f"scan at {stamp_ns_of(msg)} ns failed: {exc!r}; skipped")
            return
        self.last_outcome = outcome
        self._buffer_event(outcome)
        if outcome.kind == REJECTED:
            self._reject(outcome)
            return
        if outcome.kind == BUFFERING:
            self.counters.add("buffering")
            return
        self.counters.add("tuples_ready")
        if self._denoiser is None:
            self._finish(outcome, arrival, request)
            return
        with self._lock:  # the slot is free (back-pressure in _work): hand the tuple over
            self._ready = (outcome, arrival, request)
            self._slot_free.clear()
        self._ready_wake.set()

    def _buffer_event(self, outcome: Result) -> None:
        warning = buffer_warning(outcome)
        if warning is not None:
            self.counters.add("resets")
            self._warn_once(*warning)

    def _finish(self, outcome: Result, arrival: float, request: _Request | None) -> None:
        """Localise a READY result and publish it (or count why not)."""
        try:
            with self._lock:
                localizer = self.localizer
            result = localizer.finish(outcome)
        except Exception as exc:  # noqa: BLE001 - a failing scan must not stop the node
            self.counters.reject(INTERNAL_ERROR)
            self._warn_once(INTERNAL_ERROR, f"scan at {outcome.stamp_ns} ns failed: {exc!r}; skipped")
        else:
            self.last_outcome = result
            if result.kind == REJECTED:
                self._reject(result)
            elif result.kind == POSE:
                self._publish(result, arrival, request)
            else:  # BUFFERING: the track was lost before the stream had a full tuple
                self.counters.add("buffering")
        finally:
            self.counters.add("tuples_done")

    def _reject(self, outcome: Result) -> None:
        self.counters.reject(outcome.reason)
        self._warn_once(outcome.reason, f"skipped scan at {outcome.stamp_ns} ns on "
                        f"{self.subscription.topic_name}: {outcome.reason}: {outcome.detail}")

    def _publish(self, outcome: Result, arrival: float, request: _Request | None) -> None:
        self.outputs.publish(outcome, initialpose=request is not None)
        self.counters.published(time.monotonic() - arrival, outcome.estimate.confidence, bool(outcome.flags),
                                not outcome.exact_tuple, outcome)
        if request is not None:
            request.outcome = outcome
            self._request = None
            request.done.set()
        if outcome.flags:
            bounds = self.estimator.map_info.get("bounds")
            self._warn_once("flagged", flag_warning(outcome, bounds, self.params))

    # ------------------------------------------------------------------ relocalisation
    def _on_relocalize(self, request, response):
        req = _Request(threading.Event())
        self._request = req
        self.localizer.request_global()  # with a map: a global step, whatever the track says
        timeout = self.params.relocalize_timeout
        if req.done.wait(timeout):
            est = req.outcome.estimate
            response.success = True
            response.message = (f"relocalised with {req.outcome.num_samples} samples at stamp "
                                f"{req.outcome.stamp_ns} ns: x={est.x:.2f} y={est.y:.2f} yaw={est.yaw:.3f} "
                                f"confidence={est.confidence:.2f}"
                                + ("" if req.outcome.verified is None else
                                   f", {'verified' if req.outcome.verified else 'unverified'} by the map")
                                + "; published on "
                                f"{self.outputs.initialpose_pub.topic_name}")
        else:
            if self._request is req:
                self._request = None
            response.success = False
            response.message = (f"no scan was localised within {timeout:g} s (is "
                                f"{self.subscription.topic_name} publishing, and has the tuple buffer "
                                "filled?)")
        return response

    # ------------------------------------------------------------------ status
    def stats(self) -> dict:
        """Counters and latency percentiles (ms) as a dict (``diagnostics.Counters.stats``)."""
        return self.counters.stats()

    def status_line(self) -> str:
        return self.counters.status_line()

    def _log_status(self) -> None:
        self.get_logger().info(self.status_line())

    def _publish_diagnostics(self) -> None:
        level, message, values = diagnostic_status(self.counters, self.last_outcome,
                                                   self.subscription.topic_name)
        name = f"{self.get_name()}: BEVDiffLoc localizer"
        self.diag_pub.publish(diagnostics_message(name, self.params.device, level, message, values,
                                                  self.get_clock().now().to_msg()))

    def destroy_node(self) -> None:
        """Stop the worker threads, then destroy the node."""
        self._stop.set()
        self._wake.set()
        if hasattr(self, "_ready_wake"):
            self._ready_wake.set()
            self._slot_free.set()
        for worker in (getattr(self, "_worker", None), getattr(self, "_denoiser", None)):
            if worker is not None and worker.is_alive():
                worker.join(timeout=10.0)
        if hasattr(self, "localizer"):
            self.localizer.close()  # the map's registration process
        super().destroy_node()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="localizer",
        description="BEVDiffLoc localizer node: PointCloud2 in, PoseWithCovarianceStamped out.",
        epilog="Parameters (set with --ros-args -p NAME:=VALUE or --params-file FILE): "
               + ", ".join(LocalizerParams.names()) + ". See config/localizer.yaml.")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``localizer``; exit code 2 for invalid parameters or an unloadable checkpoint."""
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException
    from rclpy.utilities import remove_ros_args

    full = list(sys.argv[1:] if argv is None else argv)
    build_parser().parse_args(remove_ros_args(["localizer"] + full)[1:])
    rclpy.init(args=["localizer"] + full)
    node = None
    try:
        try:
            node = LocalizerNode()
        except (ParamError, InvalidParameterTypeException, ParameterException) as exc:
            print(f"localizer: invalid parameter: {exc}", file=sys.stderr)
            return 2
        except ValueError as exc:  # CheckpointError and other clear load errors
            print(f"localizer: {exc}", file=sys.stderr)
            return 2
        executor = make_executor(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        node.get_logger().info("stopping: " + node.status_line())
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
