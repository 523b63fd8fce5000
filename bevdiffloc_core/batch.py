"""Offline batch localisation: every scan of a bag through the Estimator, one result per scan.

The same past-only tuples as the evaluation and the node (ARCHITECTURE "Tuples"): the pose of scan
``i`` is estimated from the features of scans ``i - 2s, i - s, i`` (oldest -> newest, ``s`` =
``spacing`` frames). Frames go through the Estimator in batches: clouds are encoded ``batch_size`` at a
time (``Estimator.encode_batch``) into a feature cache indexed by frame, and the ready tuples are
denoised ``batch_size`` at a time (``Estimator.localize_batch``), which is where batching pays (at
batch 1 the denoiser is bound by weight traffic).

Nothing is lost: ``localize_frames`` yields exactly one :class:`ScanResult` per input frame, in input
order. A scan that gets no pose carries ``status="failed"`` and one of the reasons

* ``decode_error``: the reader could not decode the cloud (``Frame.error``, kept in ``detail``);
* ``empty_cloud``: no finite point;
* ``too_few_points``: fewer than ``min_points`` points;
* ``no_tuple_yet``: the first ``2 s`` scans of a bag have no full past tuple. Policy: **no pose
  before a full tuple exists**, as in the node (``tuples.TupleBuffer``) and the evaluation; such
  scans are still encoded, since later tuples use them;
* ``tuple_frame_invalid``: one of the two past scans of the tuple failed itself (``detail`` names
  it). No other scan stands in for it, so every pose comes from exactly the tuple the evaluation uses;
* ``estimator_error`` / ``non_finite_pose``: the Estimator raised ``ValueError`` for this tuple
  (e.g. every sample non-finite; the batch is retried tuple by tuple to find it) or returned a
  non-finite pose or covariance.

The output writers (:class:`PoseBagWriter`, :class:`TumWriter`, :class:`CsvWriter`) stream results to
files; :func:`process_bag` writes everything for one bag into a hidden ``.partial`` directory and
renames it when complete, so an interrupted run leaves nothing that looks complete and a rerun
redoes exactly the bags that are not complete.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bevdiffloc_core.geometry import pose2d_of

if TYPE_CHECKING:  # imported lazily at run time: torch is only needed once a model runs
    from bevdiffloc_core.bags import Frame
    from bevdiffloc_core.estimator import Estimator, PoseEstimate

__all__ = [
    "OK",
    "FAILED",
    "DECODE_ERROR",
    "EMPTY_CLOUD",
    "TOO_FEW_POINTS",
    "NO_TUPLE_YET",
    "TUPLE_FRAME_INVALID",
    "ESTIMATOR_ERROR",
    "NON_FINITE_POSE",
    "REASONS",
    "BatchOptions",
    "ScanResult",
    "BatchError",
    "localize_frames",
    "tuple_indices",
    "yaw_to_quat",
    "tum_stamp",
    "PoseBagWriter",
    "TumWriter",
    "CsvWriter",
    "CSV_COLUMNS",
    "GT_COLUMNS",
    "BagSummary",
    "output_name",
    "process_bag",
    "check_map_compatible",
]

OK = "ok"
FAILED = "failed"
DECODE_ERROR = "decode_error"
EMPTY_CLOUD = "empty_cloud"
TOO_FEW_POINTS = "too_few_points"
NO_TUPLE_YET = "no_tuple_yet"
TUPLE_FRAME_INVALID = "tuple_frame_invalid"
ESTIMATOR_ERROR = "estimator_error"
NON_FINITE_POSE = "non_finite_pose"
REASONS = (DECODE_ERROR, EMPTY_CLOUD, TOO_FEW_POINTS, NO_TUPLE_YET, TUPLE_FRAME_INVALID, ESTIMATOR_ERROR,
           NON_FINITE_POSE)


class BatchError(ValueError):
    """A batch run cannot go on (bad options, output conflict, model/bag mismatch); says what to fix."""


@dataclass(frozen=True)
class BatchOptions:
    """Settings of one batch run (the same names as the CLI flags and the node's parameters).

    Args:
        spacing: frames between consecutive tuple frames (tuple = ``i - 2s, i - s, i``), >= 1.
        num_samples: pose samples S per scan drawn by the denoiser, >= 1.
        steps: DDIM steps per sample, >= 1.
        batch_size: tuples per ``localize_batch`` call, >= 1 (the denoiser: where batching pays).
        encode_batch_size: scans per ``encode_batch`` call, >= 1, or None (default): the estimator's
            ``encode_batch_hint()`` (16 for the small preset, 1 for the paper preset). The encoder
            gains less from batching on a CPU than the denoiser, and its activations grow with the
            batch times the MFA rotations: with the paper preset (about 60 MB per scan) a batch of
            16 was 1.2-1.6x slower per scan than one scan at a time (measured).
        seed: sampler seed, passed to ``localize_batch`` with every batch.
        pipelined: run the denoiser in a second thread, so the next scans are read and encoded while
            a batch of tuples is denoised (at most two batches in flight). Poses are the same.
        min_points: scans with fewer finite points fail with ``too_few_points``, >= 1.
        tuple_size: frames per tuple (the model's; 3 for BEVDiffLoc).
    """

    spacing: int = 2
    num_samples: int = 8
    steps: int = 10
    batch_size: int = 32
    encode_batch_size: int | None = None
    seed: int = 0
    min_points: int = 100
    tuple_size: int = 3
    pipelined: bool = True

    def __post_init__(self) -> None:
        for name in ("spacing", "num_samples", "steps", "batch_size", "encode_batch_size", "min_points",
                     "tuple_size"):
            value = getattr(self, name)
            if value is None and name == "encode_batch_size":
                continue
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise BatchError(f"BatchOptions.{name} must be an integer >= 1, got {value!r}")


@dataclass
class ScanResult:
    """The outcome for one input scan.

    ``index`` is the scan's position in the bag (0-based), ``stamp_ns`` its stamp. ``status`` is
    :data:`OK` (then ``estimate`` holds the pose, in the map frame) or :data:`FAILED` (then ``reason``
    is one of :data:`REASONS` and ``detail`` may say more). ``gt`` is the ground-truth
    ``(x, y, yaw)`` (metres, radians, map frame) when the bag has it for this scan, else ``None``.
    ``tuple`` holds the frame indices used, oldest -> newest (``None`` for scans without a tuple).
    """

    index: int
    stamp_ns: int
    status: str
    reason: str | None = None
    detail: str | None = None
    estimate: PoseEstimate | None = None
    gt: np.ndarray | None = None
    tuple: tuple[int, ...] | None = None

    @property
    def ok(self) -> bool:
        """True when the scan got a pose."""
        return self.status == OK


def tuple_indices(i: int, spacing: int, size: int = 3) -> tuple[int, ...] | None:
    """Frame indices of the past-only tuple ending at frame ``i``, oldest -> newest, or None.

    ``(i - (size-1)·s, …, i - s, i)``; ``None`` when the oldest would be before the first frame.
    """
    first = i - (size - 1) * spacing
    if first < 0:
        return None
    return tuple(range(first, i + 1, spacing))


def _frame_failure(frame: Frame, min_points: int) -> tuple[str, str | None] | None:
    """(reason, detail) when the frame cannot be localised by itself, else None."""
    if frame.error is not None:
        return DECODE_ERROR, str(frame.error)
    n = 0 if frame.points is None else len(frame.points)
    if n == 0:
        return EMPTY_CLOUD, None
    if n < min_points:
        return TOO_FEW_POINTS, f"{n} points < min_points={min_points}"
    return None


def _finite(est: PoseEstimate) -> bool:
    return bool(np.all(np.isfinite([est.x, est.y, est.yaw])) and np.all(np.isfinite(est.covariance)))


def localize_frames(
    estimator: Estimator,
    frames: Iterable[Frame],
    options: BatchOptions | None = None,
    on_batch: Callable[[int], None] | None = None,
) -> Iterator[ScanResult]:
    """Localise every frame; yield exactly one :class:`ScanResult` per frame, in input order.

    Args:
        estimator: the Estimator (``encode_batch`` and ``localize_batch`` are used).
        frames: ``Frame`` objects in bag order (e.g. a ``BagReader``); only ``stamp_ns``,
            ``points`` ((N, 3) float32, sensor frame), ``pose`` ((4, 4) ``T_map_sensor`` or None)
            and ``error`` are read. Frame ``k`` of the iteration is scan index ``k``.
        options: batch settings (defaults: :class:`BatchOptions`).
        on_batch: called with the number of tuples after every ``localize_batch`` call (progress).

    Memory stays bounded: clouds are held only until encoded (at most ``encode_batch_size``),
    features only while a later tuple can still use them, results only until every earlier scan is
    done (at most about ``batch_size + encode_batch_size`` tuples wait for the denoiser).
    """
    import torch

    opt = options or BatchOptions()
    encode_batch_size = opt.encode_batch_size
    if encode_batch_size is None:
        hint = getattr(estimator, "encode_batch_hint", None)
        encode_batch_size = int(hint()) if callable(hint) else 16
    span = (opt.tuple_size - 1) * opt.spacing
    features: dict[int, Any] = {}  # frame index -> (D,) feature, for valid encoded frames
    failed: dict[int, str] = {}  # frame index -> own failure reason, for recent frames
    to_encode: list[tuple[int, np.ndarray]] = []
    waiting: list[tuple[ScanResult, tuple[int, ...]]] = []  # rows whose tuple is not yet denoised
    rows: deque[ScanResult] = deque()  # every row not yet yielded, in input order
    done: set[int] = set()  # ids of rows in ``rows`` that are final

    def encode() -> None:
        if not to_encode:
            return
        feats = estimator.encode_batch([pts for _, pts in to_encode])
        for k, (idx, _) in enumerate(to_encode):
            features[idx] = feats[k]
        to_encode.clear()

    def run(feats) -> list:
        return estimator.localize_batch(feats, num_samples=opt.num_samples, steps=opt.steps, seed=opt.seed)

    def denoise(feats) -> list:
        """Estimates of a stacked batch (B, T, D); a ValueError (e.g. all samples non-finite) is
        narrowed down to its tuple(s) and returned in their place, the others keep their poses."""
        try:
            return run(feats)
        except ValueError:
            estimates = []
            for k in range(len(feats)):
                try:
                    estimates.extend(run(feats[k : k + 1]))
                except ValueError as exc:
                    estimates.append(exc)
            return estimates

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="denoiser") if opt.pipelined else None
    jobs: deque[tuple[list, Future]] = deque()  # submitted batches, oldest first (at most 2)

    def collect(block: bool) -> None:
        while jobs and (block or jobs[0][1].done()):
            chunk, fut = jobs.popleft()
            finish(chunk, fut.result())

    def localize(all_ready: bool) -> None:
        # Called right after encode(): every waiting tuple's frames have features by then.
        while waiting and (len(waiting) >= opt.batch_size or all_ready):
            chunk, rest = waiting[: opt.batch_size], waiting[opt.batch_size :]
            feats = torch.stack([torch.stack([features[j] for j in t]) for _, t in chunk])  # a copy
            waiting[:] = rest
            if pool is None:
                finish(chunk, denoise(feats))
                continue
            jobs.append((chunk, pool.submit(denoise, feats)))
            while len(jobs) > 2:  # bounded: wait for the oldest batch
                chunk0, fut = jobs.popleft()
                finish(chunk0, fut.result())

    def finish(chunk: list[tuple[ScanResult, tuple[int, ...]]], estimates: list) -> None:
        for (row, _), est in zip(chunk, estimates, strict=True):
            if isinstance(est, ValueError):
                row.status, row.reason, row.detail = FAILED, ESTIMATOR_ERROR, str(est)
            elif not _finite(est):
                row.status, row.reason = FAILED, NON_FINITE_POSE
                row.detail = f"x={est.x} y={est.y} yaw={est.yaw}, covariance finite: "
                row.detail += str(bool(np.all(np.isfinite(est.covariance))))
            else:
                row.estimate = est
            done.add(id(row))
        if on_batch is not None:
            on_batch(len(chunk))

    def prune(next_index: int) -> None:
        keep_from = next_index - span
        if waiting:
            keep_from = min(keep_from, min(t[0] for _, t in waiting))
        for store in (features, failed):
            for idx in [k for k in store if k < keep_from]:
                del store[idx]

    def drain() -> Iterator[ScanResult]:
        while rows and id(rows[0]) in done:
            row = rows.popleft()
            done.discard(id(row))
            yield row

    try:
        for i, frame in enumerate(frames):
            gt = None if frame.pose is None else pose2d_of(np.asarray(frame.pose, dtype=np.float64))
            row = ScanResult(index=i, stamp_ns=int(frame.stamp_ns), status=OK, gt=gt)
            rows.append(row)
            own = _frame_failure(frame, opt.min_points)
            if own is not None:
                row.status, (row.reason, row.detail) = FAILED, own
                failed[i] = own[0]
                done.add(id(row))
            else:
                to_encode.append((i, np.asarray(frame.points, dtype=np.float32)))
                members = tuple_indices(i, opt.spacing, opt.tuple_size)
                bad = [] if members is None else [j for j in members[:-1] if j in failed]
                if members is None:
                    row.status, row.reason = FAILED, NO_TUPLE_YET
                    row.detail = f"first pose at scan {span} (spacing {opt.spacing})"
                    done.add(id(row))
                elif bad:
                    row.status, row.reason, row.tuple = FAILED, TUPLE_FRAME_INVALID, members
                    row.detail = "; ".join(f"scan {j}: {failed[j]}" for j in bad)
                    done.add(id(row))
                else:
                    row.tuple = members
                    waiting.append((row, members))
            if len(to_encode) >= encode_batch_size:
                encode()
                localize(all_ready=False)
            collect(block=False)
            prune(i + 1)
            yield from drain()
        encode()
        localize(all_ready=True)
        collect(block=True)
        yield from drain()
        if rows:  # every row is final once all tuples are denoised
            raise RuntimeError(f"localize_frames: {len(rows)} results left undone (internal error)")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------------------------
# Output writers
# ---------------------------------------------------------------------------------------------


def yaw_to_quat(yaw: float) -> tuple[float, float, float, float]:
    """Planar rotation about z by ``yaw`` radians -> quaternion (x, y, z, w), w >= 0 for yaw in (−π, π]."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def tum_stamp(stamp_ns: int) -> str:
    """Stamp in seconds with nanosecond precision, exact (integer arithmetic): 12.000000345."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"


UNKNOWN_VARIANCE = 1.0e6  # variance of the dimensions not estimated (z, roll, pitch), as the node


def _cov6(cov3: np.ndarray) -> list[float]:
    """3×3 covariance of (x, y, yaw) -> row-major 6×6 of (x, y, z, roll, pitch, yaw) (ROS order).

    Rows/columns 0, 1, 5 take the symmetrised (x, y, yaw) block; z, roll and pitch are not estimated
    and get :data:`UNKNOWN_VARIANCE` on the diagonal (the ROS convention for "unknown", the same as
    the localizer node's), so the result is positive definite whenever ``cov3`` is.
    """
    c = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    cov = np.zeros((6, 6))
    idx = np.array([0, 1, 5])
    cov[np.ix_(idx, idx)] = 0.5 * (c + c.T)
    cov[[2, 3, 4], [2, 3, 4]] = UNKNOWN_VARIANCE
    return cov.reshape(-1).tolist()


class PoseBagWriter:
    """rosbag2 bag of ``geometry_msgs/msg/PoseWithCovarianceStamped`` (Jazzy, CDR), one per posed scan.

    Each message carries the scan's stamp and ``frame_id`` (the map frame); position (x, y, 0),
    orientation the yaw quaternion, covariance the 6×6 expansion of the 3×3 (x, y, yaw) one. Failed
    scans have no message (they are rows of the CSV). The pose is that of the scan's frame (the
    points' frame, like the bag's ground truth). ``map_info`` goes into the bag's custom
    metadata as ``bevdiffloc.<key>`` (JSON for non-strings). Context manager; an exception inside
    the block aborts the bag.
    """

    MSGTYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"

    def __init__(
        self,
        path: str | Path,
        *,
        frame_id: str = "map",
        topic: str = "/pose",
        map_info: dict | None = None,
        storage: str = "mcap",
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise BatchError(f"PoseBagWriter: storage must be one of {sorted(plugins)}, got {storage!r}")
        self.path = Path(path)
        self.frame_id = frame_id
        self.topic = topic
        self.count = 0
        self._ts = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.path, version=9, storage_plugin=plugins[storage])
        self._map_info = dict(map_info or {})
        self._conn = None

    def __enter__(self) -> PoseBagWriter:
        self._writer.open()
        for key, value in self._map_info.items():
            text = value if isinstance(value, str) else json.dumps(value)
            self._writer.set_custom_data(f"bevdiffloc.{key}", text)
        self._conn = self._writer.add_connection(self.topic, self.MSGTYPE, typestore=self._ts)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._writer.close()
        else:
            self._writer.abort()

    def message(self, result: ScanResult):
        """The rosbags message for a posed result."""
        t = self._ts.types
        est = result.estimate
        sec, nsec = divmod(result.stamp_ns, 1_000_000_000)
        qx, qy, qz, qw = yaw_to_quat(float(est.yaw))
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(est.x), y=float(est.y), z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )
        return t[self.MSGTYPE](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=self.frame_id
            ),
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=pose, covariance=np.array(_cov6(est.covariance), dtype=np.float64)
            ),
        )

    def write(self, result: ScanResult) -> None:
        """Write the pose of a posed result (failed results are skipped)."""
        if not result.ok:
            return
        data = self._ts.serialize_cdr(self.message(result), self.MSGTYPE)
        self._writer.write(self._conn, result.stamp_ns, data)
        self.count += 1


class TumWriter:
    """TUM trajectory file: ``stamp_s x y z qx qy qz qw`` per posed scan (evo's ``tum`` format).

    A ``#`` header line names the columns (evo skips comment lines). Stamps in seconds with all
    nine nanosecond digits, positions in metres to the micrometre, z = 0; failed scans have no line.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.count = 0
        self._fh = None

    def __enter__(self) -> TumWriter:
        self._fh = open(self.path, "w", encoding="utf-8")
        self._fh.write("# timestamp tx ty tz qx qy qz qw\n")
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._fh.close()

    def write(self, result: ScanResult) -> None:
        """One line for a posed result."""
        if not result.ok:
            return
        e = result.estimate
        q = yaw_to_quat(float(e.yaw))
        vals = f"{float(e.x):.6f} {float(e.y):.6f} 0.0 " + " ".join(f"{v:.9f}" for v in q)
        self._fh.write(f"{tum_stamp(result.stamp_ns)} {vals}\n")
        self.count += 1


_COV_NAMES = ("x", "y", "yaw")
CSV_COLUMNS = (
    ["index", "stamp_ns", "status", "reason", "detail", "x", "y", "yaw"]
    + [f"cov_{a}_{b}" for a in _COV_NAMES for b in _COV_NAMES]
    + ["confidence", "in_bounds", "tuple"]
)
GT_COLUMNS = ["gt_x", "gt_y", "gt_yaw", "e_t_m", "e_yaw_deg"]


class CsvWriter:
    """CSV with one row per input scan: stamp, status/reason, pose, 3×3 covariance, confidence.

    Columns :data:`CSV_COLUMNS` (pose in metres/radians in the map frame, ``cov_a_b`` the (a, b)
    term of the (x, y, yaw) covariance, ``tuple`` the frame indices joined by ``;``), plus
    :data:`GT_COLUMNS` when ``with_gt`` (ground truth and the errors of ``evaluate.pose_errors``;
    empty where the scan has no pose or no ground truth). Failed rows leave the pose columns empty.
    """

    def __init__(self, path: str | Path, *, with_gt: bool = False) -> None:
        self.path = Path(path)
        self.with_gt = with_gt
        self.count = 0
        self._fh = None
        self._csv = None

    def __enter__(self) -> CsvWriter:
        self._fh = open(self.path, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(CSV_COLUMNS + (GT_COLUMNS if self.with_gt else []))
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._fh.close()

    def write(self, result: ScanResult) -> None:
        """One row for any result."""
        row: list[Any] = [result.index, result.stamp_ns, result.status]
        row += [result.reason or "", result.detail or ""]
        est = result.estimate if result.ok else None
        if est is not None:
            cov = np.asarray(est.covariance, dtype=np.float64).reshape(-1)
            row += [repr(float(est.x)), repr(float(est.y)), repr(float(est.yaw))]
            row += [repr(float(c)) for c in cov]
            row += [repr(float(est.confidence)), int(bool(est.in_bounds))]
        else:
            row += [""] * 14
        row.append("" if result.tuple is None else ";".join(str(j) for j in result.tuple))
        if self.with_gt:
            if result.gt is None:
                row += [""] * 5
            else:
                row += [repr(float(v)) for v in result.gt]
                if est is None:
                    row += ["", ""]
                else:
                    from bevdiffloc_core.evaluate import pose_errors

                    e_t, e_y = pose_errors(
                        np.array([[est.x, est.y, est.yaw]], dtype=np.float64), result.gt[None, :]
                    )
                    row += [repr(float(e_t[0])), repr(float(e_y[0]))]
        self._csv.writerow(row)
        self.count += 1


# ---------------------------------------------------------------------------------------------
# One bag -> one output directory
# ---------------------------------------------------------------------------------------------


@dataclass
class BagSummary:
    """Counts and settings of one processed bag (also written as ``summary.json``)."""

    bag: str
    output: str
    points_topic: str | None
    scans: int = 0
    posed: int = 0
    failed: dict[str, int] = field(default_factory=dict)
    with_gt: bool = False
    metrics: dict[str, Any] | None = None
    options: dict[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None
    skipped: bool = False

    def line(self) -> str:
        """One human-readable line: scans, poses, failures by reason."""
        fails = ", ".join(f"{k} {v}" for k, v in sorted(self.failed.items())) or "none"
        state = " (already complete, skipped)" if self.skipped else ""
        return (
            f"{self.bag}: {self.scans} scans, {self.posed} poses, {sum(self.failed.values())} failed "
            f"[{fails}] -> {self.output}{state}"
        )


def output_name(bag: str | Path) -> str:
    """Output directory name of a bag: the rosbag2 directory's name, or a bag file's stem."""
    p = Path(bag)
    return p.name if p.is_dir() else p.stem


def check_map_compatible(model_map: dict | None, bag_map: dict | None, checkpoint: str, bag: str) -> None:
    """Raise :class:`BatchError` when the checkpoint's map and the bag's map are known to differ.

    Compared where both sides state them: ``dataset``, and the map origin in the dataset's global
    frame (checkpoint ``origin`` or ``map_origin``, bag ``map_origin``; equal within 1 m in x, y). A
    model regresses poses in the frame of the map it was trained on, so another map gives wrong poses.
    """
    model_map, bag_map = model_map or {}, bag_map or {}
    problems = []
    if model_map.get("dataset") and bag_map.get("dataset") and model_map["dataset"] != bag_map["dataset"]:
        problems.append(f"dataset {model_map['dataset']!r} (model) vs {bag_map['dataset']!r} (bag)")
    mo = model_map.get("map_origin", model_map.get("origin"))
    bo = bag_map.get("map_origin")
    if mo is not None and bo is not None:
        mo = json.loads(mo) if isinstance(mo, str) else mo
        bo = json.loads(bo) if isinstance(bo, str) else bo
        if np.linalg.norm(np.asarray(mo, dtype=float)[:2] - np.asarray(bo, dtype=float)[:2]) > 1.0:
            problems.append(f"map origin {list(mo)} (model) vs {list(bo)} (bag)")
    if problems:
        raise BatchError(
            f"checkpoint {checkpoint} was trained on another map than bag {bag}: {'; '.join(problems)}. "
            "Fix: pass --checkpoint with a model trained on this bag's map."
        )


def _metrics_and_figures(results: Sequence[ScanResult], out: Path, name: str, failed: int) -> dict[str, Any]:
    """Evaluation table and figures of the posed scans with ground truth, by ``evaluate``'s code.

    Writes ``evaluation.md`` (the paper-style table and the detail table), ``trajectory_success.png``
    (Fig. 3 style), ``trajectory_yaw_error.png`` (Fig. 4 style) and ``error_cdf.png`` into ``out``.
    Scans without a pose are not in the metrics; their number is stated under the table.
    """
    from bevdiffloc_core import evaluate

    pred = np.array([[r.estimate.x, r.estimate.y, r.estimate.yaw] for r in results], dtype=np.float64)
    gt = np.stack([r.gt for r in results])
    cov = np.stack([np.asarray(r.estimate.covariance, dtype=np.float64).reshape(3, 3) for r in results])
    e_t, e_y = evaluate.pose_errors(pred, gt)
    summary = evaluate.summarise(e_t, e_y, inside95=evaluate.inside_ellipse(pred, gt, cov))
    text = (
        evaluate.markdown_table({"BEVDiffLoc": {name: summary}}, overall=False)
        + "\n"
        + evaluate.detail_table({name: summary})
        + f"\n{summary.frames} scans with a pose and ground truth; {failed} scans without a pose "
        "(see poses.csv, column reason) are not in the metrics.\n"
    )
    (out / "evaluation.md").write_text(text, encoding="utf-8")
    evaluate.plot_trajectory(out / "trajectory_success.png", gt, pred, e_t, e_y, mode="success", title=name)
    evaluate.plot_trajectory(out / "trajectory_yaw_error.png", gt, pred, e_t, e_y, mode="yaw", title=name)
    evaluate.plot_cdf(out / "error_cdf.png", {name: (e_t, e_y)}, title=name)
    return summary.to_dict()


def process_bag(
    estimator: Estimator,
    bag: str | Path,
    out_root: str | Path,
    options: BatchOptions | None = None,
    *,
    points_topic: str | None = None,
    pose_topic: str = "/pose",
    checkpoint: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> BagSummary:
    """Localise every scan of one bag and write ``out_root/<bag name>/``.

    Contents: ``poses/`` (rosbag2 MCAP bag, PoseWithCovarianceStamped on ``pose_topic``),
    ``poses.tum``, ``poses.csv`` (one row per scan), ``summary.json``; with ground truth also
    ``evaluation.md``, ``trajectory_success.png``, ``trajectory_yaw_error.png``, ``error_cdf.png``.
    Everything is written into ``out_root/.<bag name>.partial/`` and renamed when complete. A
    complete output with the same settings (options, topics, checkpoint path and SHA-256) is kept
    (``skipped``); with other settings it is an error unless ``overwrite``. A left-over
    ``.partial`` directory (an interrupted run) is removed.

    Raises:
        BagError: the bag cannot be read (from ``bags.BagReader``).
        BatchError: output conflict or the checkpoint's map differs from the bag's.
    """
    from tqdm import tqdm

    from bevdiffloc_core.bags import BagReader

    opt = options or BatchOptions()
    bag = Path(bag)
    out_root = Path(out_root)
    name = output_name(bag)
    final = out_root / name
    partial = out_root / f".{name}.partial"
    # batch sizes and pipelining are not settings: they do not change a pose (tested), only the speed
    speed_only = ("batch_size", "encode_batch_size", "pipelined")
    settings = {k: v for k, v in asdict(opt).items() if k not in speed_only}
    settings.update(pose_topic=pose_topic, points_topic=points_topic)
    settings["checkpoint"] = checkpoint
    precision = getattr(estimator, "precision", "float32")
    if precision != "float32":  # float32 outputs keep the settings they were written with
        settings["precision"] = precision
    if checkpoint is not None and Path(checkpoint).is_file():  # a retrained model at the same path
        settings["checkpoint_sha256"] = _sha256(Path(checkpoint))
    if final.exists():
        old = _read_summary(final)
        old_settings = {k: v for k, v in (old or {}).get("settings", {}).items() if k not in speed_only}
        same = old is not None and old_settings == settings and old.get("bag") == str(bag)
        if same and not overwrite:
            summary = BagSummary(**{k: v for k, v in old.items() if k in BagSummary.__dataclass_fields__})
            summary.skipped = True
            return summary
        if not overwrite:
            raise BatchError(
                f"output {final} exists from another run (different bag or settings). "
                "Fix: pass --overwrite, or choose another --out directory."
            )
    if partial.exists():
        shutil.rmtree(partial)
    out_root.mkdir(parents=True, exist_ok=True)
    partial.mkdir()
    try:
        with BagReader(bag, points_topic=points_topic) as reader:
            check_map_compatible(
                getattr(estimator, "map_info", None), reader.map_info, str(checkpoint), str(bag)
            )
            with_gt = len(reader.ground_truth_stamps) > 0
            model_map = getattr(estimator, "map_info", None) or {}
            map_frame = str(reader.map_info.get("map_frame") or model_map.get("frame_id") or "map")
            summary = BagSummary(
                bag=str(bag), output=str(final), points_topic=reader.points_topic, with_gt=with_gt,
                options=asdict(opt), checkpoint=checkpoint,
            )
            keep = [] if with_gt else None
            bar = tqdm(reader, total=len(reader), desc=name, unit="scan", disable=not progress)
            pose_bag = PoseBagWriter(
                partial / "poses", frame_id=map_frame, topic=pose_topic, map_info=reader.map_info
            )
            with (
                pose_bag as bag_w,
                TumWriter(partial / "poses.tum") as tum_w,
                CsvWriter(partial / "poses.csv", with_gt=with_gt) as csv_w,
            ):
                for result in localize_frames(estimator, bar, opt):
                    bag_w.write(result)
                    tum_w.write(result)
                    csv_w.write(result)
                    summary.scans += 1
                    if result.ok:
                        summary.posed += 1
                    else:
                        summary.failed[result.reason] = summary.failed.get(result.reason, 0) + 1
                    if keep is not None and result.ok and result.gt is not None:
                        keep.append(result)
            bar.close()
        if summary.scans != len(reader):
            raise BatchError(
                f"bag {bag}: read {summary.scans} scans but its index lists {len(reader)} "
                "(the bag is truncated or corrupt). Fix: re-record or repair the bag."
            )
        if keep:
            summary.metrics = _metrics_and_figures(keep, partial, name, summary.scans - summary.posed)
        record = asdict(summary)
        record["settings"] = settings
        (partial / "summary.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        if final.exists():  # overwrite: move the old one aside first, so the swap is quick
            trash = out_root / f".{name}.old"
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(final, trash)
            shutil.rmtree(trash)
        os.replace(partial, final)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return summary


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_summary(final: Path) -> dict | None:
    try:
        return json.loads((final / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
