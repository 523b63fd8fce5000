"""Metrics, tables, CSV and figures (paper Sec. IV), the retrieval baseline and the evaluate executable."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scenes import wall_scene

from bevdiffloc_core import evaluate as ev
from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.retrieval import RetrievalConfig, RetrievalIndex, descriptor_key, polar_descriptor
from bevdiffloc_core.train.augment import rotate_scan

PNG = b"\x89PNG\r\n\x1a\n"


def test_pose_errors_planar_distance_and_yaw_on_the_circle():
    gt = np.array([[0.0, 0.0, math.radians(179.0)], [10.0, 5.0, 0.0], [1.0, 1.0, -3.0]])
    pred = np.array(
        [[3.0, 4.0, math.radians(-179.0)], [10.0, 5.0, math.radians(90.0)], [1.0, 1.0, -3.0 + 2 * np.pi]]
    )
    e_t, e_y = ev.pose_errors(pred, gt)
    np.testing.assert_allclose(e_t, [5.0, 0.0, 0.0])
    np.testing.assert_allclose(e_y, [2.0, 90.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="same shape"):
        ev.pose_errors(pred[:2], gt)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ev.pose_errors(np.zeros((3, 2)), gt)


def test_summarise_means_medians_and_strict_success_thresholds():
    e_t = np.array([0.5, 1.99, 2.0, 0.1, 10.0])
    e_y = np.array([1.0, 4.99, 1.0, 5.0, 1.0])
    s = ev.summarise(e_t, e_y, inside95=np.array([1, 1, 0, 1, 0], bool))
    assert s.frames == 5
    assert s.sr == pytest.approx(40.0)  # only the first two: < 2 m and < 5 deg
    assert s.mean_t == pytest.approx(e_t.mean()) and s.median_t == pytest.approx(1.99)
    assert s.mean_y == pytest.approx(e_y.mean()) and s.median_y == pytest.approx(1.0)
    assert s.calib95 == pytest.approx(60.0)
    with pytest.raises(ValueError, match="no frames"):
        ev.summarise(np.zeros(0), np.zeros(0))


def test_inside_ellipse_and_calibration_of_a_true_gaussian():
    rng = np.random.default_rng(0)
    n = 4000
    cov2 = np.array([[4.0, 1.5], [1.5, 1.0]])
    err = rng.multivariate_normal([0, 0], cov2, size=n)
    gt = np.zeros((n, 3))
    pred = np.column_stack([err, np.zeros(n)])
    cov = np.tile(np.diag([0.0, 0.0, 0.01]), (n, 1, 1))
    cov[:, :2, :2] = cov2
    inside = ev.inside_ellipse(pred, gt, cov)
    assert inside.mean() == pytest.approx(0.95, abs=0.012)
    lv, obs = ev.calibration_curve(pred, gt, cov, levels=[0.5, 0.9])
    np.testing.assert_allclose(obs, [0.5, 0.9], atol=0.025)
    # too confident by 3x in standard deviation: far fewer inside
    assert ev.inside_ellipse(pred, gt, cov / 9.0).mean() < 0.5
    # boundary: on the chi-square 95 % contour of a unit covariance
    r = math.sqrt(-2 * math.log(0.05))
    one = np.array([[r * 0.999, 0, 0], [r * 1.001, 0, 0]])
    assert ev.inside_ellipse(one, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1))).tolist() == [True, False]
    # singular covariance: outside unless the error is exactly zero
    sing = np.zeros((2, 3, 3))
    assert ev.inside_ellipse(np.array([[0, 0, 0], [1, 0, 0.0]]), np.zeros((2, 3)), sing).tolist() == [
        True,
        False,
    ]


def _summary(sr, t, y):
    return ev.Summary(frames=10, mean_t=t, median_t=t / 2, mean_y=y, median_y=y / 2, sr=sr)


def test_markdown_table_has_the_paper_layout_and_bolds_the_best():
    res = {
        "Ours": {
            "a": _summary(90.0, 0.8, 1.2),
            "b": _summary(70.0, 2.0, 3.0),
            "overall": _summary(80, 1.4, 2.1),
        },
        "Retrieval": {
            "a": _summary(50.0, 0.9, 1.0),
            "b": _summary(80.0, 1.0, 4.0),
            "overall": _summary(65, 1, 2.5),
        },
    }
    text = ev.markdown_table(res)
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    assert lines[0] == (
        "| Method | a SR (%) | a e_t (m) / e_y (°) | b SR (%) | b e_t (m) / e_y (°) | overall SR (%) "
        "| overall e_t (m) / e_y (°) |"
    )
    assert (
        lines[2]
        == "| Ours | **90.0** | **0.80** / 1.20 | 70.0 | 2.00 / **3.00** | **80.0** | 1.40 / **2.10** |"
    )
    assert (
        lines[3]
        == "| Retrieval | 50.0 | 0.90 / **1.00** | **80.0** | **1.00** / 4.00 | 65.0 | **1.00** / 2.50 |"
    )
    med = ev.markdown_table(res, median=True)
    assert "| Ours | **90.0** | **0.40** / 0.60 |" in med
    with pytest.raises(ValueError, match="no result"):
        ev.markdown_table({"x": {"a": _summary(1, 1, 1)}}, ["a", "b"], overall=False)
    detail = ev.detail_table(res["Ours"])
    assert "| a | 10 | 90.0 | 0.800 | 0.400 | 1.200 | 0.600 | – |" in detail


def test_frame_csv_round_trip(tmp_path):
    rows = [
        {
            "sequence": "test_00",
            "index": 4,
            "stamp_ns": 1_700_000_000_123_456_789,
            "gt_x": 1.5,
            "gt_y": -2.0,
            "gt_yaw": 0.1,
            "pred_x": 1.0,
            "pred_y": -2.0,
            "pred_yaw": 0.2,
            "e_t": 0.5,
            "e_y_deg": 5.7,
            "success": False,
            "confidence": 0.75,
            "inside95": True,
        }
    ]
    path = ev.write_frame_csv(tmp_path / "f.csv", rows)
    back = ev.read_frame_csv(path)
    assert (
        back[0]["stamp_ns"] == 1_700_000_000_123_456_789
        and back[0]["success"] == 0
        and back[0]["inside95"] == 1
    )
    assert (
        back[0]["e_t"] == pytest.approx(0.5) and back[0]["sequence"] == "test_00" and back[0]["cov_xx"] == ""
    )
    with pytest.raises(FileNotFoundError, match="evaluate"):
        ev.read_frame_csv(tmp_path / "none.csv")


def test_figures_are_png_files(tmp_path):
    t = np.linspace(0, 2 * np.pi, 60)
    gt = np.column_stack([30 * np.cos(t), 30 * np.sin(t), t])
    pred = gt + np.random.default_rng(1).normal(scale=[1.0, 1.0, 0.05], size=gt.shape)
    e_t, e_y = ev.pose_errors(pred, gt)
    paths = [
        ev.plot_trajectory(tmp_path / "s.png", gt, pred, e_t, e_y, mode="success", title="seq"),
        ev.plot_trajectory(tmp_path / "y.png", gt, pred, e_t, e_y, mode="yaw"),
        ev.plot_cdf(tmp_path / "c.png", {"seq": (e_t, e_y)}),
        ev.plot_calibration(
            tmp_path / "k.png", {"seq": ev.calibration_curve(pred, gt, np.tile(np.eye(3), (60, 1, 1)))}
        ),
    ]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 5000
    with pytest.raises(ValueError, match="mode"):
        ev.plot_trajectory(tmp_path / "z.png", gt, pred, e_t, e_y, mode="heat")
    log = tmp_path / "train_log.csv"
    log.write_text("epoch,step,global_step,lr,loss,val_loss,val_sr,val_mean_t\n1,5,5,1e-4,2.0,,,\n"
                   "2,5,10,2e-4,1.5,1.6,10.0,40.0\n")
    assert ev.plot_learning_curve(log, tmp_path / "lc.png").read_bytes()[:8] == PNG
    with pytest.raises(FileNotFoundError, match="training log"):
        ev.plot_learning_curve(tmp_path / "none.csv", tmp_path / "lc2.png")


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_map_axes_frames_a_straight_utm_drive_in_a_square_with_readable_ticks():
    from matplotlib import pyplot as plt

    x = np.linspace(620_000.0, 620_300.0, 300)  # 300 m due east at UTM eastings, y constant
    xy = np.column_stack([x, np.full_like(x, 5_735_000.0)])
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    ax.plot(xy[:, 0], xy[:, 1])
    ev.map_axes(ax, xy, np.zeros((0, 3)))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x1 - x0 == pytest.approx(y1 - y0) and x1 - x0 > 300.0  # square, not a sliver
    assert x0 < x.min() and x.max() < x1 and y0 < 5_735_000.0 < y1
    assert ax.get_aspect() == 1.0
    fig.canvas.draw()
    labels = [t for t in ax.get_xticklabels() if t.get_text() and x0 <= t.get_position()[0] <= x1]
    assert 3 <= len(labels) <= 7
    assert all("e" not in t.get_text() for t in labels)  # plain eastings, no offset notation
    boxes = [t.get_window_extent() for t in labels]
    assert not any(_overlaps(a, b) for a, b in zip(boxes[:-1], boxes[1:], strict=True))
    # a single point still gets a real extent (the minimum span)
    ax2 = fig.add_subplot(2, 2, 4)
    ev.map_axes(ax2, np.array([[3.0, 4.0]]), min_span_m=20.0)
    assert ax2.get_xlim()[1] - ax2.get_xlim()[0] >= 20.0
    plt.close(fig)


def test_trajectory_legend_sits_off_the_data_with_a_small_start_star(tmp_path, monkeypatch):
    from bevdiffloc_core.evaluate import plots

    figures = []

    def keep(fig, path):
        figures.append(fig)
        return path

    monkeypatch.setattr(plots, "_save", keep)
    t = np.linspace(0, 1, 80)
    gt = np.column_stack([200 * t, np.zeros_like(t), np.zeros_like(t)])
    pred = gt + np.random.default_rng(2).normal(scale=[3.0, 3.0, 0.05], size=gt.shape)
    e_t, e_y = ev.pose_errors(pred, gt)
    ev.plot_trajectory(tmp_path / "s.png", gt, pred, e_t, e_y, mode="success", title="live")
    fig = figures[0]
    ax = fig.axes[0]
    fig.canvas.draw()
    legend = ax.get_legend()
    assert not _overlaps(legend.get_window_extent(), ax.get_window_extent())  # outside the axes
    sizes = [float(h.get_sizes()[0]) for h in legend.legend_handles if hasattr(h, "get_sizes")]
    assert len(sizes) == 3 and len(set(sizes)) == 1  # failed, success and start drawn alike
    star = ax.collections[-1]
    assert star.get_label() == "start" and float(star.get_sizes()[0]) <= 100.0


# ------------------------------------------------------------------------------------ retrieval

BEV = BEVConfig(half_size=25.6, resolution=0.8, leaf=0.8, saturation=5)


def _world():
    return wall_scene(4, walls=60, extent=80, half_length=4, points=400, height=6)


def _scan(world, T):
    p = (world - T[:3, 3]) @ T[:3, :3]
    return p[np.abs(p[:, :2]).max(1) < 30].astype(np.float32)


def test_descriptor_key_is_rotation_invariant():
    world = _world()
    T = se3_from_pose2d(5, 5, 0.3, 1.0)
    pts = _scan(world, T)
    cfg = RetrievalConfig()
    d0 = polar_descriptor(BEV.image(pts), cfg)
    d90 = polar_descriptor(BEV.image(rotate_scan(pts, T, np.pi / 2)[0]), cfg)
    np.testing.assert_allclose(np.roll(d0, cfg.sectors // 4, axis=1), d90, atol=1e-6)  # exact for 90 degrees
    k0, k90 = descriptor_key(d0, cfg.key_harmonics), descriptor_key(d90, cfg.key_harmonics)
    np.testing.assert_allclose(k0, k90, atol=1e-6)


def test_retrieval_finds_the_place_and_the_relative_yaw():
    world = _world()
    db_poses = [
        se3_from_pose2d(x, y, yaw, 1.0)
        for x, y, yaw in [(-60 + 6 * k, 10 * np.sin(k / 3), 0.2 * k) for k in range(20)]
    ]
    cfg = RetrievalConfig()
    descs = np.stack([polar_descriptor(BEV.image(_scan(world, T)), cfg) for T in db_poses])
    from bevdiffloc_core.geometry import pose2d_of

    index = RetrievalIndex(descs, pose2d_of(np.stack(db_poses)), cfg)
    for j, psi in ((3, math.radians(100.0)), (11, math.radians(-37.0)), (17, math.radians(180.0))):
        pts, T_q = rotate_scan(_scan(world, db_poses[j] @ se3_from_pose2d(0.3, -0.2, 0.0)), db_poses[j], psi)
        pose, idx, score = index.query(polar_descriptor(BEV.image(pts), cfg))
        assert idx == j and score > 0.5
        truth = pose2d_of(T_q)
        e_t, e_y = ev.pose_errors(pose[None], truth[None])
        assert e_t[0] == pytest.approx(0.0, abs=1e-9)  # the database frame's position is the answer
        assert e_y[0] < 2.0  # yaw_db - psi, to sub-sector precision (3-degree sectors)
    with pytest.raises(ValueError, match="descriptors"):
        RetrievalIndex(descs[:, :5], pose2d_of(np.stack(db_poses)), cfg)


# ------------------------------------------------------------------------------------ executable


def test_evaluate_cli(tmp_path):
    import torch

    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.cli import evaluate as cli
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    world = _world()
    bags = []
    for s in range(2):
        path = tmp_path / f"bag{s}"
        with BagWriter(path, map_info={"map_frame": "map", "sequence": f"seq{s}", "dataset": "unit"}) as w:
            for k in range(12):
                T = se3_from_pose2d(-20 + 2 * k, 4.0 * s, 0.1 * k, 1.0)
                w.write(Frame(stamp_ns=10**9 + k * 10**8, points=_scan(world, T), pose=T, frame_id="lidar"))
        bags.append(str(path))
    torch.manual_seed(0)
    cfg = get_preset(
        "small",
        bev=BEV,
        cnn_stem=4,
        cnn_widths=(4, 8),
        cnn_blocks=(1, 1),
        vit_dim=16,
        vit_depth=1,
        vit_heads=2,
        vit_grid=2,
        den_dim=16,
        den_layers=1,
        den_heads=2,
        den_ff=32,
        den_time_dim=8,
    )
    ckpt = save_checkpoint(
        tmp_path / "m.pt",
        BEVDiffLoc(cfg),
        pose_stats=PoseCodec([0, 0], [20, 20]),
        map_info={"dataset": "unit"},
    )
    out = tmp_path / "eval"
    rc = cli.main(
        [
            "--checkpoint",
            str(ckpt),
            "--bags",
            bags[1],
            "--retrieval-bags",
            bags[0],
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--num-samples",
            "2",
            "--steps",
            "2",
            "--no-progress",
            "--threads",
            "1",
        ]
    )
    assert rc == 0
    rows = ev.read_frame_csv(out / "frames.csv")
    assert [r["index"] for r in rows] == list(range(4, 12))  # past-only tuples: first at scan 2 s = 4
    assert all(r["sequence"] == "seq1" for r in rows)
    # the CSV errors are the errors of its poses
    e_t, _ = ev.pose_errors(
        np.array([[r["pred_x"], r["pred_y"], r["pred_yaw"]] for r in rows]),
        np.array([[r["gt_x"], r["gt_y"], r["gt_yaw"]] for r in rows]),
    )
    np.testing.assert_allclose(e_t, [r["e_t"] for r in rows], rtol=1e-4)
    text = (out / "evaluation.md").read_text()
    assert "| BEVDiffLoc |" in text and "| Retrieval (nearest training frame) |" in text
    ret = ev.read_frame_csv(out / "frames_retrieval.csv")
    assert len(ret) == 8 and max(r["e_t"] for r in ret) < 6.0  # parallel lane 4 m away: nearest frames
    for name in (
        "trajectory_success_seq1.png",
        "trajectory_yaw_seq1.png",
        "error_cdf.png",
        "calibration.png",
    ):
        assert (out / name).read_bytes()[:8] == PNG
    used = json.loads((out / "summary.json").read_text())["params"]
    assert (used["precision"], used["num_samples"], used["tuple_spacing"]) == ("float32", 2, 0.2)
    out16 = tmp_path / "eval_bf16"
    params = tmp_path / "params.yaml"  # the node's parameter file; the flag overrides its precision
    params.write_text("/**:\n  ros__parameters:\n    num_samples: 2\n    steps: 2\n    precision: float32\n")
    args16 = ["--checkpoint", str(ckpt), "--bags", bags[1], "--out", str(out16), "--params-file", str(params),
              "--no-progress", "--threads", "1", "--precision", "bfloat16"]
    assert cli.main(args16) == 0
    rows16 = ev.read_frame_csv(out16 / "frames.csv")
    assert [r["index"] for r in rows16] == [r["index"] for r in rows]
    used = json.loads((out16 / "summary.json").read_text())["params"]
    assert (used["precision"], used["num_samples"], used["steps"]) == ("bfloat16", 2, 2)
    assert "bfloat16" in (out16 / "evaluation.md").read_text()
    assert cli.main(["--checkpoint", str(tmp_path / "missing.pt"), "--bags", bags[1], "--out", str(out)]) == 2


def test_inside_yaw_interval_on_the_circle():
    from bevdiffloc_core.evaluate import inside_yaw_interval

    gt = np.array([[0.0, 0.0, math.pi - 0.01]] * 3)
    pred = np.array([[0.0, 0.0, -math.pi + 0.01], [0.0, 0.0, math.pi - 0.05], [0.0, 0.0, math.pi - 0.1]])
    cov = np.zeros((3, 3, 3))
    cov[:, 2, 2] = 0.02 ** 2  # 95 %: |e| <= 1.96 * 0.02 = 0.039 rad
    assert inside_yaw_interval(pred, gt, cov).tolist() == [True, False, False]  # 0.02 across the wrap
    with pytest.raises(ValueError, match="cov must be"):
        inside_yaw_interval(pred, gt, cov[:, :2, :2])


def test_trajectory_over_the_map_draws_its_points_under_the_poses(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevdiffloc_core.evaluate.plots import draw_map_points

    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-50, 50, (1000, 2)), np.full(1000, -2.0)])  # dropped: ground
    walls = np.column_stack([rng.uniform(-50, 50, (3000, 2)), np.full(3000, 1.0)])
    fig, ax = plt.subplots()
    draw_map_points(ax, np.concatenate([ground, walls]), most=1000)
    (drawn,) = ax.collections
    assert drawn.get_label() == "map points" and drawn.get_zorder() == 0
    assert len(drawn.get_offsets()) == 1000  # every 3rd of the 3000 above the ground
    plt.close(fig)
    t = np.linspace(0, 2 * np.pi, 60)
    gt = np.column_stack([30 * np.cos(t), 30 * np.sin(t), t])
    e_t, e_y = ev.pose_errors(gt, gt)
    png = ev.plot_trajectory(tmp_path / "m.png", gt, gt, e_t, e_y, verified=np.ones(60, bool),
                             map_points=walls)
    assert png.stat().st_size > 0
