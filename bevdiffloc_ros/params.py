"""The localizer's parameters, declared in one place: a typed dataclass mirrored as ROS parameters.

Every field of :class:`LocalizerParams` is a ROS parameter of the same name, type and default
(``config/localizer.yaml`` lists them all). ``validate()`` raises :class:`ParamError` naming the
parameter and the allowed values; the node calls it at start (a bad value stops the node with that
message) and for every runtime update (``ros2 param set``), which is rejected with the same reason.
Fields in :data:`READ_ONLY` are fixed once the node runs (model, device, topics, QoS).
This module does not import rclpy.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

__all__ = ["LocalizerParams", "ParamError", "READ_ONLY", "DESCRIPTIONS", "QOS_CHOICES", "PRECISION_CHOICES"]

QOS_CHOICES = ("sensor_data", "reliable")
PRECISION_CHOICES = ("float32", "bfloat16")


class ParamError(ValueError):
    """An invalid parameter value; the message names the parameter and what is allowed."""


@dataclass(frozen=True)
class LocalizerParams:
    """Parameters of the ``localizer`` node (units: metres, radians, seconds).

    checkpoint: model file; "" = the shipped model (``checkpoint.DEFAULT_CHECKPOINT``).
    input_topic / output_topic: PointCloud2 in, PoseWithCovarianceStamped out (relative names).
    map_frame: frame_id of the published pose. base_frame: the frame whose pose is published
    (documentation of ``base_to_sensor``; it appears in the log and diagnostics).
    steps: DDIM steps K. num_samples: pose samples S per scan (covariance and confidence).
    tuple_spacing: seconds between the tuple's frames (0.2 s = 2 frames at 10 Hz, 4 at 20 Hz).
    tuple_tolerance: how far a cached scan may be from a wanted stamp (< tuple_spacing).
    tuple_fallback_tolerance: when the node skipped a scan a later tuple wants, the nearest cached
    scan at most this far away stands in (counted as ``substituted``); 0 = exact tuples only.
    device: torch device ("cpu", "cuda", "cuda:0"). threads: the most torch CPU threads a
    stage may use, 0 = torch's default (all cores); stages too light to gain from a second thread run
    on one (``Estimator`` thread policy "auto").
    precision: "float32" or "bfloat16" (CPU autocast). seed: sampler seed per scan (-1 = a running
    generator; a fixed seed makes the node's poses equal the offline tool's).
    min_points: scans with fewer finite points are skipped. max_points: larger clouds are skipped
    before they are decoded (a 2-million-point message is refused, not processed).
    qos: "sensor_data" (best effort, what LiDAR drivers publish) or "reliable".
    base_to_sensor: [x, y, z, roll, pitch, yaw], the pose of the sensor in base_frame (the static
    transform base_link -> sensor of a URDF); the pose published is T_map_base =
    T_map_sensor * inverse(T_base_sensor). All zeros = the sensor frame is base_link.
    confidence_threshold: estimates with a lower confidence are flagged; out-of-bounds ones too
    (outside the checkpoint's trained area). flag_covariance_scale: flagged estimates' covariance
    is multiplied by it (>= 1). unknown_variance: variance of z, roll, pitch (not estimated).
    publish_initialpose: also publish every pose on initialpose_topic. relocalize_samples: samples
    used by the ``relocalize`` service (its pose always goes to initialpose_topic).
    relocalize_timeout: how long the service waits for the next localised scan, s.
    warmup: run the model once at start so the first scan is not slow.
    pipelined: encode a scan in one thread while the previous scan's tuple is denoised in another
    (paper preset on 2 cores: 1.3-1.7x the saturated rate, measured; the latency of a scan stays
    encode + denoise).
    diagnostics_period / log_period: seconds between /diagnostics messages / status log lines.
    warn_period: a repeated warning of one kind is printed at most once per warn_period seconds.
    """

    checkpoint: str = ""
    input_topic: str = "points"
    output_topic: str = "pose"
    map_frame: str = "map"
    base_frame: str = "base_link"
    steps: int = 10
    num_samples: int = 8
    tuple_spacing: float = 0.2
    tuple_tolerance: float = 0.05
    tuple_fallback_tolerance: float = 0.1
    device: str = "cpu"
    threads: int = 0
    precision: str = "float32"
    seed: int = 0
    min_points: int = 100
    max_points: int = 1_000_000
    qos: str = "sensor_data"
    base_to_sensor: list[float] = field(default_factory=lambda: [0.0] * 6)
    confidence_threshold: float = 0.5
    flag_covariance_scale: float = 100.0
    unknown_variance: float = 1.0e6
    publish_initialpose: bool = False
    initialpose_topic: str = "/initialpose"
    relocalize_samples: int = 32
    relocalize_timeout: float = 5.0
    warmup: bool = True
    pipelined: bool = True
    diagnostics_period: float = 1.0
    log_period: float = 10.0
    warn_period: float = 5.0

    @classmethod
    def names(cls) -> list[str]:
        """Parameter names in declaration order."""
        return [f.name for f in fields(cls)]

    def to_dict(self) -> dict:
        return asdict(self)

    def replace(self, **changes) -> LocalizerParams:
        """A validated copy with ``changes`` applied (raises ParamError)."""
        unknown = [k for k in changes if k not in self.names()]
        if unknown:
            raise ParamError(f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(self.names())}")
        new = replace(self, **changes)
        new.validate()
        return new

    def validate(self) -> None:
        """Raise ParamError naming the first invalid parameter."""
        def need(cond: bool, name: str, allowed: str) -> None:
            if not cond:
                raise ParamError(f"parameter {name} = {getattr(self, name)!r} is invalid: {allowed}")

        for name in ("input_topic", "output_topic", "map_frame", "base_frame", "initialpose_topic"):
            value = getattr(self, name)
            need(isinstance(value, str) and value.strip() != "" and " " not in value, name,
                 "must be a non-empty name without spaces")
        need(isinstance(self.checkpoint, str), "checkpoint", "must be a path string ('' = shipped model)")
        for name, low in (("steps", 1), ("num_samples", 1), ("min_points", 1), ("relocalize_samples", 1),
                          ("threads", 0)):
            value = getattr(self, name)
            need(isinstance(value, int) and not isinstance(value, bool) and value >= low, name,
                 f"must be an integer >= {low}")
        need(isinstance(self.seed, int) and self.seed >= -1, "seed",
             "must be an integer >= -1 (-1 = unseeded)")
        need(isinstance(self.max_points, int) and self.max_points >= self.min_points, "max_points",
             f"must be an integer >= min_points ({self.min_points})")
        for name in ("tuple_spacing", "relocalize_timeout", "diagnostics_period", "log_period", "warn_period",
                     "unknown_variance"):
            value = getattr(self, name)
            need(_finite(value) and value > 0, name, "must be a finite number > 0")
        need(_finite(self.tuple_tolerance) and 0 < self.tuple_tolerance < self.tuple_spacing,
             "tuple_tolerance", f"must be > 0 and < tuple_spacing ({self.tuple_spacing})")
        fb = self.tuple_fallback_tolerance
        need(_finite(fb) and (fb == 0 or self.tuple_tolerance <= fb < self.tuple_spacing),
             "tuple_fallback_tolerance",
             f"must be 0 (off) or in [tuple_tolerance ({self.tuple_tolerance}), tuple_spacing "
             f"({self.tuple_spacing}))")
        need(_finite(self.confidence_threshold) and 0 <= self.confidence_threshold <= 1,
             "confidence_threshold", "must be in [0, 1]")
        need(_finite(self.flag_covariance_scale) and self.flag_covariance_scale >= 1,
             "flag_covariance_scale", "must be a finite number >= 1")
        need(self.qos in QOS_CHOICES, "qos", f"must be one of {', '.join(QOS_CHOICES)}")
        need(self.precision in PRECISION_CHOICES, "precision",
             f"must be one of {', '.join(PRECISION_CHOICES)}")
        need(isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")
                                               or self.device == "mps"),
             "device", "must be 'cpu', 'cuda', 'cuda:N' or 'mps'")
        ext = list(self.base_to_sensor)
        need(len(ext) == 6 and all(_finite(v) for v in ext), "base_to_sensor",
             "must be 6 finite numbers [x, y, z, roll, pitch, yaw] (metres, radians)")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


#: Parameters that cannot change while the node runs (the model, device, topics and QoS are set up once).
READ_ONLY = frozenset({"checkpoint", "input_topic", "output_topic", "device", "threads", "precision", "qos",
                       "initialpose_topic", "warmup", "pipelined", "diagnostics_period", "log_period"})

#: One-line descriptions (ROS parameter descriptors, `ros2 param describe`).
DESCRIPTIONS = {
    "checkpoint": "model checkpoint (.pt); empty = the shipped model",
    "input_topic": "sensor_msgs/PointCloud2 input topic",
    "output_topic": "geometry_msgs/PoseWithCovarianceStamped output topic",
    "map_frame": "frame_id of the published pose",
    "base_frame": "frame whose pose is published (base_to_sensor is relative to it)",
    "steps": "DDIM denoising steps per sample (>= 1)",
    "num_samples": "pose samples per scan for pose, covariance and confidence (>= 1)",
    "tuple_spacing": "seconds between the 3 frames of a tuple",
    "tuple_tolerance": "largest stamp offset of a cached scan from a wanted tuple stamp, s",
    "tuple_fallback_tolerance": "stand-in distance for a skipped tuple scan, s (0 = exact tuples only)",
    "device": "torch device: cpu, cuda, cuda:N",
    "threads": "most torch CPU threads per stage (0 = all cores; light stages use one)",
    "precision": "float32 or bfloat16",
    "seed": "sampler seed per scan (-1 = running generator)",
    "min_points": "scans with fewer finite points are skipped",
    "max_points": "clouds with more points are skipped without decoding",
    "qos": "input QoS: sensor_data (best effort) or reliable",
    "base_to_sensor": "sensor pose in base_frame [x y z roll pitch yaw] (m, rad)",
    "confidence_threshold": "estimates with lower confidence are flagged (warning, inflated covariance)",
    "flag_covariance_scale": "covariance factor for flagged estimates (>= 1)",
    "unknown_variance": "variance reported for z, roll, pitch (not estimated)",
    "publish_initialpose": "also publish every pose on initialpose_topic",
    "initialpose_topic": "topic for relocalisation poses (amcl's initialpose)",
    "relocalize_samples": "samples used by the relocalize service",
    "relocalize_timeout": "seconds the relocalize service waits for a localised scan",
    "warmup": "run the model once at start",
    "pipelined": "encode the next scan while the previous one is denoised (two threads)",
    "diagnostics_period": "seconds between /diagnostics messages",
    "log_period": "seconds between status log lines",
    "warn_period": "a repeated warning is printed at most once per warn_period seconds",
}
