"""Real-scan evaluation: a test bag localised as the node would, in the three modes, one table.

    python -m tools.real_eval TEST_BAG --checkpoint DIR/model.pt --train-bags TRAIN_BAG... --out DIR/eval

Runs ``bag_to_poses`` (the node's poses, ``config/localizer.yaml`` with only ``checkpoint`` and
``map`` set) on the test bag three times: tracking (the default), global (``tracking: false``, every
scan on its own) and the model alone (``map: none``). Every scan that has a tuple counts: one with a
tuple but no pose is wrong and unverified. Prints and writes ``table.md``: SR (2 m / 5 degrees),
median e_t, within 5 m, verified (and how many of those are wrong), errors inside the 95 % ellipse,
the median 95 % semi-major axis of the verified poses, wall time a scan; and the oracle of the nearest
training pose (the training scan nearest to the truth: not a method, the bound a lookup of training
poses cannot pass). Draws each mode's trajectory over the map's points (``trajectory_MODE.png``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from bevdiffloc_core.evaluate import inside_ellipse
from bevdiffloc_core.mapping.calibrate import CHI2_2D_95

MODES = {"tracking": [], "global": ["--tracking", "false"], "model alone": ["--map", "none"]}


def read_rows(csv_path: Path) -> list[dict]:
    with csv_path.open() as fh:
        return [r for r in csv.DictReader(fh)]


def _f(v: str) -> float:
    return float(v) if v not in ("", None) else math.nan


def scored(rows: list[dict]) -> dict:
    """The figures of one mode's rows (every row with a tuple; no pose = wrong, unverified)."""
    rows = [r for r in rows if r["reason"] != "no_tuple_yet" and r["gt_x"] != ""]
    n = len(rows)
    e_t = np.array([_f(r["e_t_m"]) for r in rows])
    e_y = np.array([_f(r["e_yaw_deg"]) for r in rows])
    posed = np.isfinite(e_t)
    ok = posed & (np.nan_to_num(e_t, nan=1e9) < 2.0) & (np.nan_to_num(e_y, nan=1e9) < 5.0)
    ver = np.array([r["verified"] == "true" for r in rows])
    pred = np.array([[_f(r["x"]), _f(r["y"]), _f(r["yaw"])] for r in rows])
    gt = np.array([[_f(r["gt_x"]), _f(r["gt_y"]), _f(r["gt_yaw"])] for r in rows])
    cov = np.array([[[_f(r[f"cov_{a}_{b}"]) for b in "xy"] for a in "xy"] for r in rows]).reshape(-1, 2, 2)
    inside = posed & inside_ellipse(np.nan_to_num(pred), gt, np.nan_to_num(cov))
    semi = [math.sqrt(CHI2_2D_95 * np.linalg.eigvalsh(C).max()) for C, v in zip(cov, ver, strict=True) if v]
    return {
        "scans": n,
        "posed": int(posed.sum()),
        "sr": 100 * ok.mean(),
        "wrong": int((~ok).sum()),
        "median_t": float(np.nanmedian(e_t)),
        "within5": 100 * float(np.mean(posed & (np.nan_to_num(e_t, nan=1e9) < 5))),
        "verified": 100 * ver.mean(),
        "wrong_verified": int((ver & ~ok).sum()),
        "inside95": 100 * float(np.mean(inside)),
        "semi95": float(np.median(semi)) if semi else math.nan,
    }


def oracle(test_bag: Path, train_bags: list[Path], rows: list[dict]) -> dict:
    """The nearest training pose (by position) as the answer for every scored scan."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of, wrap_angle

    train = []
    for bag in train_bags:
        with BagReader(bag) as reader:
            train += [pose2d_of(np.asarray(f.pose)) for f in reader if f.pose is not None]
    train = np.asarray(train)
    rows = [r for r in rows if r["reason"] != "no_tuple_yet" and r["gt_x"] != ""]
    gt = np.array([[_f(r["gt_x"]), _f(r["gt_y"]), _f(r["gt_yaw"])] for r in rows])
    d = np.hypot(gt[:, None, 0] - train[None, :, 0], gt[:, None, 1] - train[None, :, 1])
    j = d.argmin(1)
    e_t = d[np.arange(len(gt)), j]
    e_y = np.degrees(np.abs([wrap_angle(a) for a in gt[:, 2] - train[j, 2]]))
    ok = (e_t < 2.0) & (e_y < 5.0)
    return {
        "scans": len(gt),
        "sr": 100 * ok.mean(),
        "median_t": float(np.median(e_t)),
        "within5": 100 * float(np.mean(e_t < 5.0)),
    }


def plot(rows: list[dict], map_path: Path | None, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevdiffloc_core.evaluate.plots import draw_map_points
    from bevdiffloc_core.mapping.pointmap import PointMap

    rows = [r for r in rows if r["reason"] != "no_tuple_yet" and r["gt_x"] != ""]
    fig, ax = plt.subplots(figsize=(8, 8))
    if map_path is not None and map_path.is_file():
        draw_map_points(ax, PointMap.load(map_path).points)
    gt = np.array([[_f(r["gt_x"]), _f(r["gt_y"])] for r in rows])
    ax.plot(gt[:, 0], gt[:, 1], "-", c="0.3", lw=1, label="ground truth (INS)")
    e_t, e_y = np.array([_f(r["e_t_m"]) for r in rows]), np.array([_f(r["e_yaw_deg"]) for r in rows])
    ok = (np.nan_to_num(e_t, nan=1e9) < 2) & (np.nan_to_num(e_y, nan=1e9) < 5)
    ver = np.array([r["verified"] == "true" for r in rows])
    xy = np.array([[_f(r["x"]), _f(r["y"])] for r in rows])
    for sel, style in (
        ((ver & ok), dict(c="tab:red", marker="o", s=12, label="verified, right")),
        ((ver & ~ok), dict(c="k", marker="o", s=16, label="verified, wrong")),
        (
            (~ver & ok),
            dict(facecolors="none", edgecolors="tab:orange", marker="o", s=16, label="unverified, right"),
        ),
        ((~ver & ~ok), dict(facecolors="none", edgecolors="k", marker="s", s=16, label="unverified, wrong")),
    ):
        if sel.any():
            ax.scatter(xy[sel, 0], xy[sel, 1], **style)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8, markerscale=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="the test bag (ground truth in the layout)")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--map", type=Path, default=None, help="the map (default: beside the checkpoint)")
    p.add_argument("--train-bags", type=Path, nargs="+", required=True, help="for the oracle row")
    p.add_argument("--params-file", default="config/localizer.yaml")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    from bevdiffloc_core.cli import bag_to_poses
    from bevdiffloc_core.mapping.pointmap import map_path_for

    map_path = args.map or map_path_for(args.checkpoint)
    table, rows_of = {}, {}
    for mode in args.modes:
        out = args.out / mode.replace(" ", "_")
        extra = ["--map", str(map_path)] if mode != "model alone" else []
        t0 = time.perf_counter()
        rc = bag_to_poses.main(
            [
                str(args.bag),
                "--out",
                str(out),
                "--params-file",
                args.params_file,
                "--checkpoint",
                str(args.checkpoint),
                *(["--no-progress"] if args.no_progress else []),
                *extra,
                *MODES[mode],
            ]
        )
        if rc != 0:
            print(f"real_eval: bag_to_poses failed for {mode} (exit {rc})", file=sys.stderr)
            return rc
        wall = time.perf_counter() - t0
        rows = read_rows(out / args.bag.name / "poses.csv")
        rows_of[mode] = rows
        table[mode] = dict(scored(rows), ms=1000 * wall / max(1, len(rows)))
        plot(
            rows,
            map_path,
            args.out / f"trajectory_{mode.replace(' ', '_')}.png",
            f"{args.bag.name}: {mode}, SR {table[mode]['sr']:.1f} %",
        )
    orc = oracle(args.bag, args.train_bags, next(iter(rows_of.values())))
    lines = [
        f"test bag {args.bag}, checkpoint {args.checkpoint}, map {map_path}, parameters {args.params_file}",
        "",
        "| mode | scans | SR (2 m / 5°) | wrong | median e_t | within 5 m | verified | wrong verified "
        "| inside 95 % | median 95 % semi-major (verified) | wall ms a scan |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, r in table.items():
        ver = "–" if mode == "model alone" else f"{r['verified']:.1f} %"
        wv = "–" if mode == "model alone" else str(r["wrong_verified"])
        semi = "–" if mode == "model alone" or math.isnan(r["semi95"]) else f"{r['semi95']:.2f} m"
        lines.append(
            f"| {mode} | {r['scans']} | {r['sr']:.1f} % | {r['wrong']} | {r['median_t']:.3f} m | "
            f"{r['within5']:.1f} % | {ver} | {wv} | {r['inside95']:.1f} % | {semi} | {r['ms']:.0f} |"
        )
    lines.append(
        f"| oracle: nearest training pose | {orc['scans']} | {orc['sr']:.1f} % | – | "
        f"{orc['median_t']:.3f} m | "
        f"{orc['within5']:.1f} % | – | – | – | – | – |"
    )
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(text)
    (args.out / "table.json").write_text(json.dumps({"modes": table, "oracle": orc}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
