"""The localizer's parameters, declared once (:data:`PARAMS`) for the node, the offline tools and the file.

Each :class:`Param` is a ROS parameter of the ``localizer`` node: name, type, default, doc, choices,
rule, read-only (fixed once the node runs) and offline (changes a scan's pose, so the offline tools take
it as a flag). :class:`LocalizerParams`, the derived tables and ``config/localizer.yaml`` (``python -m
bevdiffloc_core.param_files --write-yaml config/localizer.yaml``) come from it; the tools read the same file
(:func:`load_params_file`) and flags (:func:`add_param_flags`). ``validate()`` raises :class:`ParamError`
naming the parameter and what is allowed, at start and for every ``ros2 param set``. No rclpy here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Any

__all__ = [
    "Param", "PARAMS", "LocalizerParams", "ParamError", "READ_ONLY", "DESCRIPTIONS", "default_of",
    "OFFLINE_PARAMS", "QOS_CHOICES", "PRECISION_CHOICES", "MODEL_POSE_CHOICES", "DATABASE_SEARCH_CHOICES",
    "QUERY_TURNS_CHOICES", "checkpoint_path",
]


class ParamError(ValueError):
    """An invalid parameter value; the message names the parameter and what is allowed."""


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Param:
    """One parameter. ``type``: str, int, float (an int value passes :meth:`accepts`), bool or list (of
    float, as long as ``default``, kept as a tuple). Rule: ``choices``, ``low`` (exclusive with
    ``open_low``; of each element for a list) and ``high``, or a ``check`` predicate whose message is
    ``rule``; without ``check``, ``rule`` is appended to the generated message. ``read_only``: fixed
    while the node runs; ``offline``: changes a scan's pose (a flag of the offline tools)."""

    name: str
    type: type
    default: Any
    doc: str
    choices: tuple = ()
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    check: Callable[[Any], bool] | None = None
    rule: str = ""
    read_only: bool = False
    offline: bool = False

    def __post_init__(self) -> None:
        if self.type is list:
            object.__setattr__(self, "default", tuple(float(v) for v in self.default))

    def accepts(self, value) -> bool:
        if self.type is list:
            try:
                items = list(value)
            except TypeError:
                return False
            return len(items) == len(self.default) and all(_finite(v) and self._in_range(v) for v in items)
        if self.type is float:
            ok = _finite(value)
        elif self.type is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, self.type)
        return (ok and self._in_range(value) and (not self.choices or value in self.choices)
                and (self.check is None or self.check(value)))

    def _in_range(self, v) -> bool:
        return ((self.low is None or (v > self.low if self.open_low else v >= self.low))
                and (self.high is None or v <= self.high))

    def allowed(self) -> str:
        """What is allowed, e.g. "an integer >= 1" (the error message says "must be" it)."""
        if self.check is not None:
            return self.rule
        if self.choices:
            words = [str(c) for c in self.choices]
            text = " or ".join(words) if len(words) == 2 else "one of " + ", ".join(words)
        elif self.type in (bool, str):
            text = "true or false" if self.type is bool else "a string"
        else:
            what = {int: "an integer", float: "a finite number"}.get(self.type)
            what = what or f"{len(self.default)} finite numbers"
            if self.low is not None and self.high is not None:
                text = f"in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}]"
            elif self.low is not None:
                text = f"{what} {'>' if self.open_low else '>='} {self.low:g}"
            else:
                text = what
        return text + (f" {self.rule}" if self.rule else "")


_NAME = {"check": lambda v: v.strip() != "" and " " not in v, "rule": "a non-empty name without spaces"}
_RO, _OFF, _ROFF = {"read_only": True}, {"offline": True}, {"read_only": True, "offline": True}
_POS, _XY_YAW = {"low": 0, "open_low": True}, "[xy, yaw]"

#: Every parameter of the localizer node, in declaration (and file) order.
PARAMS: tuple[Param, ...] = (
    Param("checkpoint", str, "", 'model .pt; "" = the shipped '
          "bevdiffloc_core/models/bevdiffloc_small_synth.pt", rule="('' = the shipped model)", **_ROFF),
    Param("input_topic", str, "points", "sensor_msgs/PointCloud2 in (remap with -r points:=/velodyne_points)",
          **_NAME, **_RO),
    Param("output_topic", str, "pose", "geometry_msgs/PoseWithCovarianceStamped out", **_NAME, **_RO),
    Param("map_frame", str, "map", "frame_id of the published pose", **_NAME, **_OFF),
    Param("base_frame", str, "base_link", "frame whose pose is published (base_to_sensor is relative to it)",
          **_NAME),
    Param("steps", int, 2, "DDIM steps per sample, the model alone (2 scored as 10, 5x cheaper)", low=1,
          **_OFF),
    Param("num_samples", int, 8, "pose samples per scan (pose = densest cluster; covariance and confidence "
          "from it)", low=1, **_OFF),
    Param("model_pose", str, "fused", "the model's own pose: fused (denoiser samples + nearest database "
          "entries), denoiser or lookup (database alone)", choices=("fused", "denoiser", "lookup"), **_OFF),
    Param("query_turns", int, 4, "exact 90-degree turns of each scan looked up in the feature database",
          choices=(1, 4), **_ROFF),
    Param("database_search", str, "coarse", "coarse (64 principal components, then the 512 best exactly; "
          "about 2x faster), exact, or ivf (an inverted file built at start: cells of 512 entries, 8 read "
          "a query; for databases of millions of entries)", choices=("coarse", "exact", "ivf"), **_ROFF),
    Param("tuple_spacing", float, 0.2, "s between the tuple's 3 frames (past only: t-0.4, t-0.2, t)", **_POS,
          **_OFF),
    Param("tuple_spacing_frames", int, 0, "0 = tuples by stamp; N = by frame index i-2N, i-N, i instead "
          "(exact only)", low=0, **_OFF),
    Param("tuple_tolerance", float, 0.05, "s a cached scan may be off a wanted stamp", **_POS,
          rule="and < tuple_spacing", **_OFF),
    Param("tuple_fallback_tolerance", float, 0.1, "s a stand-in may be off when the wanted scan was "
          "skipped; 0 = off", low=0, rule="(0 = off, else in [tuple_tolerance, tuple_spacing))", **_OFF),
    Param("device", str, "cpu", "torch device: cpu, cuda, cuda:N or mps", rule="'cpu', 'cuda', 'cuda:N' or "
          "'mps'", check=lambda v: v in ("cpu", "mps") or v.startswith("cuda"), **_ROFF),
    Param("threads", int, 0, "most torch CPU threads per stage, 0 = all cores (light stages use 1)", low=0,
          **_ROFF),
    Param("precision", str, "float32", "float32 or bfloat16 (CPU autocast)", choices=("float32", "bfloat16"),
          **_ROFF),
    Param("seed", int, 0, "sampler seed per scan; -1 = running generator (fixed: the offline tool's poses)",
          low=-1, rule="(-1 = unseeded)", **_OFF),
    Param("min_points", int, 100, "scans with fewer finite points are skipped", low=1, **_OFF),
    Param("max_points", int, 1_000_000, "clouds with more points are skipped before decoding",
          rule=">= min_points", **_OFF),
    Param("qos", str, "sensor_data", "input QoS: sensor_data (best effort, what LiDAR drivers publish) or "
          "reliable", choices=("sensor_data", "reliable"), **_RO),
    Param("base_to_sensor", list, [0.0] * 6, "sensor pose in base_frame: x y z (m) roll pitch yaw (rad); "
          "zeros = the sensor is base_frame", rule="[x, y, z, roll, pitch, yaw] (metres, radians)", **_OFF),
    Param("confidence_threshold", float, 0.5, "estimates with lower confidence (or out of the trained area) "
          "are flagged", low=0, high=1, **_OFF),
    Param("flag_covariance_scale", float, 100.0, "covariance factor for flagged (low-confidence / "
          "out-of-area) poses", low=1, **_OFF),
    Param("unknown_variance", float, 1.0e6, "variance of z, roll, pitch (not estimated)", **_POS, **_OFF),
    Param("publish_initialpose", bool, False, "also publish every pose on initialpose_topic"),
    Param("initialpose_topic", str, "/initialpose", "where the relocalize service publishes (amcl's seed "
          "topic)", **_NAME, **_RO),
    Param("relocalize_samples", int, 32, "samples for the relocalize service (std_srvs/Trigger)", low=1),
    Param("relocalize_timeout", float, 5.0, "s the relocalize service waits for the next localised scan",
          **_POS),
    Param("warmup", bool, True, "run the model once at start so the first scan is not slow", **_RO),
    Param("pipelined", bool, True, "encode the next scan while the previous one is denoised (two threads)",
          **_RO),
    Param("map_process", bool, True, "register against the map in a process of its own, so the model and "
          "the registration run on two cores (small_gicp holds Python's lock)", **_RO),
    Param("diagnostics_period", float, 1.0, "s between /diagnostics messages", **_POS, **_RO),
    Param("log_period", float, 10.0, "s between status log lines", **_POS, **_RO),
    Param("warn_period", float, 5.0, "s between repeated warnings of one kind", **_POS),
    Param("publish_tf", bool, True, "TF on /tf at each verified pose: map -> odom with odom_topic, else "
          "map -> base_frame", **_RO),
    Param("odom_topic", str, "", "nav_msgs/Odometry of odom_frame -> base_frame; '' = none (TF map -> "
          "base_frame)", check=lambda v: " " not in v, rule="a topic name, or '' for none", **_RO),
    Param("odom_frame", str, "odom", "the odometry's frame (the child of map_frame on /tf)", **_NAME, **_RO),
    Param("tf_rate", float, 10.0, "Hz the last map -> odom is republished between verified poses", **_POS,
          **_RO),
    Param("transform_tolerance", float, 0.1, "s map -> odom is future-dated by (as amcl's)", low=0),
    Param("odom_max_extrapolation", float, 0.05, "s past the newest odometry a scan may lie and still "
          "update map -> odom (held, not extrapolated further)", low=0),
    Param("map_cloud_points", int, 500_000, "most map points sent once on map_cloud (transient local) for "
          "RViz; 0 = none", low=0, **_RO),
    Param("map", str, "", 'point map (.map.npz) poses are verified against; "" = the checkpoint\'s map, '
          "none = the model alone", rule="('' = the checkpoint's map, none = no map)", **_ROFF),
    Param("hypothesis_steps", int, 4, "DDIM steps per sample when the map checks the model's poses (steps: "
          "the model alone)", low=1, **_OFF),
    Param("tracking", bool, True, "with a map: track from the last verified pose; false = every tuple on "
          "its own", **_OFF),
    Param("model_check_period", float, 1.0, "s between the model's global checks while tracking (0 = "
          "every scan)", low=0, rule="(seconds; 0 = every scan)", **_OFF),
    Param("model_check_delay", float, 0.3, "s after a model check's scan at which its answer is applied; "
          "the check runs beside the tracking meanwhile (0 = on its own scan, which waits for it)", low=0,
          rule="(seconds; 0 = on the checked scan)", **_OFF),
    Param("registration_threads", int, 1, "small_gicp threads of a tracking step (scan preparation and "
          "registration) and of the model check's registration; 1 = the same poses bit for bit run to run; "
          "2 = faster on scans back to back (bag_to_poses, a 1,638-scan drive: 68.5 -> 57.0 s), not at "
          "20 Hz; the poses within about 1 cm", low=1, **_OFF),
    Param("tracking_points", int, -1, "scan voxels a tracking step registers (the inlier test counts "
          "them all): -1 = the map's choice (build_map --calibrate tries 1500 against every voxel; 1500 "
          "for a map without calibration), 0 = every one (the town's test drives: median error 0.057 -> "
          "0.053 m, a tracking step about twice the time)", low=-1, **_ROFF),
    Param("verify_ratio", float, 0.0, "least share of scan points within 1 m of the map for a verified "
          "pose; 0 = the map's calibrated one (0.9 without)", low=0, high=1,
          rule="(0 = the map's calibrated threshold)", **_OFF),
    Param("early_accept_ratio", float, 0.95, "the global step stops at the first hypothesis with this "
          "inlier ratio", high=1, **_POS, **_OFF),
    Param("max_hypotheses", int, 8, "most hypotheses registered per global step", low=1, **_OFF),
    Param("neighbour_hypotheses", int, 24, "feature-database neighbours tried as hypotheses (0 = none)",
          low=0, **_OFF),
    Param("turn_hypotheses", int, 24, "neighbours of each 90-degree turn of the scan, yaw turned back "
          "(0 = none)", low=0, **_OFF),
    Param("heading_retry_deg", float, 30.0, "when none of a global step's hypotheses verifies, the "
          "database is asked again with the scan turned by + and - this (and its 90-degree turns), for "
          "headings that no training view of the place had, and those places are registered too; 0 = no "
          "second round", low=0, high=45, **_OFF),
    Param("registration_covariance_scale", list, [0.0, 0.0], "[xy, yaw] factors of the inverse-Hessian "
          "covariance; 0 = the map's calibrated ones ([44, 3.1] without)", low=0,
          rule=f"{_XY_YAW} (0 = the map's calibrated scale)", **_OFF),
    Param("registration_covariance_floor", list, [0.05, 0.0017], "[xy m, yaw rad] standard deviations "
          "added to the registration covariance (the map's voxels' error)", **_POS, rule=_XY_YAW, **_OFF),
    Param("model_covariance_scale", list, [0.825, 1.47], "[xy, yaw] factors of the model pose's spread, "
          "fitted on validation drives (tools/model_alone.py --fit)", **_POS, rule=_XY_YAW, **_OFF),
    Param("model_covariance_floor", list, [0.654, 0.00073], "[xy m, yaw rad] standard deviations added to "
          "the model pose's covariance, fitted likewise", **_POS, rule=_XY_YAW, **_OFF),
)

_BY_NAME = {p.name: p for p in PARAMS}


def default_of(name: str):
    """The default of parameter ``name`` (a fresh list for a list parameter); ParamError if unknown."""
    if name not in _BY_NAME:
        raise ParamError(f"unknown parameter {name}; known: {', '.join(_BY_NAME)}")
    default = _BY_NAME[name].default
    return list(default) if isinstance(default, tuple) else default


#: Parameters that cannot change while the node runs (the model, device, topics and QoS are set up once).
READ_ONLY = frozenset(p.name for p in PARAMS if p.read_only)
#: The parameters that change what a scan's pose is (the offline tools take these from the file and
#: as flags; topics, QoS, diagnostics and the relocalize service are the node's alone).
OFFLINE_PARAMS = tuple(p.name for p in PARAMS if p.offline)
#: One-line descriptions (ROS parameter descriptors, `ros2 param describe`, flag help, the file's comments).
DESCRIPTIONS = {p.name: p.doc for p in PARAMS}
QOS_CHOICES = _BY_NAME["qos"].choices
PRECISION_CHOICES = _BY_NAME["precision"].choices
#: where the model's own pose comes from (no map): the denoiser's samples fused with the scan's nearest
#: database entries (the default), the denoiser alone, or the database lookup alone
MODEL_POSE_CHOICES = _BY_NAME["model_pose"].choices
DATABASE_SEARCH_CHOICES = _BY_NAME["database_search"].choices
QUERY_TURNS_CHOICES = _BY_NAME["query_turns"].choices


def _declared(cls):
    """``cls`` made the frozen dataclass of :data:`PARAMS`: one field per entry, same name, type, default."""
    cls.__annotations__ = {p.name: list[float] if p.type is list else p.type for p in PARAMS}
    for p in PARAMS:
        setattr(cls, p.name, field(default_factory=partial(list, p.default)) if p.type is list else p.default)
    cls.__doc__ += "".join(f"\n    {p.name}: {p.doc}" for p in PARAMS) + "\n"
    return dataclass(frozen=True)(cls)


@_declared
class LocalizerParams:
    """Parameters of the ``localizer`` node, one field per :data:`PARAMS` entry (units: metres, radians,
    seconds). model_pose "fused": the densest mode of the denoiser's samples and the scan's 8 nearest
    database entries (``Estimator.fuse``). base_to_sensor: the pose published is T_map_base = T_map_sensor
    * inverse(T_base_sensor). Covariance scales and floors are fitted (``build_map``; ``python -m
    tools.model_alone BAGS --fit``) so that the 95 % region (the model's: 25, 50, 75 %) holds that share
    of the errors; gross errors (a wrong place) are what the confidence flag and the map are for. Fields:
    """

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
        """Raise ParamError naming the first invalid parameter (each one's rule, then those between them)."""
        def need(cond: bool, name: str, allowed: str) -> None:
            if not cond:
                raise ParamError(f"parameter {name} = {getattr(self, name)!r} is invalid: {allowed}")

        for p in PARAMS:
            need(p.accepts(getattr(self, p.name)), p.name, f"must be {p.allowed()}")
        need(self.max_points >= self.min_points, "max_points",
             f"must be an integer >= min_points ({self.min_points})")
        need(self.tuple_tolerance < self.tuple_spacing, "tuple_tolerance",
             f"must be > 0 and < tuple_spacing ({self.tuple_spacing})")
        fb = self.tuple_fallback_tolerance
        need(fb == 0 or self.tuple_tolerance <= fb < self.tuple_spacing, "tuple_fallback_tolerance",
             f"must be 0 (off) or in [tuple_tolerance ({self.tuple_tolerance}), tuple_spacing "
             f"({self.tuple_spacing}))")
        need(self.model_check_delay == 0 or self.model_check_delay < self.model_check_period,
             "model_check_delay", f"must be 0 (on the checked scan) or < model_check_period "
             f"({self.model_check_period}): one check is answered before the next starts")


def checkpoint_path(checkpoint: str | Path | None) -> Path:
    """The model file a ``checkpoint`` setting names: "" or None = the shipped model
    (``checkpoint.DEFAULT_CHECKPOINT``). The one place this rule lives (node, tools, demo)."""
    if checkpoint is None or str(checkpoint) == "":
        from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT

        return Path(DEFAULT_CHECKPOINT)
    return Path(checkpoint)
