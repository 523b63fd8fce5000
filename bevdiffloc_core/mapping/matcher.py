""":class:`MapMatcher`: scan-to-map registration with small_gicp, and the inlier test that verifies a pose.

small_gicp (PyPI ``small_gicp``) does the registration; nothing here iterates correspondences itself.
Settings measured on the synthetic benchmark (docs/results/synth_small_map/report.md):

* **target**: what both stages register to, with its point covariances: the map's own points when
  it has at most ``target_points`` (600 k), else the map averaged into voxels of twice its own (the
  shipped town's map: 2.0 M points at 0.4 m -> 0.53 M at 0.8 m, so the start-up's kd-tree and
  covariances take a quarter of the time and memory; a larger map is never averaged further: its
  cost grows with its area, and it is tiled, docs/results/bench/scale.md). A small map keeps its
  points: on a real map (kitti00_a's even key frames, 288 k points) the 0.8 m target let a wrong
  registration of the calibration score 0.922 instead of 0.862, and only 46 % of the right ones
  passed its threshold instead of 96 %;
* **coarse** stage: GICP against the target's KdTree, the scan at ``coarse_source`` (1.2 m) voxels,
  correspondences up to ``coarse_distance`` (4 m): the wide basin that repairs a model pose metres off;
* **fine** stage: VGICP on a Gaussian voxel map of the target at ``fine_voxel`` (1 m), the scan at
  ``fine_source`` (0.8 m), correspondences up to ``fine_distance`` (1 m);
* **tracking** step: the fine stage alone, on the scan's fine voxels thinned evenly to ``track_points``
  (1,500 of a 32-beam scan's 2,700), whose covariances alone are estimated: the step's
  nearest-neighbour searches and iterations are about halved (a tracking step 9.2 -> 5.3 ms in
  process, 12.2 -> 7.7 ms paced at 20 Hz; AMD EPYC, ``bench/bench_tracking.py``). The inlier test
  still counts all the voxels, so the verdict rests on as many points. Whether a map's scans may be
  thinned is the map's: on the town's validation drives it cost 3 mm of median error and no
  verdict, but on KITTI's HDL-64E training scans it widened the tracking covariance (median 95 %
  semi-major 0.29 -> 0.36 m), so ``build_map --calibrate`` tries both on the map's own scans and
  stores its choice (:func:`tracking_points_of`);
* **inlier ratio**: the share of the fine-stage scan points within ``inlier_distance`` (1 m) of a
  map point (the map's own points, not the target's) after registration. Right poses score near 1,
  wrong ones far lower. Exact and cheap: a point in a cell of side ``inlier_distance / sqrt(3)``
  that holds a map point is within the distance of it (a bitmap of the occupied cells, built on a
  thread after the start-up, says so); only the others ask a KdTree of the map's points (pykdtree,
  on the map's own float32 array: 23 MiB for the shipped map's 2.0 M points, where scipy's cKDTree
  held 124 MiB with the float64 copy it needs, and its queries are no slower).

Poses are ``T_map_sensor`` (4 x 4). All iteration counts are fixed, so a result does not depend on
the host's speed. The start-up builds on ``build_threads`` (default: every CPU this process may
use); the structures do not depend on it (the nearest neighbours are exact). Thread-safe: the map
structures are read-only after construction, and every call takes its own ``threads``.

Threads: on one (the default), a scan's preparation and registration are the same bit for bit from
run to run. On more, small_gicp's voxel grid returns its voxels in a varying order and its
registration sums the threads' shares in the order they finish, so where it stops moves by
rounding: about a millimetre for one registration, and a track carries it (over the sample bag: 2 mm
p95, 1.5 cm at most, the same verdicts). Two threads pay when scans come back to back (bag_to_poses
on a 1,638-scan drive: 68.5 -> 57.0 s); at 20 Hz on two cores they gain nothing measurable (the idle
thread's wake-ups cost what it saves: bench/map_process.md).
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from bevdiffloc_core.mapping.pointmap import MapError, PointMap

__all__ = ["MapMatcher", "MatcherConfig", "Scan", "Registration", "OccupiedCells", "TARGET_SCALE",
           "TRACKING_POINTS", "tracking_points_of"]

#: a map above ``MatcherConfig.target_points`` registers to its points averaged into voxels this many
#: times its own
TARGET_SCALE = 2
#: scan voxels a tracking step registers on a map without calibration, and what a calibration tries
#: against every voxel (``MatcherConfig.track_points`` -1: the map's choice)
TRACKING_POINTS = 1500
#: :class:`OccupiedCells` holds a map's occupancy as bits when they take at most this many bytes, or no
#: more than the occupied cells' sorted keys would
BITMAP_BYTES = 64 << 20


@dataclass(frozen=True)
class MatcherConfig:
    """Registration settings (metres, iterations, points); see the module docstring. ``target_points``
    0 registers to the map's own points whatever their number; ``track_points`` 0 tracks on every fine
    voxel, -1 takes the map's choice (:func:`tracking_points_of`)."""

    target_points: int = 600_000
    coarse_source: float = 1.2
    coarse_distance: float = 4.0
    coarse_iterations: int = 15
    fine_voxel: float = 1.0
    fine_source: float = 0.8
    fine_distance: float = 1.0
    fine_iterations: int = 10
    inlier_distance: float = 1.0
    neighbours: int = 10
    max_range: float = 100.0
    coarse_points: int = 2500
    fine_points: int = 4000
    track_points: int = -1


def tracking_points_of(point_map: PointMap) -> int:
    """The scan voxels a tracking step registers against ``point_map`` when the parameters leave it to
    the map: its calibration's choice (``build_map --calibrate`` measures both on its training scans),
    0 (every voxel) for a map calibrated before the choice existed, :data:`TRACKING_POINTS` for a map
    without calibration (chosen on the simulated town's validation drives)."""
    cal = point_map.info.get("calibration") if point_map.info else None
    if not cal:
        return TRACKING_POINTS
    return max(0, int(cal.get("tracking_points", 0)))


class Scan:
    """A scan prepared once for any number of registrations (:meth:`MapMatcher.prepare`). Every cloud is
    built on first use, so a step pays only for what it registers with:

    * ``track``: the tracking step's cloud, the scan at the fine voxel (one-thread voxel grid), thinned
      evenly to at most ``track_points`` points with their covariances; ``track_points_all``: its
      voxels before the thinning (n, 3) float64, sensor frame, which the tracking step's inlier test
      counts;
    * ``fine``: the global step's fine cloud, with covariances; ``fine_points``: its points, which its
      inlier test and the hypotheses' ranking count;
    * ``coarse``: the global step's coarse cloud (a tracking step never needs it or ``fine``).
    """

    def __init__(self, make_fine, make_coarse=None, make_track=None) -> None:
        self._make = {"fine": make_fine, "coarse": make_coarse, "track": make_track}
        self._built: dict = {}
        self._lock = threading.Lock()  # a model check may ask on its own thread

    def _get(self, what: str):
        built = self._built.get(what)
        if built is None:
            with self._lock:
                if what not in self._built:
                    self._built[what] = self._make[what]()
                built = self._built[what]
        return built

    @property
    def fine(self):
        return self._get("fine")[0]

    @property
    def fine_points(self) -> np.ndarray:
        return self._get("fine")[1]

    @property
    def coarse(self):
        return self._get("coarse") if self._make["coarse"] is not None else None

    @property
    def track(self):
        return self._get("track")[0] if self._make["track"] is not None else self.fine

    @property
    def track_points_all(self) -> np.ndarray:
        return self._get("track")[1] if self._make["track"] is not None else self.fine_points

    @property
    def track_scale(self) -> float:
        """Voxels of the tracking cloud before its thinning per point kept (>= 1)."""
        if self._make["track"] is None:
            return 1.0
        return len(self.track_points_all) / max(1, self.track.size())


@dataclass
class Registration:
    """One registration's outcome: ``T`` (4 x 4) the refined ``T_map_sensor``, ``inlier_ratio`` in
    [0, 1], ``hessian`` (6 x 6, small_gicp's order rx ry rz tx ty tz, in the sensor frame),
    ``iterations`` of both stages, ``seconds``."""

    T: np.ndarray
    inlier_ratio: float
    hessian: np.ndarray
    iterations: int
    seconds: float


class OccupiedCells:
    """The cells of side ``cell`` (metres, a grid anchored at the origin) that hold at least one of
    ``points`` (N, 3): one bit a cell of the points' bounding box, or a sorted array of the occupied
    cells' keys (``bitmap`` None: the bits where they take at most :data:`BITMAP_BYTES` or no more
    than the keys, so a sparse map of a large box keeps the keys). :meth:`contains` says of
    each query point whether its cell holds one, so whether a point lies within ``cell * sqrt(3)`` of
    one is settled without a search for most points of a registered scan. The shipped map: 21.4 M
    cells, a 2.6 MiB bitmap (its 896 k sorted keys: 6.8 MiB), and a scan's 2,600 points answered in
    0.35-0.42 ms against 0.71-0.81 ms by binary search (AMD EPYC), the same answers."""

    def __init__(self, points: np.ndarray, cell: float, bitmap: bool | None = None) -> None:
        if not (math.isfinite(cell) and cell > 0) or len(points) == 0:
            raise MapError(f"occupied cells need points and a cell > 0 (got {len(points)} points, "
                           f"cell {cell})")
        self.cell = float(cell)
        idx = np.floor(np.asarray(points, np.float64) / self.cell).astype(np.int64)
        self.lo = idx.min(0)
        self.dims = idx.max(0) - self.lo + 1
        if float(np.prod(self.dims.astype(np.float64))) >= 2.0 ** 62:
            raise MapError(f"map spans {self.dims.tolist()} cells of {self.cell:.3f} m: too large to index; "
                           "split it into tiles")
        keys = np.sort(self._key(idx - self.lo))  # np.unique takes 25x as long on 2 M keys (numpy 2.4)
        keys = keys[np.concatenate(([True], keys[1:] != keys[:-1]))]
        self._count = len(keys)
        cells = int(np.prod(self.dims))
        self.bits: np.ndarray | None = None
        self.keys: np.ndarray | None = keys
        if bitmap is None:
            bitmap = cells // 8 <= max(BITMAP_BYTES, keys.nbytes)
        if bitmap:
            self.bits = np.zeros(cells // 8 + 1, np.uint8)
            np.bitwise_or.at(self.bits, keys >> 3, (1 << (keys & 7)).astype(np.uint8))
            self.keys = None

    def _key(self, rel: np.ndarray) -> np.ndarray:
        return (rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2]

    def __len__(self) -> int:
        return self._count

    def contains(self, q: np.ndarray) -> np.ndarray:
        """(M,) bool: whether each point of ``q`` (M, 3) falls in an occupied cell."""
        rel = np.floor(np.asarray(q, np.float64) / self.cell).astype(np.int64) - self.lo
        inside = np.all((rel >= 0) & (rel < self.dims), axis=1)
        out = np.zeros(len(rel), bool)
        k = self._key(rel[inside])
        if self.bits is not None:
            out[inside] = (self.bits[k >> 3] >> (k & 7).astype(np.uint8)) & 1
            return out
        i = np.searchsorted(self.keys, k)
        i[i == len(self.keys)] = 0
        out[inside] = self.keys[i] == k
        return out


class MapMatcher:
    """Registration of scans against one :class:`PointMap` (see the module docstring)."""

    def __init__(self, point_map: PointMap, config: MatcherConfig | None = None, threads: int = 1,
                 build_threads: int = 0) -> None:
        try:
            import small_gicp
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise MapError("the map needs the small_gicp package: pip install -r requirements.txt") from exc
        if len(point_map) < 10:
            raise MapError(f"map {point_map.path or '(in memory)'} has {len(point_map)} points; too few to "
                           "register against")
        self._sg = small_gicp
        self.map = point_map
        self.config = config or MatcherConfig()
        if self.config.track_points < 0:  # the map's choice
            self.config = replace(self.config, track_points=tracking_points_of(point_map))
        self.threads = max(1, int(threads))
        t0 = time.perf_counter()
        pts = point_map.points.astype(np.float64)
        # the inlier test's nearest neighbours: pykdtree releases the GIL while it searches, so the
        # other pipeline thread (the model) runs meanwhile; small_gicp's search holds it (measured). It
        # indexes the map's float32 points in place (no copy), and its build runs beside small_gicp's.
        # The occupied cells only save searches (every answer is the same without them): they are
        # sorted on a thread of their own after the start-up, and the inlier test uses them once they
        # are there (the shipped map: 0.3 s of the start-up saved)
        map_points = np.ascontiguousarray(point_map.points, dtype=np.float32)
        trees: list = []

        def build_inlier_tree() -> None:
            try:
                try:  # here: a process without a map never loads pykdtree's OpenMP
                    from pykdtree.kdtree import KDTree
                except ImportError as exc:  # pragma: no cover - a dependency of the package
                    raise MapError("the map's inlier test needs the pykdtree package: pip install -r "
                                   "requirements.txt (make setup does)") from exc
                trees.append(KDTree(map_points, leafsize=16))
            except BaseException as exc:  # re-raised in the caller's thread below
                trees.append(exc)

        inlier = threading.Thread(target=build_inlier_tree, name="map-inlier-tree")
        inlier.start()
        try:
            bt = build_threads if build_threads > 0 else _cpus()
            c = self.config
            self.target_voxel = point_map.voxel
            if 0 < c.target_points < len(pts):  # one thread: the target's order does not depend on the host
                self.target_voxel = TARGET_SCALE * point_map.voxel
                self.cloud = small_gicp.voxelgrid_sampling(pts, self.target_voxel, num_threads=1)
            else:
                self.cloud = small_gicp.PointCloud(pts)
            self.tree = small_gicp.KdTree(self.cloud, num_threads=bt)
            small_gicp.estimate_covariances(self.cloud, self.tree, num_neighbors=c.neighbours, num_threads=bt)
            self.voxels = small_gicp.GaussianVoxelMap(c.fine_voxel)
            self.voxels.insert(self.cloud)
        finally:
            inlier.join()
        if isinstance(trees[0], BaseException):
            raise trees[0]
        self._inlier_tree = trees[0]
        self.build_seconds = time.perf_counter() - t0
        self._inlier_cells: OccupiedCells | None = None
        self._cells_thread = threading.Thread(target=self._build_cells, args=(pts,), name="map-inlier-cells",
                                              daemon=True)
        self._cells_thread.start()

    def _build_cells(self, pts: np.ndarray) -> None:
        try:
            self._inlier_cells = OccupiedCells(pts, self.config.inlier_distance / math.sqrt(3.0) * (1 - 1e-9))
        except (MapError, MemoryError):  # a map too large to index: the KdTree answers every point
            pass

    def wait_cells(self, timeout: float | None = None) -> bool:
        """Wait until the occupied cells are built (the inlier test's answers do not depend on them);
        True when they are in use."""
        self._cells_thread.join(timeout)
        return self._inlier_cells is not None

    @property
    def target_points(self) -> int:
        """Points of the registration target (the map's points averaged into ``target_voxel``, which is
        the map's own voxel when they are its points)."""
        return int(self.cloud.size())

    def prepare(self, points: np.ndarray, threads: int = 1, tracking: bool = False,
                track_points: int | None = None) -> Scan:
        """Scan points (N, 3) in the sensor frame -> a :class:`Scan` for :meth:`register`: points beyond
        ``max_range`` dropped, each stage's voxel cloud with covariances, thinned evenly to at most
        ``coarse_points`` / ``fine_points`` / ``track_points`` points (a 32-beam scan has about
        1,600 / 2,600 / 1,500; a denser or noisier cloud is thinned, so its registration costs no more
        than a bounded one). Each cloud is built when a step first needs it (``tracking``: the tracking
        cloud at once, for a scan that a tracking step registers first; ``track_points``: instead of
        the config's, for a calibration that compares them). ``threads`` > 1:
        small_gicp's threaded voxel grid, whose voxels come in an order that changes from run to run
        (the same voxels)."""
        c = self.config
        pts = np.asarray(points)[:, :3]
        r2 = np.einsum("ij,ij->i", pts, pts)  # in the cloud's own precision, before the copy
        pts = np.asarray(pts[r2 <= c.max_range ** 2], dtype=np.float64)  # 120 k points: 6.6 -> 1.5 ms

        def fine():
            cloud = self._voxel_cloud(pts, c.fine_source, c.fine_points, threads)
            return cloud, np.asarray(cloud.points())[:, :3].copy()

        keep = c.track_points if track_points is None else int(track_points)
        scan = Scan(make_fine=fine,
                    make_coarse=lambda: self._voxel_cloud(pts, c.coarse_source, c.coarse_points, threads),
                    make_track=(lambda: self._track_cloud(pts, keep, threads)) if keep > 0 else None)
        if tracking:
            scan.track  # noqa: B018 - built now
        return scan

    def _voxel_cloud(self, pts: np.ndarray, voxel: float, cap: int, threads: int = 1):
        """small_gicp cloud of ``pts`` at ``voxel`` with covariances, at most ``cap`` points."""
        sg, n = self._sg, self.config.neighbours
        cloud = sg.preprocess_points(pts, voxel, num_neighbors=n, num_threads=threads)[0]
        if cloud.size() <= cap:  # the usual case: one voxelisation (a 120 k-point sweep: 15 ms)
            return cloud
        cloud = sg.voxelgrid_sampling(pts, voxel, num_threads=1)
        kept = np.asarray(cloud.points())[:: -(-cloud.size() // cap), :3]
        cloud = sg.PointCloud(np.ascontiguousarray(kept))
        sg.estimate_covariances(cloud, num_neighbors=n, num_threads=threads)
        return cloud

    def _track_cloud(self, pts: np.ndarray, keep: int, threads: int = 1):
        """The tracking step's cloud and the voxels it was thinned from (:class:`Scan`): one voxel grid
        at ``fine_source`` (on one thread whatever ``threads``: the kept voxels do not depend on them),
        at most ``fine_points`` voxels kept for the inlier test, of them at most ``keep`` evenly
        (every n/keep-th), whose covariances alone are estimated. A 32-beam scan: 1,500 of its 2,700
        voxels registered, half the nearest-neighbour searches and half of each iteration, with the
        inlier test on all 2,700."""
        sg, c = self._sg, self.config  # one thread: its voxels' order, so the thinning, is fixed
        vox = sg.voxelgrid_sampling(pts, c.fine_source, num_threads=1)
        every = np.asarray(vox.points())[:, :3]
        if len(every) > c.fine_points:
            every = every[:: -(-len(every) // c.fine_points)]
        n = len(every)  # evenly: keep of them, whatever their number
        kept = every[np.arange(keep) * n // keep] if n > keep else every
        cloud = sg.PointCloud(np.ascontiguousarray(kept))
        sg.estimate_covariances(cloud, num_neighbors=c.neighbours, num_threads=threads)
        return cloud, np.ascontiguousarray(every)

    def inlier_ratio(self, scan: Scan, T: np.ndarray, max_points: int = 0, tracking: bool = False) -> float:
        """Share of the scan's fine points (``tracking``: the tracking cloud's voxels before their
        thinning, :class:`Scan`) within ``inlier_distance`` of a map point at pose ``T``
        (``max_points`` > 0: of an evenly spaced subset of about that many points, a cheap score).
        The few points the occupied cells leave are searched on pykdtree's OpenMP threads
        (``OMP_NUM_THREADS``; one in the map's process); the answer does not depend on their number."""
        pts = scan.track_points_all if tracking else scan.fine_points
        if len(pts) == 0:
            return 0.0
        if max_points and len(pts) > max_points:
            pts = pts[:: -(-len(pts) // max_points)]
        p = pts @ T[:3, :3].T + T[:3, 3]
        cells = self._inlier_cells
        # points certainly within the distance: no search
        near = cells.contains(p) if cells is not None else np.zeros(len(p), bool)
        n = int(np.count_nonzero(near))
        if n < len(p):  # pykdtree: float32, as the map's points are; a miss has an infinite distance
            d, _ = self._inlier_tree.query(p[~near].astype(np.float32), k=1,
                                           distance_upper_bound=self.config.inlier_distance * (1 + 1e-6))
            n += int(np.count_nonzero(np.isfinite(d)))
        return n / len(p)

    def register(self, scan: Scan, T_init: np.ndarray, coarse: bool = True, threads: int = 1) -> Registration:
        """Refine ``T_init`` (T_map_sensor). ``coarse``: the global step's registration, the coarse stage
        then the fine stage on the scan's fine cloud; else the tracking step's, the fine stage alone on
        its tracking cloud, whose Hessian is scaled to the voxels it was thinned from (a subset's
        information is about that share of the whole's), so that both steps' covariances hold the
        same scales. The inlier ratio is of the points each step's cloud came from."""
        c = self.config
        t0 = time.perf_counter()
        T = np.asarray(T_init, dtype=np.float64)
        iterations = 0
        if coarse:
            r = self._sg.align(self.cloud, scan.coarse, self.tree, init_T_target_source=T,
                               registration_type="GICP", max_correspondence_distance=c.coarse_distance,
                               num_threads=threads, max_iterations=c.coarse_iterations)
            T, iterations = np.asarray(r.T_target_source), iterations + int(r.iterations)
        r = self._sg.align(self.voxels, scan.fine if coarse else scan.track, init_T_target_source=T,
                           max_correspondence_distance=c.fine_distance, num_threads=threads,
                           max_iterations=c.fine_iterations)
        T = np.asarray(r.T_target_source)
        ratio = self.inlier_ratio(scan, T, tracking=not coarse)
        H = np.asarray(r.H) if coarse else np.asarray(r.H) * scan.track_scale
        return Registration(T=T, inlier_ratio=ratio, hessian=H,
                            iterations=iterations + int(r.iterations), seconds=time.perf_counter() - t0)


def _cpus() -> int:
    """CPUs this process may use (its affinity), at most 8."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n))
