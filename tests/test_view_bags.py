"""view_bags: trajectories of several bags on one map and BEV images, written as PNG."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import colors
from matplotlib import pyplot as plt

from bevdiffloc_core.bags import BagWriter, Frame
from bevdiffloc_core.cli import view_bags
from bevdiffloc_core.geometry import se3_from_pose2d


def _cloud(rng):
    """A wall 10 m ahead and a pole on the left: points in the sensor frame."""
    y = rng.uniform(-8, 8, 3000)
    z = rng.uniform(0, 4, 3000)
    wall = np.stack([np.full_like(y, 10.2), y, z], 1)
    pole = np.stack([np.full(400, 0.2), np.full(400, 6.2), rng.uniform(0, 5, 400)], 1)
    return np.concatenate([wall, pole]).astype(np.float32)


def _bag(path, split, xy0, heading, n=12, with_pose=True):
    rng = np.random.default_rng(len(str(path)))
    with BagWriter(path, map_info={"dataset": "t", "split": split} if split else {"dataset": "t"}) as w:
        for k in range(n):
            x, y = xy0[0] + k * np.cos(heading), xy0[1] + k * np.sin(heading)
            pose = se3_from_pose2d(x, y, heading, 1.8) if with_pose else None
            w.write(Frame(stamp_ns=1_000_000_000 + k * 100_000_000, points=_cloud(rng), pose=pose,
                          frame_id="velodyne"))


def _has_colour(png, rgb, tol=0.08):
    img = plt.imread(png)[..., :3]
    return bool(np.any(np.all(np.abs(img - np.asarray(rgb)) < tol, axis=-1)))


def test_view_bags_draws_every_bag_and_bev_images(tmp_path, capsys):
    _bag(tmp_path / "run_a", "train", (0.0, 0.0), 0.0)
    _bag(tmp_path / "run_b", "test", (0.0, 20.0), np.pi / 2)
    _bag(tmp_path / "other_c", None, (30.0, 0.0), np.pi)
    out = tmp_path / "view"
    rc = view_bags.main([str(tmp_path / n) for n in ("run_a", "run_b", "other_c")]
                        + ["--out", str(out), "--bev-count", "2", "--dpi", "50"])
    assert rc == 0
    printed = capsys.readouterr().out.split()
    expected = ["trajectories.png", "bev_run_a.png", "bev_run_b.png", "bev_other_c.png"]
    assert [p.split("/")[-1] for p in printed] == expected
    tab = plt.get_cmap("tab10")
    for i in range(3):  # one colour per bag on the map
        assert _has_colour(out / "trajectories.png", colors.to_rgb(tab(i)))
    bev = plt.imread(out / "bev_run_a.png")
    assert bev.shape[1] > 1.6 * bev.shape[0]  # two panels side by side
    assert np.mean(bev[..., :3] < 0.3) > 0.001  # the wall is drawn dark on white


def _longest_runs(png) -> tuple[float, float]:
    """Longest vertical and horizontal runs of dark pixels (the axes spines), as shares of the
    image height and width."""
    dark = np.all(plt.imread(png)[..., :3] < 0.4, axis=-1)

    def longest(rows):
        best = 0
        for row in rows:
            edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
            if len(edges):
                best = max(best, int(np.max(edges[1::2] - edges[::2])))
        return best

    return longest(dark.T) / dark.shape[0], longest(dark) / dark.shape[1]


def test_view_bags_draws_a_single_straight_bag_in_a_square_plot(tmp_path):
    rng = np.random.default_rng(3)
    with BagWriter(tmp_path / "straight", map_info={"dataset": "t"}) as w:
        for k in range(60):  # 300 m due east at UTM-sized coordinates, drifting 3 cm north
            pose = se3_from_pose2d(620_000.0 + 5.0 * k, 5_735_000.0 + 0.0005 * k, 0.0, 1.8)
            w.write(Frame(stamp_ns=1_000_000_000 + k * 100_000_000, points=_cloud(rng)[:300], pose=pose,
                          frame_id="velodyne"))
    out = tmp_path / "view"
    assert view_bags.main([str(tmp_path / "straight"), "--out", str(out), "--bev-count", "0"]) == 0
    tall, wide = _longest_runs(out / "trajectories.png")
    assert tall > 0.6 and wide > 0.6  # the axes box is a square, not a sliver


def test_bag_split_from_metadata_or_name():
    assert view_bags.bag_split("x", {"split": "test"}) == "test"
    assert view_bags.bag_split("train_03", {}) == "train"
    assert view_bags.bag_split("my_test_run", {}) == "test"
    assert view_bags.bag_split("robot", {}) == "other"


def test_view_bags_errors_and_help(tmp_path, capsys):
    _bag(tmp_path / "nogt", None, (0.0, 0.0), 0.0, n=3, with_pose=False)
    assert view_bags.main([str(tmp_path / "nogt"), "--out", str(tmp_path / "v"), "--bev-count", "0"]) == 2
    assert "no bag has ground-truth poses" in capsys.readouterr().err
    assert view_bags.main([str(tmp_path / "missing"), "--out", str(tmp_path / "v")]) == 2
    with pytest.raises(SystemExit) as exc:
        view_bags.main(["--help"])
    assert exc.value.code == 0
