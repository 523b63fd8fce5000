"""The one path from a scan to a pose: :class:`Localizer`, for the node, ``bag_to_poses`` and ``evaluate``.

``Localizer(model, params, verifier).feed(frame) -> Result`` takes one scan (a ``bags.Frame``: points
(N, 3) float32 in the sensor frame, stamp, optional ground truth) at a time, in stamp order, through
its stages, each in its own module:

1. **scan input** (``scan_input``): decode and check, each refusal with its reason (``REJECTED``; the
   scan is not cached);
2. **the tuple stage** (``tuples.TupleStage``): every accepted scan is coded once (the model's
   ``code_batch``) and cached; the pose of scan ``t`` comes from its past-only tuple. No pose before a
   full tuple exists (``BUFFERING``, with ``no_tuple_yet`` or ``tuple_frame_invalid``);
3. **the model** (a ``protocols.PoseModel``, ``estimator.Estimator``): its own pose of the tuple
   (``model_pose``), and the database's hypotheses;
4. **the map stage** (``mapping.stage.MapStage``, with a map): the track, the global step and the
   choice between them;
5. **pose output** (``pose_output.PoseOutput``): base frame, flags and covariance.

``feed`` = :meth:`Localizer.finish` (:meth:`Localizer.prepare` (frame)): ``prepare`` checks, codes and
caches (a ``result.Pending`` when the scan has a tuple or a track to follow), ``finish`` places it; the
node runs them in two threads. The batch scheduler (``batch.localize_frames``) calls the same pieces
with batched model calls: :meth:`check`, :meth:`add` with a code from :meth:`encode_batch`,
:meth:`complete` with an estimate from :meth:`estimates`. So node and offline tools agree by
construction.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from bevdiffloc_core import scan_input
from bevdiffloc_core.deferred import DeferredCheck
from bevdiffloc_core.mapping.loader import load_verifier, map_file, start_map_process
from bevdiffloc_core.mapping.remote import RemoteVerifier
from bevdiffloc_core.mapping.stage import MapStage
from bevdiffloc_core.memory import release_free_heap
from bevdiffloc_core.params import LocalizerParams, ParamError, checkpoint_path
from bevdiffloc_core.pose_output import PoseOutput, covariance6, sensor_to_base, yaw_quaternion
from bevdiffloc_core.protocols import PoseModel
from bevdiffloc_core.result import (
    ALL_NON_FINITE,
    BAD_CLOUD,
    BUFFERING,
    EMPTY_CLOUD,
    ESTIMATOR_ERROR,
    INPUT_REASONS,
    INTERNAL_ERROR,
    NO_TUPLE_YET,
    NON_FINITE_POSE,
    POSE,
    READY,
    REASONS,
    REJECTED,
    TOO_FEW_POINTS,
    TOO_MANY_POINTS,
    TUPLE_FRAME_INVALID,
    Pending,
    Result,
)
from bevdiffloc_core.scan_input import stamp_ns_of
from bevdiffloc_core.tuples import TupleStage

__all__ = [
    "POSE", "READY", "BUFFERING", "REJECTED", "REASONS", "INPUT_REASONS",
    "BAD_CLOUD", "TOO_MANY_POINTS", "EMPTY_CLOUD", "ALL_NON_FINITE", "TOO_FEW_POINTS", "NO_TUPLE_YET",
    "TUPLE_FRAME_INVALID", "ESTIMATOR_ERROR", "NON_FINITE_POSE", "INTERNAL_ERROR",
    "Result", "Pending", "Localizer", "load_estimator", "load_localizer",
    "covariance6", "sensor_to_base", "yaw_quaternion", "stamp_ns_of",
]


def load_estimator(params: LocalizerParams):
    """The Estimator for ``params`` (checkpoint "" = the shipped model, device, threads 0 = all, precision).

    Threads: with ``pipelined`` (the node's encoder and denoiser threads, or the batch tools' two
    stages, share one Estimator) every stage runs on one torch thread, set once here and never changed
    afterwards (``Estimator.share``): each pipeline thread then has a core of its own, and no thread
    changes the process-wide count while the other computes. Without ``pipelined`` the "auto" policy
    gives heavy stages up to ``threads``.

    Only the inference copy of the network is kept (``Estimator.drop_loaded_model``: ``model`` is None).

    Raises CheckpointError (missing or unreadable checkpoint), ValueError/RuntimeError (bad device).
    """
    from bevdiffloc_core.estimator import Estimator

    est = Estimator.from_checkpoint(checkpoint_path(params.checkpoint), device=params.device,
                                    threads=params.threads or None, precision=params.precision,
                                    query_turns=params.query_turns,
                                    database_search=params.database_search)
    est.drop_loaded_model()  # inference runs on its copy; the precision and search are fixed at start
    if params.pipelined:
        est.share()
    return est


def load_localizer(params: LocalizerParams, model: PoseModel | None = None,
                   warmup: bool = False, process=None) -> Localizer:
    """The Localizer of ``params``: its model (``model``, or :func:`load_estimator`) and its map
    (``mapping.loader.load_verifier``). The node and every tool build it here. Raises CheckpointError /
    MapError naming the file and the fix.

    ``warmup``: run the model's warm-up (:meth:`Localizer.warmup`) on a thread of its own while the
    map's structures are built (seconds in ``Localizer.warmup_seconds``). It draws no random numbers
    the scans use, so the poses are those of a warm-up run before the first scan.

    With ``map_process`` the map's registration process starts first, so that it loads and builds
    the map while the model loads (``process``: one :func:`~bevdiffloc_core.mapping.loader.start_map_process`
    started before a ``model`` given here was loaded)."""
    if process is None:
        process = start_map_process(params)  # it builds the map while the model loads
    try:
        if model is None:
            model = load_estimator(params)
        elif params.pipelined:
            model.share()  # two threads (encoder and denoiser) use it: one torch thread each
    except BaseException:
        if process is not None:
            process.stop()
        raise
    warm = _WarmUp(model, params) if warmup else None
    try:
        verifier = load_verifier(params, model, f"checkpoint {model.name}", process=process)
        if isinstance(verifier, RemoteVerifier):
            verifier.wait_ready()  # the first scan finds the map built
    except BaseException:
        if warm is not None:
            warm.join(raise_error=False)  # the map's error (naming the file and the fix) is the one told
        raise
    try:
        seconds = warm.join() if warm is not None else 0.0
        loc = Localizer(model, params, verifier)  # ParamError for what this model cannot do
    except BaseException:
        if isinstance(verifier, RemoteVerifier):
            verifier.close()
        raise
    loc.warmup_seconds = seconds
    release_free_heap()
    return loc


def warm_model(model: PoseModel, params: LocalizerParams, steps: int, repeats: int = 2) -> float:
    """Run the model ``repeats`` times on a synthetic cloud (no buffer is touched); returns seconds taken.
    With ``seed`` -1 it samples from a generator of its own, so the scans' draws are not moved."""
    rng = np.random.default_rng(0)
    ang, rad = rng.uniform(-np.pi, np.pi, 20000), rng.uniform(3.0, 40.0, 20000)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.5, 3.0, 20000)], 1)
    seed = params.seed if params.seed >= 0 else 0
    t0 = time.perf_counter()
    for _ in range(repeats):
        code = model.code_batch([pts.astype(np.float32)])[0]
        model.estimate([(code,) * model.tuple_size], params.num_samples, steps, seed, params.model_pose)
    return time.perf_counter() - t0


class _WarmUp:
    """:func:`warm_model` on a thread of its own; :meth:`join` returns its seconds or raises its error."""

    def __init__(self, model: PoseModel, params: LocalizerParams) -> None:
        path = map_file(params)
        steps = params.hypothesis_steps if path is not None and path.is_file() else params.steps
        self._out: list = []
        self._thread = threading.Thread(target=self._run, args=(model, params, steps), name="model-warmup",
                                        daemon=True)
        self._thread.start()

    def _run(self, model, params, steps) -> None:
        try:
            self._out.append(warm_model(model, params, steps, repeats=1))
        except BaseException as exc:  # re-raised by join, in the caller's thread
            self._out.append(exc)

    def join(self, raise_error: bool = True) -> float:
        self._thread.join()
        if isinstance(self._out[0], BaseException):
            if raise_error:
                raise self._out[0]
            return 0.0
        return self._out[0]


class _Deferred:
    """A scan's frame code, computed when a tuple first needs it (:meth:`Localizer.encode_batch`); its
    points are dropped once it is."""

    __slots__ = ("points", "code")

    def __init__(self, points) -> None:
        self.points, self.code = points, None

    def resolve(self, model: PoseModel):
        if self.code is None:
            self.code, self.points = model.code_batch([self.points])[0], None
        return self.code


class Localizer:
    """Scans in stamp order -> :class:`Result` (one object per stream; not thread-safe, except that
    :meth:`finish` of one scan may run while :meth:`prepare` handles the next).

    ``model``: a :class:`~bevdiffloc_core.protocols.PoseModel`. ``params``: LocalizerParams (validated
    here). ``verifier``: a ``mapping.MapVerifier`` (the map stage is built on it), or None: the model alone.
    """

    def __init__(self, model: PoseModel, params: LocalizerParams | None = None, verifier=None) -> None:
        self.model = model
        self.params = params or LocalizerParams()
        self.params.validate()
        self._check_model_pose(self.params)
        self.tuples = TupleStage(self.params, model.tuple_size)
        self.output = PoseOutput(self.params)
        self.map = MapStage(verifier, model, self.params) if verifier is not None else None
        self.warmup_seconds = 0.0  # load_localizer(warmup=True): the warm-up run beside the map's build
        self.checks = DeferredCheck()  # the model check answered later (model_check_delay)
        self._apply(self.params)

    @property
    def estimator(self) -> PoseModel:
        """The model (the name the tools know)."""
        return self.model

    @property
    def verifier(self):
        """The map's ``MapVerifier``, or None without a map."""
        return None if self.map is None else self.map.verifier

    @property
    def sequential(self) -> bool:
        """Whether each scan's pose depends on the previous scan's (tracking against a map): the batch
        scheduler then finishes scans one by one, in order, exactly as the node does."""
        return self.map is not None and self.map.tracking

    def request_global(self) -> None:
        """The next scan with a tuple gets a global step, whatever the track says (``relocalize``)."""
        if self.map is not None:
            self.map.request_global()

    # ------------------------------------------------------------------ settings
    def _check_model_pose(self, params: LocalizerParams) -> None:
        """``model_pose: lookup`` needs a checkpoint with a feature database: refuse it up front (one
        clear error) instead of rejecting every scan."""
        if params.model_pose == "lookup" and not self.model.has_database:
            raise ParamError(f"parameter model_pose = 'lookup' needs a feature database, and "
                             f"{self.model.name} has none: set model_pose to denoiser, or use a staged "
                             f"checkpoint (train --config config/train_small_cnn.yaml)")

    def set_params(self, params: LocalizerParams) -> None:
        """Apply new (validated) parameters; a new tuple spacing/tolerance empties the buffer. A model
        check in flight is waited for and dropped first (the model is reconfigured)."""
        params.validate()
        self._check_model_pose(params)
        self.checks.drop()
        self.params = params
        self.tuples.configure(params)
        self.output.configure(params)
        if self.map is not None:
            self.map.configure(params)
        self._apply(params)

    def _apply(self, params: LocalizerParams) -> None:
        """The model's covariance model of its own pose (``model_covariance_*``)."""
        self.model.set_covariance(*params.model_covariance_scale, *params.model_covariance_floor)

    def reset(self) -> None:
        """Forget every cached scan and the track (a new recording starts)."""
        self.checks.drop()
        self.tuples.reset()
        if self.map is not None:
            self.map.reset()

    @property
    def steps(self) -> int:
        """DDIM steps per sample: ``hypothesis_steps`` with a map (the model's samples are hypotheses the
        map checks), else ``steps``."""
        return self.params.hypothesis_steps if self.map is not None else self.params.steps

    @property
    def seed(self) -> int | None:
        """The sampler seed passed with every tuple (None = the estimator's running generator)."""
        return None if self.params.seed < 0 else self.params.seed

    # ------------------------------------------------------------------ one scan, whole
    def feed(self, frame, num_samples: int | None = None) -> Result:
        """Check, code, cache and (when a tuple exists) localise one frame."""
        return self.finish(self.prepare(frame, num_samples))

    def decode(self, msg, index: int = 0):
        """A PointCloud2 (rclpy or rosbags message) -> ``bags.Frame``, or the REJECTED result
        (``scan_input.decode``); ``index``: the scan's position in the stream (frames-mode tuples)."""
        frame, why = scan_input.decode(msg, index, self.params.max_points)
        return frame if why is None else self.reject(self._rejected(frame, why))

    def prepare_cloud(self, msg, index: int = 0, num_samples: int | None = None) -> Result | Pending:
        """:meth:`decode` then :meth:`prepare` (the node's first stage)."""
        frame = self.decode(msg, index)
        return frame if isinstance(frame, Result) else self.prepare(frame, num_samples)

    def prepare(self, frame, num_samples: int | None = None) -> Result | Pending:
        """Check, code and cache one frame: REJECTED, BUFFERING, or a Pending for :meth:`finish` (only
        this step touches the buffer). In global mode with a map it also runs the model and finds the
        database's hypotheses, so the node's first thread carries the model while the second registers."""
        t0 = time.perf_counter()
        rejected = self.check(frame)
        if rejected is not None:
            return self.reject(rejected)
        t1 = time.perf_counter()
        code = self.encode_batch([np.asarray(frame.points, dtype=np.float32)])[0]
        out = self.add(frame, code, num_samples)
        out.timings.update(check=t1 - t0, encode=time.perf_counter() - t1)
        if isinstance(out, Pending) and self.map is not None and not self.sequential:
            t0 = time.perf_counter()
            out.model_estimate = self._localize(out)
            t1 = time.perf_counter()
            out.neighbours = self.map.neighbours(out)
            out.timings.update(localize=t1 - t0, neighbours=time.perf_counter() - t1)
        return out

    # ------------------------------------------------------------------ the pieces
    def _rejected(self, frame, why: scan_input.Rejection) -> Result:
        return Result(index=int(frame.index), stamp_ns=int(frame.stamp_ns), kind=REJECTED, reason=why.reason,
                      detail=why.detail, points=why.points, gt=self.output.ground_truth(frame))

    def check(self, frame) -> Result | None:
        """The REJECTED result for a frame that cannot be used by itself, else None (changes nothing)."""
        why = scan_input.check(frame, self.params.min_points, self.params.max_points)
        return None if why is None else self._rejected(frame, why)

    def reject(self, result: Result) -> Result:
        """Record a rejected scan (a later tuple that wants it says so: ``tuple_frame_invalid``)."""
        self.tuples.reject(result.index, result.stamp_ns, result.reason)
        return result

    def encode_batch(self, points_list) -> list:
        """Scans [(N_i, 3)] -> their frame codes (``estimator.FrameCode``), once per scan. While tracking
        against a map the codes are deferred: a scan is coded only when a tuple that holds it goes to the
        model (the model check, a global step), so a tracked scan costs no encoder and no database query."""
        if self.sequential:
            return [_Deferred(p) for p in points_list]
        return self.model.code_batch(points_list)

    def add(self, frame, code, num_samples: int | None = None) -> Result | Pending:
        """Cache an accepted frame's code (``estimator.FrameCode``): BUFFERING, or a Pending with the
        tuple's codes (or, without a tuple, the cloud for the track)."""
        sel = self.tuples.add(frame.index, frame.stamp_ns, code)
        out = Result(index=int(frame.index), stamp_ns=int(frame.stamp_ns), kind=BUFFERING,
                     points=len(frame.points), buffer_event=sel.event, gt=self.output.ground_truth(frame))
        has_tuple = sel.items is not None
        cloud = frame.points if self.map is not None and self.map.wants_cloud(has_tuple) else None
        if not has_tuple:
            out.reason, out.detail = sel.reason, sel.detail
            return out if cloud is None else Pending(out, cloud=cloud)
        out.exact_tuple = sel.exact
        out.tuple = tuple(i for i, _ in sel.items)
        out.num_samples = int(num_samples or self.params.num_samples)
        return Pending(out, codes=tuple(c for _, c in sel.items), num_samples=out.num_samples, cloud=cloud)

    def estimates(self, works: list[Pending]) -> list:
        """The model's PoseEstimates of Pending tuples (one call for the batch); ValueError as the
        model's ``estimate`` gives it. Deferred codes are coded here, each scan once."""
        for w in works:
            w.codes = tuple(c.resolve(self.model) if isinstance(c, _Deferred) else c for c in w.codes)
        try:
            return self.model.estimate([w.codes for w in works], works[0].num_samples, self.steps, self.seed,
                                       self.params.model_pose)
        finally:
            # the model's activations, freed, stay in the arena of the thread that ran it unless given
            # back: a soak's node held 47 MiB less with this (bench/map_process.md)
            release_free_heap()

    def _localize(self, work: Pending):
        """The model's PoseEstimate of one Pending tuple, or the ValueError it raised."""
        try:
            return self.estimates([work])[0]
        except ValueError as exc:  # e.g. every sample non-finite
            return exc

    def finish(self, work: Result | Pending) -> Result:
        """Localise a Pending scan (a Result is returned as it is); safe in another thread than prepare.

        With a map and ``tracking``: the track's prediction is registered first (fine stage); the model
        runs only when there is no verified track, when the model check is due (``model_check_period``)
        or when a global step was requested. With ``model_check_delay`` the check runs beside the
        tracking and a later scan takes its answer (``deferred``)."""
        if not isinstance(work, Pending):
            return work
        if work.model_estimate is not None:  # global mode: prepare() ran the model
            return self.complete(work, work.model_estimate)
        answer = self.checks.due(work.stamp_ns) if self.map is not None else None
        tracked = self.map.track(work) if self.map is not None else None
        switched = None
        if answer is not None:  # a check that switches is tried here (MapStage.retrack)
            work.checked = answer[0]
            if self.map.switches(*answer) and (alt := self.map.retrack(work, *answer, tracked)) is not None:
                tracked, switched = alt, answer[0]
        if tracked is not None and not self.map.needs_model(tracked, work.stamp_ns):
            return self.complete(work, None, tracked, switched)
        if (tracked is not None and work.codes is not None and self.params.model_check_delay > 0
                and self.map.defers_check(work, tracked)):
            self._start_check(work, tracked)
            return self.complete(work, None, tracked, switched)
        self.checks.drop()  # the model runs on this scan: an earlier check's answer no longer matters
        if work.codes is None:  # tracking only (no tuple yet) and the track failed
            out = work.result
            out.kind, out.reason, out.detail = BUFFERING, NO_TUPLE_YET, "track lost and no full tuple yet"
            self.map.reset()
            return out
        t0 = time.perf_counter()
        est = self._localize(work)
        work.timings["localize"] = time.perf_counter() - t0
        return self.complete(work, est, tracked)

    def _start_check(self, work: Pending, tracked) -> None:  # answered model_check_delay later
        self.map.tracker.checked(work.stamp_ns)
        due = work.stamp_ns + int(round(self.params.model_check_delay * 1e9))
        self.checks.start(work.stamp_ns, due, tracked,
                          lambda: self.map.global_of(work, self._localize(work), tracked))

    def complete(self, work: Pending, est, tracked=None, switched=None) -> Result:
        """A Pending scan with the model's ``PoseEstimate`` (or the ValueError it raised, or None when the
        model did not run) -> POSE or REJECTED (``estimator_error``, ``non_finite_pose``). With a map, the
        pose is the map stage's decision; ``tracked``: the tracking step's verdict; ``switched``: the
        verdict of a later-answered check that moved the track before it."""
        out = work.result
        if self.map is None:
            out = self.output.model(out, est)
            if out.ok:
                out.mode, out.model_pose = "model", out.pose.copy()
            return out
        t0 = time.perf_counter()
        d = self.map.decide(work, est, tracked, switched)
        hyps = d.hypotheses if d.hypotheses is not None or work.checked is None else work.checked.hypotheses
        if hyps is not None:  # this scan's global step's, or those of the check it took
            out.hypotheses = np.array([self.output.to_base(h) for h in hyps]).reshape(-1, 3)
        if d.chosen is None:  # the model's pose and covariance, marked unverified
            out = self.output.model(out, est)  # est is never None here: the model runs when a track fails
            if out.ok:
                out.verified, out.mode, out.inlier_ratio = False, d.mode, d.best_ratio
                out.model_pose = out.pose.copy()
        else:
            ran = est is not None and not isinstance(est, ValueError)
            out.model_pose = self.output.to_base(est.pose) if ran else None
            x, y = (float(v) for v in d.chosen.pose[:2])
            out = self.output.verified(out, d.chosen, bool(self.model.in_bounds(x, y)))
            out.mode = d.mode
        out.timings["verify"] = time.perf_counter() - t0
        return out

    def close(self) -> None:
        """Stop what runs beside this Localizer (the map's registration process); idempotent."""
        self.checks.close()
        close = getattr(self.verifier, "close", None)
        if close is not None:
            close()

    def warmup(self, repeats: int = 2) -> float:
        """Run the model on a synthetic cloud (the buffer is untouched); returns seconds taken
        (:func:`warm_model`)."""
        return warm_model(self.model, self.params, self.steps, repeats)
