"""The localizer's parameters, declared in one place for the node and the offline tools.

Every field of :class:`LocalizerParams` is a ROS parameter of the ``localizer`` node with the same
name, type and default (``config/localizer.yaml`` lists them all); ``bag_to_poses`` and
``evaluate`` read the same file (``--params-file``, :func:`load_params_file`) and take the same
names as flags (:func:`add_param_flags`, flags override the file). ``validate()`` raises
:class:`ParamError` naming the parameter and the allowed values; the node calls it at start (a bad
value stops the node with that message) and for every runtime update (``ros2 param set``), which is
rejected with the same reason. Fields in :data:`READ_ONLY` are fixed once the node runs (model,
device, topics, QoS). :func:`checkpoint_path` is the one place where "no checkpoint given" becomes
the shipped model. No rclpy here.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

__all__ = [
    "LocalizerParams",
    "ParamError",
    "READ_ONLY",
    "DESCRIPTIONS",
    "QOS_CHOICES",
    "PRECISION_CHOICES",
    "OFFLINE_PARAMS",
    "checkpoint_path",
    "load_params_file",
    "add_param_flags",
    "params_from_args",
]

QOS_CHOICES = ("sensor_data", "reliable")
PRECISION_CHOICES = ("float32", "bfloat16")
#: where the model's own pose comes from (no map): the paper's denoiser guided by the feature database,
#: fused with the scan's nearest entries (the default) or alone, or the database lookup alone
MODEL_POSE_CHOICES = ("fused", "denoiser", "lookup")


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
    model_pose: the model's own pose: "fused" (the densest mode of the denoiser's samples and the
    scan's 8 nearest database entries, ``Estimator.fuse``; a checkpoint without a database gives the
    denoiser's pose), "denoiser" (the paper's diffusion model alone, guided by the feature database:
    the densest cluster of its samples) or "lookup" (the database alone: the consensus of the scan's 8
    nearest entries, no denoiser). query_turns: 1 or 4 exact 90-degree turns of each scan looked up in
    the database.
    database_search: "coarse" (a pass over the keys' 64 principal components, then the 512 best
    exactly: about half the time) or "exact" (every key, the full width).
    tuple_spacing: seconds between the tuple's frames (0.2 s = 2 frames at 10 Hz, 4 at 20 Hz).
    tuple_spacing_frames: 0 = tuples by stamp (tuple_spacing); N >= 1 = by frame index instead,
    frames i - 2N, i - N, i (the training tuples; exact only, no stand-ins).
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
    map: the point map poses are verified and refined against: a ``.map.npz`` path; "" = the map
    that belongs to the checkpoint (``model.map.npz`` beside ``model.pt``; the shipped map for the
    shipped model; the model alone when the checkpoint has none); ``none`` = the model alone.
    hypothesis_steps: DDIM steps per sample when a map checks the model's poses (``steps`` is for the
    model alone): with the map, 4 steps gave the global step the SR of 10 on the validation drives.
    tracking: with a map, start each scan from the last verified pose moved by the last motion (fine
    registration only); false = every tuple localised on its own (the paper's protocol).
    model_check_period: while tracking, the model's global step also runs when this many seconds
    passed since its last run (0 = every scan), so a wrong track cannot survive.
    verify_ratio: a registered pose is verified when at least this share of the scan's points lie
    within 1 m of the map; 0 = the map's own threshold, calibrated by ``build_map`` on its training
    scans (0.9, fitted on the simulated town, for a map without calibration). early_accept_ratio:
    the global step stops at the first hypothesis with this ratio. max_hypotheses: most hypotheses
    registered per global step.
    neighbour_hypotheses: nearest feature-database entries added as hypotheses (0 = none).
    turn_hypotheses: nearest entries of each of the scan's three 90-degree turns, their yaw turned back
    (0 = none; each turn costs one more encoder pass per global step).
    registration_covariance_scale: [xy, yaw] factors of the registration's covariance (the inverse
    Hessian); registration_covariance_floor: [xy (m), yaw (rad)] standard deviations added to it
    (the error the map's voxels leave whatever the Hessian says). A scale of 0 takes the map's
    calibration (``build_map`` fits it on its training scans so that 95 % of the errors lie in the
    95 % region; [30, 3.3], fitted on the simulated town's validation drives, for a map without one).
    model_covariance_scale / model_covariance_floor: the same for the model's own pose (no map, or
    unverified): [xy, yaw] factors of the spread of the pose's members (the fused mode's samples and
    entries; the samples for ``model_pose: denoiser``, the entries for ``lookup``) and [xy (m), yaw
    (rad)] standard deviations added to it; fitted on validation drives for the default
    ``model_pose`` (``python -m tools.model_alone BAGS --fit``, which also prints the fit of the other
    two) so that the 25, 50 and 75 % regions hold about those shares of the errors. The gross errors
    (a wrong place) are beyond any Gaussian: they are what the confidence flag and the map are for.
    """

    checkpoint: str = ""
    input_topic: str = "points"
    output_topic: str = "pose"
    map_frame: str = "map"
    base_frame: str = "base_link"
    steps: int = 2
    num_samples: int = 8
    model_pose: str = "fused"
    query_turns: int = 4
    database_search: str = "coarse"
    tuple_spacing: float = 0.2
    tuple_spacing_frames: int = 0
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
    map: str = ""
    hypothesis_steps: int = 4
    tracking: bool = True
    model_check_period: float = 1.0
    verify_ratio: float = 0.0
    early_accept_ratio: float = 0.95
    max_hypotheses: int = 8
    neighbour_hypotheses: int = 24
    turn_hypotheses: int = 24
    registration_covariance_scale: list[float] = field(default_factory=lambda: [0.0, 0.0])
    registration_covariance_floor: list[float] = field(default_factory=lambda: [0.05, 0.0017])
    model_covariance_scale: list[float] = field(default_factory=lambda: [0.825, 1.47])
    model_covariance_floor: list[float] = field(default_factory=lambda: [0.654, 0.00073])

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
        for name, low in (("steps", 1), ("hypothesis_steps", 1), ("num_samples", 1), ("min_points", 1),
                          ("relocalize_samples", 1),
                          ("threads", 0), ("tuple_spacing_frames", 0)):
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
        need(self.model_pose in MODEL_POSE_CHOICES, "model_pose",
             f"must be one of {', '.join(MODEL_POSE_CHOICES)}")
        need(self.query_turns in (1, 4) and not isinstance(self.query_turns, bool), "query_turns",
             "must be 1 or 4")
        need(self.database_search in ("coarse", "exact"), "database_search", "must be coarse or exact")
        need(self.precision in PRECISION_CHOICES, "precision",
             f"must be one of {', '.join(PRECISION_CHOICES)}")
        need(isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")
                                               or self.device == "mps"),
             "device", "must be 'cpu', 'cuda', 'cuda:N' or 'mps'")
        need(isinstance(self.map, str), "map",
             "must be a path string ('' = the checkpoint's map, none = no map)")
        need(isinstance(self.tracking, bool), "tracking", "must be true or false")
        need(_finite(self.model_check_period) and self.model_check_period >= 0, "model_check_period",
             "must be a finite number >= 0 (seconds; 0 = every scan)")
        need(_finite(self.verify_ratio) and 0 <= self.verify_ratio <= 1, "verify_ratio",
             "must be in [0, 1] (0 = the map's calibrated threshold)")
        need(_finite(self.early_accept_ratio) and 0 < self.early_accept_ratio <= 1, "early_accept_ratio",
             "must be in (0, 1]")
        need(isinstance(self.max_hypotheses, int) and not isinstance(self.max_hypotheses, bool)
             and self.max_hypotheses >= 1, "max_hypotheses", "must be an integer >= 1")
        for name in ("neighbour_hypotheses", "turn_hypotheses"):
            value = getattr(self, name)
            need(isinstance(value, int) and not isinstance(value, bool) and value >= 0, name,
                 "must be an integer >= 0")
        scale = list(self.registration_covariance_scale)
        need(len(scale) == 2 and all(_finite(v) and v >= 0 for v in scale), "registration_covariance_scale",
             "must be 2 numbers >= 0 [xy, yaw] (0 = the map's calibrated scale)")
        for name in ("registration_covariance_floor", "model_covariance_scale", "model_covariance_floor"):
            vals = list(getattr(self, name))
            need(len(vals) == 2 and all(_finite(v) and v > 0 for v in vals), name,
                 "must be 2 numbers > 0 [xy, yaw]")
        ext = list(self.base_to_sensor)
        need(len(ext) == 6 and all(_finite(v) for v in ext), "base_to_sensor",
             "must be 6 finite numbers [x, y, z, roll, pitch, yaw] (metres, radians)")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


#: Parameters that cannot change while the node runs (the model, device, topics and QoS are set up once).
READ_ONLY = frozenset({"checkpoint", "map", "query_turns", "database_search",
                       "input_topic", "output_topic", "device", "threads", "precision",
                       "qos", "initialpose_topic", "warmup", "pipelined", "diagnostics_period", "log_period"})

#: One-line descriptions (ROS parameter descriptors, `ros2 param describe`).
DESCRIPTIONS = {
    "checkpoint": "model checkpoint (.pt); empty = the shipped model",
    "input_topic": "sensor_msgs/PointCloud2 input topic",
    "output_topic": "geometry_msgs/PoseWithCovarianceStamped output topic",
    "map_frame": "frame_id of the published pose",
    "base_frame": "frame whose pose is published (base_to_sensor is relative to it)",
    "steps": "DDIM denoising steps per sample (>= 1)",
    "num_samples": "pose samples per scan for pose, covariance and confidence (>= 1)",
    "model_pose": "the model's own pose: fused (denoiser samples + nearest database entries), denoiser "
                  "(diffusion, database-guided) or lookup (database alone)",
    "query_turns": "exact 90-degree turns of each scan looked up in the feature database (1 or 4)",
    "database_search": "feature-database search: coarse (two passes, about 2x faster) or exact",
    "tuple_spacing": "seconds between the 3 frames of a tuple",
    "tuple_spacing_frames": "0 = tuples by stamp (tuple_spacing); N = by frame index i-2N, i-N, i",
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
    "map": "point map (.map.npz) to verify poses against; empty = the checkpoint's map, none = no map",
    "hypothesis_steps": "DDIM steps per sample when the map checks the model's poses (steps: model alone)",
    "tracking": "with a map: track from the last verified pose (false = every tuple on its own)",
    "model_check_period": "s between the model's global checks while tracking (0 = every scan)",
    "verify_ratio": "least inlier ratio (points within 1 m of the map) of a verified pose; "
                    "0 = the map's calibrated one",
    "early_accept_ratio": "the global step stops at the first hypothesis with this inlier ratio",
    "max_hypotheses": "most hypotheses registered per global step (>= 1)",
    "neighbour_hypotheses": "feature-database neighbours tried as hypotheses (0 = none)",
    "turn_hypotheses": "neighbours of each 90-degree turn of the scan tried as hypotheses (0 = none)",
    "registration_covariance_scale": "[xy, yaw] factors of the registration covariance; "
                                     "0 = the map's calibrated ones",
    "registration_covariance_floor": "[xy m, yaw rad] standard deviations added to it (fitted)",
    "model_covariance_scale": "[xy, yaw] factors of the model pose's spread (fitted)",
    "model_covariance_floor": "[xy m, yaw rad] standard deviations added to the model's covariance (fitted)",
}


#: The parameters that change what a scan's pose is (the offline tools take these from the file and
#: as flags; topics, QoS, diagnostics and the relocalize service are the node's alone).
OFFLINE_PARAMS = ("checkpoint", "map_frame", "steps", "num_samples", "model_pose", "query_turns",
                  "database_search",
                  "tuple_spacing", "tuple_spacing_frames",
                  "tuple_tolerance", "tuple_fallback_tolerance", "device", "threads", "precision", "seed",
                  "min_points", "max_points", "base_to_sensor", "confidence_threshold",
                  "flag_covariance_scale", "unknown_variance", "map", "hypothesis_steps", "tracking",
                  "model_check_period",
                  "verify_ratio", "early_accept_ratio", "max_hypotheses", "neighbour_hypotheses",
                  "turn_hypotheses",
                  "registration_covariance_scale", "registration_covariance_floor",
                  "model_covariance_scale", "model_covariance_floor")


def checkpoint_path(checkpoint: str | Path | None) -> Path:
    """The model file a ``checkpoint`` setting names: "" or None = the shipped model
    (``checkpoint.DEFAULT_CHECKPOINT``). The one place this rule lives (node, tools, demo)."""
    if checkpoint is None or str(checkpoint) == "":
        from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT

        return Path(DEFAULT_CHECKPOINT)
    return Path(checkpoint)


def _check_type(name: str, value, default, source: str):
    """``value`` with the type ROS would give the parameter (floats may not be written as ints)."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, float)
    elif isinstance(default, list):
        ok = isinstance(value, list) and all(isinstance(v, float) for v in value)
        value = list(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        kind = "a list of floats (write 0.0, not 0)" if isinstance(default, list) else (
            f"a {type(default).__name__}" + (" (write 1.0, not 1)" if isinstance(default, float) else ""))
        raise ParamError(f"parameter {name} = {value!r} in {source} is invalid: must be {kind}")
    return value


def load_params_file(path: str | Path, node_name: str = "localizer") -> dict:
    """Parameter values of a ROS 2 parameter file (``/**`` and ``[/]node_name`` sections, in file order).

    Returns {name: value} for the names set in the file (a subset of :class:`LocalizerParams`).
    Raises ParamError naming the file for a missing/unparsable file, an unknown name or a value of
    the wrong type (the same rule as ROS: a float must be written with a decimal point).
    """
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ParamError(f"parameter file {path} is not a mapping; expected '/**: ros__parameters: ...'")
    values: dict = {}
    defaults = LocalizerParams()
    for key, section in doc.items():
        if str(key).strip("/") not in ("**", node_name):
            continue
        params = (section or {}).get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(params, dict):
            raise ParamError(f"parameter file {path}: section {key!r} has no 'ros__parameters' mapping")
        for name, value in params.items():
            if name not in LocalizerParams.names():
                known = ", ".join(LocalizerParams.names())
                raise ParamError(f"unknown parameter {name} in {path}; known: {known}")
            values[name] = _check_type(name, value, getattr(defaults, name), str(path))
    return values


def add_param_flags(parser: argparse.ArgumentParser, names=OFFLINE_PARAMS) -> None:
    """Add ``--params-file`` and one flag per parameter (``--num-samples`` for ``num_samples``...).

    Flags default to None (= the file's value, else the parameter's default); ``base_to_sensor``
    takes six numbers. Read them back with :func:`params_from_args`.
    """
    group = parser.add_argument_group(
        "localizer parameters",
        "the node's parameters (config/localizer.yaml); a flag overrides --params-file")
    group.add_argument("--params-file", type=Path, default=None,
                       help="ROS 2 parameter file of the localizer node, e.g. config/localizer.yaml")
    defaults = LocalizerParams()
    for name in names:
        default = getattr(defaults, name)
        flag = "--" + name.replace("_", "-")
        text = f"{DESCRIPTIONS.get(name, name)} (default {default!r})"
        if isinstance(default, bool):
            group.add_argument(flag, type=_parse_bool, default=None, metavar="true|false", help=text)
        elif isinstance(default, list):
            group.add_argument(flag, type=float, nargs=len(default), default=None, metavar="V", help=text)
        else:
            group.add_argument(flag, type=type(default), default=None, help=text)


def _parse_bool(text: str) -> bool:
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def params_from_args(args: argparse.Namespace, names=OFFLINE_PARAMS) -> LocalizerParams:
    """Validated LocalizerParams: defaults, then ``args.params_file``, then the flags that were given."""
    values = load_params_file(args.params_file) if getattr(args, "params_file", None) else {}
    for name in names:
        flag = getattr(args, name, None)
        if flag is not None:
            values[name] = [float(v) for v in flag] if isinstance(flag, list) else flag
    params = LocalizerParams(**values)
    params.validate()
    return params
