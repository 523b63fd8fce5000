"""Calibration of a map's verification threshold and registration covariance on its own training scans.

The inlier ratio that separates right registrations from wrong ones depends on the sensor (beams,
range, noise), on how densely the training drives sampled the place and on how good their poses
were: 0.9 fits the simulated town, where a right pose scores 0.98, but a real HDL-64E scan against a
map of key frames 3.5 m apart with INS poses scores about 0.95, and a wrong one up to 0.8. So
``build_map`` measures both on the training scans and stores the threshold with the map:

* each calibration scan is **left out** of the map it is registered to (its own voxel hits, sums and
  counts are taken back out of the accumulated map, and its pose out of the map's poses), so it sees
  the map a new scan of the same place would see;
* **right** registrations start near its true pose: a tracking step from 0.3 m / 1 degree off (fine
  stage) and global ones from 2 m sideways and 3 degrees off and from 4 m and 5 degrees the other
  way (coarse + fine); converged within 0.5 m and 1 degree of the truth, they are right;
* **wrong** candidates start at least 10 m or 30 degrees off: at two other training poses 10-60 m
  away, at the true position turned by 30-180 degrees, and at a random place 10-40 m away; any
  registration ending more than 2 m or 5 degrees from the truth is wrong (the SR criterion), a
  near start that stopped a few metres short included (on a straight street that is the wrong
  pose that scores highest);
* the threshold is the larger of the worst wrong ratio plus ``margin`` and the middle between the
  worst wrong ratio and the 5th percentile of the right ones: with about a hundred positives no
  figure can show 99.5 % precision, so a margin above the worst wrong case is what protects the
  verified poses;
* the registration covariance's scales are fitted on the right registrations so that 95 % of their
  errors lie inside the 95 % region (x-y ellipse, yaw interval), with the given floor;
* the **tracking cloud**: the tracking trial runs twice, on the scan's fine voxels thinned to
  ``TRACKING_POINTS`` (1,500) and on every one; the thinned cloud is chosen (``tracking_points``) when
  the tracking covariance it gives, with the scales fitted for it, has a median 95 % semi-major axis
  at most ``THINNING_TOLERANCE`` (1.05) times every voxel's, and the threshold and scales come from
  the chosen one's trials. On KITTI's HDL-64E training scans the thinned cloud widened it from 0.29
  to 0.36 m (every voxel is chosen); on the simulated town it cost 3 mm of median error.

The result goes into the map's ``info["calibration"]``; the localizer uses it when its
``verify_ratio`` / ``registration_covariance_scale`` parameters are 0 (the shipped defaults).
Everything is seeded: the same map and scans give the same calibration (``seconds`` apart). The
scales are fitted with the floor the localizer adds (``registration_covariance_floor``, stored
beside them): a different floor parameter leaves them slightly off.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from bevdiffloc_core.geometry import pose2d_of, wrap_angle
from bevdiffloc_core.mapping.matcher import TRACKING_POINTS

__all__ = ["HeldScan", "calibrate", "fit_scale", "threshold_of", "CHI2_2D_95", "CHI2_1D_95"]

CHI2_2D_95 = 5.991464547107979
CHI2_1D_95 = 3.841458820694124
#: a registration this close to the truth is right; farther than the SR bounds it is wrong
RIGHT_M, RIGHT_DEG = 0.5, 1.0
WRONG_M, WRONG_DEG = 2.0, 5.0
#: the thinned tracking cloud is chosen when its tracking covariance's median 95 % semi-major axis is at
#: most this many times every voxel's
THINNING_TOLERANCE = 1.05


@dataclass
class HeldScan:
    """A training scan kept for calibration: its points (sensor frame), pose ``T`` (4 x 4), index into
    the map's poses, and its contribution to the map accumulator (sorted unique voxel ``keys``, the
    ``sums`` (K, 3) and ``counts`` (K,) of its points in them)."""

    points: np.ndarray
    T: np.ndarray
    pose_index: int
    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray


def threshold_of(right: np.ndarray, wrong: np.ndarray, margin: float) -> float:
    """The verification threshold from the right and wrong inlier ratios (module docstring), in
    (0, 0.99]; 0.9 when there is no wrong candidate to set it against."""
    right, wrong = np.asarray(right, float), np.asarray(wrong, float)
    if len(wrong) == 0:
        return 0.9
    worst = float(wrong.max())
    mid = 0.5 * (worst + float(np.percentile(right, 5))) if len(right) else worst
    return float(min(max(worst + margin, mid), 0.99))


def fit_scale(d2_of, chi2_q: float, level: float = 0.95) -> float:
    """Smallest scale s (log bisection over 1e-3..1e6) at which the ``level`` quantile of the squared
    Mahalanobis distances ``d2_of(s)`` is at most ``chi2_q`` (they fall as s grows)."""
    lo, hi = math.log(1e-3), math.log(1e6)
    if np.quantile(d2_of(math.exp(lo)), level) <= chi2_q:
        return math.exp(lo)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.quantile(d2_of(math.exp(mid)), level) <= chi2_q:
            hi = mid
        else:
            lo = mid
    return float(math.exp(hi))


def _error(T: np.ndarray, truth: np.ndarray) -> np.ndarray:
    p, g = pose2d_of(T), pose2d_of(truth)
    return np.array([p[0] - g[0], p[1] - g[1], wrap_angle(p[2] - g[2])])


def _outcome(e: np.ndarray) -> str | None:
    """A registration's error (dx, dy, dyaw) -> "right" (within RIGHT_M / RIGHT_DEG), "wrong" (beyond
    the SR bounds) or None (between: neither)."""
    e_t, e_y = math.hypot(e[0], e[1]), math.degrees(abs(e[2]))
    if e_t < RIGHT_M and e_y < RIGHT_DEG:
        return "right"
    return "wrong" if e_t > WRONG_M or e_y > WRONG_DEG else None


def _start(truth: np.ndarray, dx: float, dy: float, dyaw: float) -> np.ndarray:
    """Planar start (3,) from a true pose moved by (dx, dy) in its own frame and turned by dyaw."""
    x, y, yaw = pose2d_of(truth)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(yaw + dyaw)])


def _left_out(keys, sums, counts, hits, held: HeldScan, min_hits: int, centre: np.ndarray,
              radius: float) -> np.ndarray:
    """Points of the map without ``held``'s contribution, in the square of half-side ``radius`` (x-y)
    around ``centre``."""
    pos = sums / np.maximum(counts, 1)[:, None]
    near = np.flatnonzero((np.abs(pos[:, 0] - centre[0]) < radius) & (np.abs(pos[:, 1] - centre[1]) < radius))
    h, s, c = hits[near].copy(), sums[near].copy(), counts[near].astype(np.float64)
    j = np.searchsorted(keys[near], held.keys)
    ok = (j < len(near))
    ok[ok] = keys[near][j[ok]] == held.keys[ok]
    j = j[ok]
    h[j] -= 1
    s[j] -= held.sums[ok]
    c[j] -= held.counts[ok]
    keep = (h >= min_hits) & (c > 0.5)
    return s[keep] / c[keep, None]


def calibrate(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray, hits: np.ndarray, poses: np.ndarray,
              held: list[HeldScan], *, voxel: float, min_hits: int, max_range: float,
              cov_floor: tuple[float, float] = (0.05, 0.0017), margin: float = 0.05, seed: int = 0,
              progress: bool = True, matcher_config=None) -> dict:
    """Threshold and covariance scales of a map (module docstring) -> the ``calibration`` dict.

    ``keys``/``sums``/``counts``/``hits``: the accumulated map (every voxel seen, sorted keys);
    ``poses`` (K, 6) the map's training poses; ``held``: the calibration scans.
    """
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.mapping.pointmap import PointMap
    from bevdiffloc_core.mapping.verifier import MapVerifier, VerifierConfig
    from bevdiffloc_core.progress import progress as progress_bar

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    raw = VerifierConfig(cov_scale_xy=1.0, cov_scale_yaw=1.0, cov_floor_xy=0.0, cov_floor_yaw=0.0)  # unscaled
    right, wrong, errors, covs, lost = [], [], [], [], 0
    # the tracking trial on each candidate tracking cloud (TRACKING_POINTS voxels, every voxel): its
    # right ratio, error and covariance apart; the global and wrong trials are the same for both
    tracked: dict[int, dict[str, list]] = {k: {"right": [], "errors": [], "covs": [], "lost": []}
                                           for k in (TRACKING_POINTS, 0)}
    xy_all = np.asarray(poses, np.float64)[:, :2]
    for h in progress_bar(held, desc="calibrate", unit="scan", disable=not progress):
        T = np.asarray(h.T, np.float64)
        local = _left_out(keys, sums, counts, hits, h, min_hits, T[:2, 3], max_range + 10.0)
        if len(local) < 100:
            continue
        others = np.delete(np.arange(len(poses)), h.pose_index)
        pm = PointMap(points=local, voxel=voxel, poses=np.asarray(poses)[others])
        verifier = MapVerifier(MapMatcher(pm, matcher_config), raw)
        track_scans = {k: verifier.matcher.prepare(h.points, track_points=k) for k in tracked}
        scan = track_scans[0]  # its fine and coarse clouds serve the global trials too (built once)
        side = rng.choice([-1.0, 1.0])
        jitter = rng.normal(0, 0.3 / math.sqrt(2), 2)
        trials = [("track", _start(T, *jitter, math.radians(rng.uniform(-1, 1)))),
                  ("global", _start(T, rng.uniform(-0.5, 0.5), 2.0 * side, math.radians(3.0) * side)),
                  ("global", _start(T, rng.uniform(-1.0, 1.0), -4.0 * side, -math.radians(5.0) * side))]
        d = np.hypot(*(xy_all[others] - T[:2, 3]).T)
        far = others[(d >= 10.0) & (d <= 60.0)]
        for k in rng.choice(far, size=min(2, len(far)), replace=False) if len(far) else []:
            p = np.asarray(poses[k], np.float64)
            yaw = wrap_angle(p[5] + math.radians(rng.normal(0, 5)))
            trials.append(("wrong", np.array([p[0], p[1], yaw])))
        turn = math.radians(rng.uniform(30, 180)) * rng.choice([-1.0, 1.0])
        trials.append(("wrong", _start(T, 0.0, 0.0, turn)))
        r, a = rng.uniform(10, 40), rng.uniform(-math.pi, math.pi)
        trials.append(("wrong", _start(T, r * math.cos(a), r * math.sin(a), rng.uniform(-math.pi, math.pi))))
        for kind, start in trials:
            T0 = verifier.initial_T(start)
            if kind == "track":  # the tracking step: the fine stage alone, from the true height
                T0[2, 3] = T[2, 3]
                for k, out in tracked.items():
                    reg = verifier.matcher.register(track_scans[k], T0, coarse=False)
                    e = _error(reg.T, T)
                    verdict = _outcome(e)
                    if verdict == "right":
                        out["right"].append(reg.inlier_ratio)
                        out["errors"].append(e)
                        out["covs"].append(verifier.covariance(reg))
                    elif verdict == "wrong":
                        out["lost"].append(reg.inlier_ratio)
                continue
            reg = verifier.matcher.register(scan, T0, coarse=True)
            e = _error(reg.T, T)
            verdict = _outcome(e)
            if verdict == "right":
                right.append(reg.inlier_ratio)
                if kind != "wrong":
                    errors.append(e)
                    covs.append(verifier.covariance(reg))
            elif verdict == "wrong":  # a near start that stopped short is wrong too
                wrong.append(reg.inlier_ratio)
                lost += kind != "wrong"
    # which tracking cloud: the thinned one when the tracking covariance it gives (each with its own
    # fitted scales) is no wider than every voxel's, within THINNING_TOLERANCE
    fits = {k: _fit(errors + t["errors"], covs + t["covs"], cov_floor, len(t["errors"]))
            for k, t in tracked.items()}
    semi = {k: f["tracking_semi_major_m"] if f else math.nan for k, f in fits.items()}
    thin = math.isfinite(semi[TRACKING_POINTS]) and semi[TRACKING_POINTS] <= THINNING_TOLERANCE * semi[0]
    chosen = TRACKING_POINTS if thin else 0
    t = tracked[chosen]
    right_a, wrong_a = np.asarray(right + t["right"]), np.asarray(wrong + t["lost"])
    thr = threshold_of(right_a, wrong_a, margin)
    out = {"verify_ratio": round(thr, 4), "margin": margin, "scans": len(held), "seed": seed,
           "right": _stats(right_a), "wrong": _stats(wrong_a), "right_lost": lost + len(t["lost"]),
           "right_verified": float(np.mean(right_a >= thr)) if len(right_a) else float("nan"),
           "registration_covariance_floor": list(cov_floor),
           "tracking_points": chosen,
           "tracking_semi_major_m": {str(k): (round(v, 4) if math.isfinite(v) else None)
                                     for k, v in semi.items()}}
    if fits[chosen]:
        out["registration_covariance_scale"] = fits[chosen]["scale"]
        out["errors"] = fits[chosen]["errors"]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def _fit(errors: list, covs: list, cov_floor: tuple[float, float], tracking: int) -> dict | None:
    """Covariance scales fitted on the right registrations (``errors`` (n, 3), unscaled ``covs``
    (n, 3, 3); the last ``tracking`` of them the tracking trials), the errors' medians, and the median
    95 % semi-major axis of the tracking trials' published x-y covariance; None with fewer than 10."""
    if len(errors) < 10:
        return None
    err, cov = np.asarray(errors), np.asarray(covs)
    fx, fy = cov_floor

    def d2_xy(s: float) -> np.ndarray:
        C = cov[:, :2, :2] * s + np.eye(2) * fx ** 2
        return np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.inv(C), err[:, :2])

    def d2_yaw(s: float) -> np.ndarray:
        return err[:, 2] ** 2 / (cov[:, 2, 2] * s + fy ** 2)

    sxy, syaw = fit_scale(d2_xy, CHI2_2D_95), fit_scale(d2_yaw, CHI2_1D_95)
    C = cov[len(cov) - tracking:, :2, :2] * round(sxy, 4) + np.eye(2) * fx ** 2
    semi = float(np.median(np.sqrt(CHI2_2D_95 * np.linalg.eigvalsh(C)[:, -1]))) if tracking else math.nan
    return {"scale": [round(sxy, 4), round(syaw, 4)], "tracking_semi_major_m": semi,
            "errors": {"n": len(err), "median_m": float(np.median(np.hypot(err[:, 0], err[:, 1]))),
                       "median_deg": float(np.degrees(np.median(np.abs(err[:, 2]))))}}


def _stats(a: np.ndarray) -> dict:
    if len(a) == 0:
        return {"n": 0}
    return {"n": int(len(a)), "min": float(a.min()), "p5": float(np.percentile(a, 5)),
            "p50": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}
