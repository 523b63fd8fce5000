"""The synthetic benchmark: a town, a protocol of training and test drives, bags of simulated scans.

Protocol (mirrors the paper's: several training and test sequences of about 1 km in one map):

- training drives are coverage-seeking random walks (streets driven less often are preferred),
  lane offsets ``train_offsets`` (± ``offset_jitter``), right-hand traffic;
- test drives use only streets that training drove (so every test frame has training frames
  nearby), prefer stretches that training drove only in the other direction — at least
  ``min_opposite`` of the test frames are on such stretches, the large view-angle change of the
  paper's NCLT — and keep one lane offset from ``test_offsets`` (test j uses
  ``test_offsets[j % len]``) so they never pass through the training offsets;
- every sequence is a different "day": parked cars drawn anew, vegetation varied, its own moving
  vehicles, stamps on its own date.

Everything is deterministic by ``BenchmarkConfig.seed``; the scan of frame k of a sequence depends
only on (seed, sequence, k), so any stretch of a sequence can be regenerated on its own (the
committed sample bag is such a stretch).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path

import numpy as np

from .drive import Drive, DriveConfig, drive_route, random_route
from .lidar import LidarConfig, LidarSimulator, Obstacles, Scan
from .town import Day, Town, TownConfig, build_town

__all__ = [
    "BenchmarkConfig",
    "Sequence",
    "make_protocol",
    "opposite_mask",
    "SequenceSimulator",
    "write_sequence",
    "write_manifest",
    "read_manifest",
    "bev_occupancy",
    "DATASET_NAME",
]

DATASET_NAME = "bevdiffloc-synth"
_DAY_S = 86_400
_BASE_STAMP_S = 1_700_000_000 + 9 * 3600  # a morning in November 2023 (UTC)


@dataclass(frozen=True)
class BenchmarkConfig:
    """Benchmark protocol. Lengths in metres, offsets in metres right of the direction of travel."""

    seed: int = 0
    town: TownConfig = field(default_factory=TownConfig)
    n_train: int = 4
    n_test: int = 3
    length_m: float = 1000.0
    train_offsets: tuple = (1.5, 2.1)
    test_offsets: tuple = (0.6, 2.9)
    offset_jitter: float = 0.1
    min_opposite: float = 0.25
    n_vehicles: int = 16
    max_frames: int | None = None  # cut every sequence to this many frames (small test configs)
    drive: DriveConfig = field(default_factory=DriveConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def __post_init__(self):
        if self.n_train < 1 or self.n_test < 0 or self.length_m <= 0:
            raise ValueError("BenchmarkConfig: need n_train >= 1, n_test >= 0 and length_m > 0")
        lo = min(abs(a - b) for a in self.train_offsets for b in self.test_offsets)
        if lo <= 2 * self.offset_jitter:
            raise ValueError("BenchmarkConfig: test_offsets must differ from train_offsets by more than "
                             "2 * offset_jitter so that test lanes are unseen in training")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BenchmarkConfig:
        """Inverse of :meth:`to_dict` (e.g. the ``config`` of a ``benchmark.json``): nested configs
        rebuilt, lists back to tuples. Unknown keys raise ValueError naming them."""
        return _dataclass_from_dict(cls, d)


def _dataclass_from_dict(cls, d: dict):
    """cls(**d) with nested config dataclasses (fields with a dataclass default_factory) rebuilt
    from their dicts and lists turned back into tuples (JSON has no tuples)."""
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {unknown}; known: {sorted(known)}")
    kwargs = {}
    for name, value in d.items():
        factory = known[name].default_factory
        if isinstance(value, dict) and factory is not MISSING and is_dataclass(factory):
            value = _dataclass_from_dict(factory, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


@dataclass
class Sequence:
    """One drive of the protocol: name (``train_00`` …), split ("train"/"test"), day index,
    the sampled drive, and per-frame ``opposite`` flags (test frames on stretches that training
    drove only the other way; all False for training)."""

    name: str
    split: str
    day: int
    drive: Drive
    opposite: np.ndarray

    @property
    def opposite_fraction(self) -> float:
        return float(self.opposite.mean()) if len(self.opposite) else 0.0


def opposite_mask(drive: Drive, train_dirs: set) -> np.ndarray:
    """Frames whose (edge, direction) training never drove while it drove (edge, −direction)."""
    return np.array(
        [(int(e), int(-d)) in train_dirs and (int(e), int(d)) not in train_dirs
         for e, d in zip(drive.edge, drive.direction, strict=True)],
        dtype=bool,
    )


def _cut(drive: Drive, n: int | None) -> Drive:
    if n is None or len(drive) <= n:
        return drive
    return Drive(*(getattr(drive, f)[:n] for f in
                   ("stamps_ns", "poses", "edge", "direction", "offset", "speed", "s")))


def make_protocol(config: BenchmarkConfig | None = None) -> tuple[Town, list[Sequence]]:
    """Build the town and every sequence's drive (cheap: no ray casting)."""
    cfg = config or BenchmarkConfig()
    town = build_town(replace(cfg.town, seed=cfg.seed))
    g = town.graph
    visits = np.zeros(len(g.edges))
    train_dirs: set = set()
    seqs: list[Sequence] = []
    covered: set = set()
    for i in range(cfg.n_train):
        rng = np.random.default_rng([cfg.seed, 100, i])

        def coverage(e, d, route):
            return 1.0 / (1.0 + visits[e] + route.edges.count(e)) ** 2

        route = random_route(g, rng, cfg.length_m + 150.0, weight=coverage, offsets=cfg.train_offsets,
                             offset_jitter=cfg.offset_jitter)
        dr = drive_route(g, route, rng, cfg.drive, max_length=cfg.length_m,
                         start_ns=(_BASE_STAMP_S + i * _DAY_S) * 1_000_000_000)
        dr = _cut(dr, cfg.max_frames)
        for e, d in set(zip(dr.edge.tolist(), dr.direction.tolist(), strict=True)):
            train_dirs.add((e, d))
            visits[e] += 1
        # streets driven over most of their length count as covered
        for e in np.unique(dr.edge):
            if np.ptp(dr.s[dr.edge == e]) > 0.6 * g.length(int(e)):
                covered.add(int(e))
        seqs.append(Sequence(f"train_{i:02d}", "train", i, dr, np.zeros(len(dr), dtype=bool)))
    if not covered:
        covered = {e for e, _ in train_dirs}
    test_visits = np.zeros(len(g.edges))
    for j in range(cfg.n_test):
        best = None
        for attempt in range(80):
            rng = np.random.default_rng([cfg.seed, 200, j, attempt])

            def prefer(e, d, route):
                w = 3.0 if ((e, -d) in train_dirs and (e, d) not in train_dirs) else 1.0
                return w / (1.0 + test_visits[e] + route.edges.count(e))

            route = random_route(g, rng, cfg.length_m + 150.0, allowed=covered, weight=prefer,
                                 offsets=(cfg.test_offsets[j % len(cfg.test_offsets)],),
                                 offset_jitter=cfg.offset_jitter)
            if not route.edges:
                continue
            day = cfg.n_train + j
            dr = drive_route(g, route, rng, cfg.drive, max_length=cfg.length_m,
                             start_ns=(_BASE_STAMP_S + day * _DAY_S) * 1_000_000_000)
            dr = _cut(dr, cfg.max_frames)
            opp = opposite_mask(dr, train_dirs)
            long_enough = dr.s[-1] >= 0.9 * cfg.length_m or cfg.max_frames is not None
            score = opp.mean() if long_enough else -1.0
            if best is None or score > best[0]:
                best = (score, Sequence(f"test_{j:02d}", "test", day, dr, opp))
            if long_enough and opp.mean() >= cfg.min_opposite:
                break
        if best is None or best[0] < cfg.min_opposite:
            got = "no route" if best is None else f"{max(best[0], 0.0):.2f}"
            raise ValueError(f"make_protocol: test sequence {j} reaches an opposite-direction share of {got} "
                             f"< min_opposite {cfg.min_opposite}; try another seed or a longer length_m")
        for e in np.unique(best[1].drive.edge):
            test_visits[e] += 1
        seqs.append(best[1])
    return town, seqs


class SequenceSimulator:
    """Scans of one sequence: ``scan(k)`` is frame k's sweep (deterministic by seed, day and k)."""

    def __init__(self, town: Town, seq: Sequence, config: BenchmarkConfig):
        self.seq = seq
        self.config = config
        n_full = len(seq.drive)
        self.day: Day = town.day(seq.day, n_frames=n_full, n_vehicles=config.n_vehicles, hz=config.drive.hz)
        self.lidar = LidarSimulator(config.lidar)

    def obstacles(self, k: int) -> Obstacles:
        d = self.day
        return Obstacles(np.concatenate([d.boxes, d.vehicles_at(k)]), d.cylinders, d.ellipsoids)

    def scan(self, k: int) -> Scan:
        rng = np.random.default_rng([self.config.seed, 300, self.seq.day, k])
        return self.lidar.scan(self.obstacles(k), self.seq.drive.poses[k], rng)


def bev_occupancy(points: np.ndarray, **bev_kwargs) -> int:
    """Occupied pixels of the BEV image (REFERENCE §1) of a cloud."""
    from bevdiffloc_core.bev import bev_image

    return int(np.count_nonzero(bev_image(points, **bev_kwargs)))


def write_sequence(
    town: Town,
    seq: Sequence,
    config: BenchmarkConfig,
    path: str | os.PathLike,
    *,
    storage: str = "voxel",
    leaf: float = 0.4,
    half_size: float = 50.0,
    frames: range | None = None,
    bag_storage: str = "mcap",
    extra_info: dict | None = None,
    stats_every: int = 25,
    progress: bool = True,
) -> dict:
    """Simulate ``frames`` of ``seq`` (all by default) and write them as one bag at ``path``.

    storage "voxel": clouds as voxel centres (``bev.voxel_centres``, lossless for the BEV),
    no intensity; "raw": every return with intensity. Returns statistics (frames, scans/s,
    points per scan, BEV occupancy of raw and stored clouds)."""
    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.bev import voxel_centres
    from bevdiffloc_core.progress import progress as progress_bar

    if storage not in ("voxel", "raw"):
        raise ValueError(f"write_sequence: storage {storage!r} for {str(path)!r} must be 'voxel' or 'raw'")
    frames = range(len(seq.drive)) if frames is None else frames
    sim = SequenceSimulator(town, seq, config)
    info = {
        "map_frame": "map",
        "map_origin": [0.0, 0.0, 0.0],
        "dataset": DATASET_NAME,
        "sequence": seq.name,
        "split": seq.split,
        "seed": config.seed,
        "cloud_storage": f"voxel_centres leaf={leaf} half_size={half_size}" if storage == "voxel" else "raw",
    }
    info.update(extra_info or {})
    raw_pts, stored_pts, occ_raw, occ_stored = [], [], [], []
    t_sim = 0.0
    t0 = time.perf_counter()
    with BagWriter(path, map_info=info, storage=bag_storage) as writer:
        for n, k in enumerate(progress_bar(frames, desc=seq.name, unit="scan", disable=not progress)):
            ts = time.perf_counter()
            sc = sim.scan(k)
            t_sim += time.perf_counter() - ts
            if storage == "voxel":
                pts, inten = voxel_centres(sc.points, leaf=leaf, half_size=half_size), None
            else:
                pts, inten = sc.points, sc.intensity
            raw_pts.append(len(sc.points))
            stored_pts.append(len(pts))
            if stats_every and n % stats_every == 0:
                occ_raw.append(bev_occupancy(sc.points, half_size=half_size, leaf=leaf))
                occ_stored.append(bev_occupancy(pts, half_size=half_size, leaf=leaf))
            writer.write(Frame(stamp_ns=int(seq.drive.stamps_ns[k]), points=pts, pose=seq.drive.poses[k],
                               frame_id="velodyne", intensity=inten, index=n))
    elapsed = time.perf_counter() - t0
    nfr = len(raw_pts)
    return {
        "name": seq.name,
        "split": seq.split,
        "frames": nfr,
        "first_frame": int(frames[0]) if nfr else 0,
        "length_m": float(seq.drive.s[frames[-1]] - seq.drive.s[frames[0]]) if nfr else 0.0,
        "duration_s": nfr / config.drive.hz,
        "opposite_fraction": float(seq.opposite[list(frames)].mean()) if nfr else 0.0,
        "lane_offsets_m": [float(seq.drive.offset[list(frames)].min()),
                           float(seq.drive.offset[list(frames)].max())] if nfr else [],
        "points_per_scan_raw": float(np.mean(raw_pts)) if nfr else 0.0,
        "points_per_scan_stored": float(np.mean(stored_pts)) if nfr else 0.0,
        "bev_occupied_px_raw": float(np.mean(occ_raw)) if occ_raw else 0.0,
        "bev_occupied_px_stored": float(np.mean(occ_stored)) if occ_stored else 0.0,
        "storage": storage,
        "sim_scans_per_s": nfr / t_sim if t_sim > 0 else 0.0,
        "total_scans_per_s": nfr / elapsed if elapsed > 0 else 0.0,
        "elapsed_s": elapsed,
        "bag": str(path),
        "bag_bytes": _dir_bytes(Path(path)),
    }


def _dir_bytes(p: Path) -> int:
    return int(sum(f.stat().st_size for f in p.rglob("*") if f.is_file())) if p.exists() else 0


def write_manifest(path: str | os.PathLike, config: BenchmarkConfig, sequences: list[dict]) -> None:
    """Write ``benchmark.json`` (protocol config + per-sequence statistics) atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"dataset": DATASET_NAME, "config": config.to_dict(), "sequences": sequences},
                              indent=1, default=float))
    os.replace(tmp, path)


def read_manifest(path: str | os.PathLike) -> tuple[BenchmarkConfig, list[dict]]:
    """(config, per-sequence statistics) of a ``benchmark.json`` written by :func:`write_manifest`.

    ValueError names the file and the fix when it is missing, not JSON, or not a manifest.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"benchmark manifest {path} not found; give the benchmark.json that "
                         f"make_benchmark wrote next to the bags")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"benchmark manifest {path} is not valid JSON ({exc}); "
                         f"rerun make_benchmark") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("config"), dict):
        raise ValueError(f"{path} is not a benchmark manifest (no 'config' mapping); rerun make_benchmark")
    return BenchmarkConfig.from_dict(manifest["config"]), list(manifest.get("sequences", []))
