"""The town's street network: a jittered grid closed by a ring road, diagonal avenues, a few links
removed (T-junctions). Metres, map frame (ENU, origin at the town centre).

:func:`build_street_graph` draws it from the town config and the town's generator; ``drive`` routes
vehicles and the sensor over it, ``town`` places the street furniture along it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["StreetGraph", "build_street_graph"]


@dataclass
class StreetGraph:
    """Undirected street graph: nodes (V, 2) metres, edges (E, 2) node ids, width (E,) metres,
    kind (E,) 0 grid, 1 ring, 2 diagonal."""

    nodes: np.ndarray
    edges: np.ndarray
    width: np.ndarray
    kind: np.ndarray
    adjacency: list = field(default_factory=list)

    def __post_init__(self):
        self.adjacency = [[] for _ in range(len(self.nodes))]
        for e, (a, b) in enumerate(self.edges):
            self.adjacency[a].append((e, b))
            self.adjacency[b].append((e, a))

    def length(self, e: int) -> float:
        a, b = self.edges[e]
        return float(np.hypot(*(self.nodes[b] - self.nodes[a])))

    def direction(self, e: int, from_node: int) -> np.ndarray:
        """Unit vector of edge e leaving from_node."""
        a, b = self.edges[e]
        other = b if from_node == a else a
        v = self.nodes[other] - self.nodes[from_node]
        return v / np.linalg.norm(v)


def _seg_intersect(p0, p1, q0, q1):
    """Parameters (s, u) in [0, 1] of the intersection of segments p and q, or None."""
    r = p1 - p0
    s = q1 - q0
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        return None
    d = q0 - p0
    a = (d[0] * s[1] - d[1] * s[0]) / den
    b = (d[0] * r[1] - d[1] * r[0]) / den
    eps = 1e-7
    if -eps <= a <= 1 + eps and -eps <= b <= 1 + eps:
        return float(np.clip(a, 0, 1)), float(np.clip(b, 0, 1))
    return None


def _street_lines(cfg, rng: np.random.Generator):
    """Street centre lines: list of (p0, p1, width, kind)."""
    h = cfg.size / 2 - 20.0
    n = max(int(round(2 * h / cfg.block)), 2)
    base = np.linspace(-h, h, n + 1)

    def jitter(v):
        v = v.copy()
        v[1:-1] += rng.uniform(-0.15, 0.15, n - 1) * cfg.block
        return v

    xs, ys = jitter(base), jitter(base)
    avenue_x = int(rng.integers(1, n))
    avenue_y = int(rng.integers(1, n))
    lines = []
    for i, y in enumerate(ys):
        ring = i in (0, n)
        w = cfg.avenue_width if i == avenue_y else cfg.street_width
        lines.append((np.array([-h, y]), np.array([h, y]), w, 1 if ring else 0))
    for j, x in enumerate(xs):
        ring = j in (0, n)
        w = cfg.avenue_width if j == avenue_x else cfg.street_width
        lines.append((np.array([x, -h]), np.array([x, h]), w, 1 if ring else 0))
    grid_nodes = np.array([(x, y) for x in xs for y in ys])
    for _ in range(cfg.n_diagonals):
        for _attempt in range(400):
            ang = rng.uniform(np.deg2rad(25), np.deg2rad(65)) + (np.pi / 2 if rng.random() < 0.5 else 0.0)
            c = rng.uniform(-0.3 * h, 0.3 * h, 2)
            d = np.array([np.cos(ang), np.sin(ang)])
            # clip the infinite line to the ring square
            ts = []
            for k in range(2):
                if abs(d[k]) > 1e-9:
                    ts += [(-h - c[k]) / d[k], (h - c[k]) / d[k]]
            ts = sorted(ts)
            p0, p1 = c + ts[1] * d, c + ts[2] * d
            cand = (p0, p1, cfg.avenue_width, 2)
            crossings = []
            for q0, q1, _, _ in lines:
                hit = _seg_intersect(p0, p1, q0, q1)
                if hit is not None:
                    crossings.append(p0 + hit[0] * (p1 - p0))
            crossings = np.array(crossings)
            dist = np.min(np.hypot(*(crossings[:, None, :] - grid_nodes[None]).transpose(2, 0, 1)), axis=1)
            sep = np.hypot(*(crossings[:, None] - crossings[None]).transpose(2, 0, 1))
            sep = sep[~np.eye(len(crossings), dtype=bool)]
            if dist.min() > 16.0 and (len(sep) == 0 or sep.min() > 16.0):
                lines.append(cand)
                break
    return lines


def _build_graph(lines) -> StreetGraph:
    nodes: list[np.ndarray] = []

    def node_id(p):
        for k, q in enumerate(nodes):
            if np.hypot(*(p - q)) < 0.5:
                return k
        nodes.append(p)
        return len(nodes) - 1

    on_line: list[list[tuple[float, int]]] = [[] for _ in lines]
    for i in range(len(lines)):
        for j in range(i + 1, len(lines)):
            hit = _seg_intersect(lines[i][0], lines[i][1], lines[j][0], lines[j][1])
            if hit is None:
                continue
            p = lines[i][0] + hit[0] * (lines[i][1] - lines[i][0])
            k = node_id(p)
            on_line[i].append((hit[0], k))
            on_line[j].append((hit[1], k))
    edges, width, kind = [], [], []
    for i, pts in enumerate(on_line):
        pts = sorted(set(pts))
        for (_, a), (_, b) in zip(pts[:-1], pts[1:], strict=True):
            if a != b and (a, b) not in edges and (b, a) not in edges:
                edges.append((a, b))
                width.append(lines[i][2])
                kind.append(lines[i][3])
    return StreetGraph(
        nodes=np.array(nodes, dtype=np.float64),
        edges=np.array(edges, dtype=np.int64),
        width=np.array(width, dtype=np.float64),
        kind=np.array(kind, dtype=np.int64),
    )


def _remove_links(g: StreetGraph, n: int, rng: np.random.Generator) -> StreetGraph:
    keep = np.ones(len(g.edges), dtype=bool)
    deg = np.array([len(a) for a in g.adjacency])
    for e in rng.permutation(len(g.edges)):
        if n <= 0:
            break
        a, b = g.edges[e]
        if g.kind[e] != 0 or deg[a] < 4 or deg[b] < 4:
            continue
        keep[e] = False
        deg[a] -= 1
        deg[b] -= 1
        n -= 1
    return StreetGraph(g.nodes, g.edges[keep], g.width[keep], g.kind[keep])


def build_street_graph(cfg, rng: np.random.Generator) -> StreetGraph:
    """The street graph of a town: ``cfg`` a ``TownConfig`` (size, block, widths, n_diagonals,
    n_removed_links); ``rng`` the town's generator (consumed exactly as the town build expects)."""
    return _remove_links(_build_graph(_street_lines(cfg, rng)), cfg.n_removed_links, rng)
