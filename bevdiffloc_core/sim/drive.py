"""Drives along the town's streets: routes on the street graph, smooth paths, speed profiles, 10 Hz poses.

A route is a walk on the street graph (no U-turns, no turns sharper than ``max_turn_deg``).
Its centre line is resampled every 0.2 m, corners are rounded by smoothing, and the vehicle keeps
a lateral lane offset to the right of the direction of travel (right-hand traffic), changing
lanes smoothly between streets. Speed follows a per-street target, limited by lateral
acceleration in curves and by acceleration/braking limits, with occasional stops at junctions.
The sensor pose (T_map_sensor, ENU, z up) adds the mounting height and a small roll/pitch jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import euler_to_matrix, se3
from .streets import StreetGraph

__all__ = ["Route", "Drive", "DriveConfig", "random_route", "drive_route", "vehicle_tracks"]

_DS = 0.2  # path resampling step, metres


@dataclass
class Route:
    """A walk on the street graph: nodes (n+1,) and edges (n,) with direction +1 when the edge is
    traversed from ``graph.edges[e, 0]`` to ``graph.edges[e, 1]``, else -1; offsets (n,) lateral
    lane offset (m, right of travel) on each edge."""

    nodes: list
    edges: list
    directions: list
    offsets: list

    def length(self, graph: StreetGraph) -> float:
        return float(sum(graph.length(e) for e in self.edges))


@dataclass(frozen=True)
class DriveConfig:
    """Drive dynamics. Speeds m/s, accelerations m/s², heights metres, angles degrees."""

    hz: float = 10.0
    speed_range: tuple = (6.0, 12.0)
    lateral_acc: float = 2.0
    accel: float = 1.5
    decel: float = 2.5
    stop_prob: float = 0.2
    stop_s: tuple = (1.0, 4.0)
    sensor_height: float = 1.8
    tilt_deg: float = 0.3  # roll/pitch jitter amplitude (slow) of the mounted sensor
    corner_window: float = 22.0  # metres, corner rounding (two box filters)
    lane_change_window: float = 25.0


@dataclass
class Drive:
    """A sampled drive: stamps_ns (N,) int64; poses (N, 4, 4) T_map_sensor; edge (N,) street edge
    id; direction (N,) ±1 along the edge; offset (N,) lane offset (m); speed (N,) m/s; s (N,) arc
    length (m) of the travelled path."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    edge: np.ndarray
    direction: np.ndarray
    offset: np.ndarray
    speed: np.ndarray
    s: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps_ns)


def random_route(
    graph: StreetGraph,
    rng: np.random.Generator,
    length_m: float,
    *,
    start_node: int | None = None,
    allowed=None,
    weight=None,
    offsets=(1.8,),
    offset_jitter: float = 0.0,
    max_turn_deg: float = 115.0,
) -> Route:
    """Random walk of at least ``length_m`` metres (fewer if it reaches a dead end).

    allowed: set of undirected edge ids the walk may use (None = all). weight(edge, direction,
    route) -> float multiplies each candidate's probability (straight on counts double). Lane
    offsets per edge are drawn from ``offsets`` plus uniform jitter ±offset_jitter."""
    cand_nodes = list(range(len(graph.nodes)))
    if allowed is not None:
        cand_nodes = sorted({int(n) for e in allowed for n in graph.edges[e]})
    node = int(rng.choice(cand_nodes)) if start_node is None else int(start_node)
    route = Route([node], [], [], [])
    total = 0.0
    heading = None
    cos_max = np.cos(np.deg2rad(max_turn_deg))
    while total < length_m:
        cands, w = [], []
        for e, other in graph.adjacency[node]:
            if allowed is not None and e not in allowed:
                continue
            if route.edges and e == route.edges[-1]:
                continue
            d = graph.direction(e, node)
            if heading is not None and float(d @ heading) < cos_max:
                continue
            direction = 1 if graph.edges[e, 0] == node else -1
            straight = heading is not None and float(d @ heading) > 0.9
            wt = 2.0 if straight else 1.0
            if weight is not None:
                wt *= weight(e, direction, route)
            cands.append((e, other, direction, d))
            w.append(wt)
        if not cands:
            break
        w = np.asarray(w, dtype=np.float64)
        k = int(rng.choice(len(cands), p=w / w.sum()))
        e, other, direction, d = cands[k]
        route.nodes.append(int(other))
        route.edges.append(int(e))
        route.directions.append(int(direction))
        off = float(offsets[int(rng.integers(len(offsets)))])
        off += float(rng.uniform(-offset_jitter, offset_jitter))
        route.offsets.append(off)
        total += graph.length(e)
        heading = d
        node = int(other)
    return route


def _box(x: np.ndarray, n: int) -> np.ndarray:
    """Moving average with window n (odd), edges padded by linear extrapolation."""
    if n < 3:
        return x
    h = n // 2
    head = x[0] - (x[1:h + 1] - x[0])[::-1]
    tail = x[-1] + (x[-1] - x[-h - 1:-1])[::-1]
    xp = np.concatenate([head, x, tail])
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), xp]), axis=0)
    return (c[n:] - c[:-n]) / n


def _centre_line(graph: StreetGraph, route: Route):
    pts, edge, direc, off = [], [], [], []
    for i, e in enumerate(route.edges):
        a, b = graph.nodes[route.nodes[i]], graph.nodes[route.nodes[i + 1]]
        L = float(np.hypot(*(b - a)))
        n = max(int(np.ceil(L / _DS)), 1)
        f = np.arange(n) / n
        pts.append(a[None] + f[:, None] * (b - a)[None])
        edge.append(np.full(n, e))
        direc.append(np.full(n, route.directions[i]))
        off.append(np.full(n, route.offsets[i]))
    pts.append(graph.nodes[route.nodes[-1]][None])
    edge.append(edge[-1][-1:])
    direc.append(direc[-1][-1:])
    off.append(off[-1][-1:])
    return np.concatenate(pts), np.concatenate(edge), np.concatenate(direc), np.concatenate(off)


def drive_route(
    graph: StreetGraph,
    route: Route,
    rng: np.random.Generator,
    config: DriveConfig | None = None,
    *,
    max_length: float | None = None,
    start_ns: int = 0,
    n_frames: int | None = None,
    stops: bool = True,
) -> Drive:
    """Sample the drive along ``route`` at ``config.hz``.

    The path is cut at ``max_length`` metres; ``n_frames`` fixes the number of frames instead
    (the vehicle stays at the end of its path if that comes first)."""
    cfg = config or DriveConfig()
    if len(route.edges) == 0:
        raise ValueError("drive_route: the route has no edges")
    centre, edge, direc, off = _centre_line(graph, route)
    n_corner = int(cfg.corner_window / _DS) | 1
    centre = _box(_box(centre, n_corner), n_corner)
    off = _box(_box(off, int(cfg.lane_change_window / _DS) | 1), n_corner)
    tang = np.gradient(centre, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    path = centre + off[:, None] * right
    seg = np.hypot(*np.diff(path, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if max_length is not None and s[-1] > max_length:
        k = int(np.searchsorted(s, max_length)) + 1
        path, edge, direc, off, s = path[:k], edge[:k], direc[:k], off[:k], s[:k]
    d = np.gradient(path, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ds = np.maximum(np.gradient(s), 1e-6)
    kappa = np.abs(_box(np.gradient(yaw) / ds, 5))
    # speed limit per street edge, curvature limit, stops at some junctions
    edges_u = np.unique(edge)
    v_edge = dict(zip(edges_u.tolist(), rng.uniform(*cfg.speed_range, len(edges_u)), strict=True))
    vlim = np.array([v_edge[int(e)] for e in edge])
    vlim = np.minimum(vlim, np.sqrt(cfg.lateral_acc / np.maximum(kappa, 1e-6)))
    dwell = np.zeros(len(s))
    if stops:
        change = np.flatnonzero(edge[1:] != edge[:-1]) + 1
        for c in change:
            if rng.random() < cfg.stop_prob:
                k = int(np.searchsorted(s, s[c] - 12.0))
                if 50.0 < s[k] < s[-1] - 50.0:
                    vlim[k] = 0.0
                    dwell[k] = rng.uniform(*cfg.stop_s)
    v = vlim.copy()
    v[0] = min(v[0], 5.0)
    step = np.diff(s)
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * cfg.accel * step[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * cfg.decel * step[i]))
    vm = np.maximum(0.5 * (v[1:] + v[:-1]), 0.3)
    t = np.concatenate([[0.0], np.cumsum(step / vm)]) + np.concatenate([[0.0], np.cumsum(dwell[:-1])])
    # time stamps: the dwell at sample k makes t jump, so the vehicle waits at s[k]
    t_end = t[-1]
    if n_frames is None:
        n_frames = int(np.floor(t_end * cfg.hz)) + 1
    tk = np.arange(n_frames) / cfg.hz
    # per sample: arrival t[i] and departure t[i] + dwell[i]
    arr_t = t
    dep_t = t + dwell
    tt = np.stack([arr_t, dep_t], axis=1).reshape(-1)
    ss = np.repeat(s, 2)
    sk = np.interp(tk, tt, ss)
    idx = np.clip(np.searchsorted(s, sk), 0, len(s) - 1)
    x = np.interp(sk, s, path[:, 0])
    y = np.interp(sk, s, path[:, 1])
    yk = np.interp(sk, s, yaw)
    speed = np.interp(sk, s, v)
    speed = np.where(np.diff(np.concatenate([[sk[0]], sk])) == 0, 0.0, speed) if n_frames > 1 else speed
    # mounted-sensor jitter: slow roll/pitch oscillation + vibration
    tsec = tk
    amp = np.deg2rad(cfg.tilt_deg)
    roll = np.zeros(n_frames)
    pitch = np.zeros(n_frames)
    for _ in range(3):
        f, ph = rng.uniform(0.1, 1.5, 2), rng.uniform(0, 2 * np.pi, 2)
        roll += amp / 3 * np.sin(2 * np.pi * f[0] * tsec + ph[0])
        pitch += amp / 3 * np.sin(2 * np.pi * f[1] * tsec + ph[1])
    roll += rng.normal(0, amp / 10, n_frames)
    pitch += rng.normal(0, amp / 10, n_frames)
    z = cfg.sensor_height + rng.normal(0, 0.01, n_frames)
    R = np.stack([euler_to_matrix(r, p, w) for r, p, w in zip(roll, pitch, yk, strict=True)])
    poses = se3(R, np.stack([x, y, z], axis=1))
    return Drive(
        stamps_ns=start_ns + np.round(tk * 1e9).astype(np.int64),
        poses=poses,
        edge=edge[idx].astype(np.int64),
        direction=direc[idx].astype(np.int8),
        offset=np.interp(sk, s, off),
        speed=speed,
        s=sk,
    )


def vehicle_tracks(graph: StreetGraph, rng: np.random.Generator, n: int, n_frames: int, hz: float = 10.0):
    """Moving vehicles for one day: tracks (n, n_frames, 3) (x, y, yaw) and dims (n, 4) hx, hy, z0, z1."""
    tracks = np.zeros((n, n_frames, 3))
    dims = np.zeros((n, 4))
    cfg = DriveConfig(hz=hz, speed_range=(4.0, 11.0), tilt_deg=0.0)
    for i in range(n):
        length = 12.0 * n_frames / hz + 50.0
        route = random_route(graph, rng, length, offsets=(1.7, 2.0))
        dr = drive_route(graph, route, rng, cfg, n_frames=n_frames, stops=True)
        tracks[i, :, 0] = dr.poses[:, 0, 3]
        tracks[i, :, 1] = dr.poses[:, 1, 3]
        tracks[i, :, 2] = np.arctan2(dr.poses[:, 1, 0], dr.poses[:, 0, 0])
        big = rng.random() < 0.15
        dims[i] = (rng.uniform(4.5, 6.0), 1.25, 0.3, rng.uniform(2.8, 3.4)) if big else (
            rng.uniform(2.1, 2.4), rng.uniform(0.85, 0.95), 0.25, rng.uniform(1.4, 1.7))
    return tracks, dims
