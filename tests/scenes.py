"""Synthetic test scenes shared by the tests (not a test module)."""

from __future__ import annotations

import numpy as np


def wall_scene(seed: int, walls: int, extent: float, half_length: float, points: int,
               height: float) -> np.ndarray:
    """``walls`` random vertical walls: centres uniform in [-extent, extent]^2, random directions,
    ``points`` points each along +-half_length, z uniform in [0, height]. (walls x points, 3) float64."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(walls):
        c = rng.uniform(-extent, extent, 2)
        d = rng.normal(size=2)
        t = rng.uniform(-half_length, half_length, points)
        z = rng.uniform(0, height, points)
        out.append(np.column_stack([c + np.outer(t, d / np.linalg.norm(d)), z]))
    return np.concatenate(out)


# A model small enough to train a few steps in a test (bev 32 x 32, one block per layer).
TINY_MODEL = {
    "bev": {"half_size": 12.8, "resolution": 0.8, "leaf": 0.8, "saturation": 5},
    "num_rotations": 4, "cnn_stem": 4, "cnn_widths": [4, 8], "cnn_blocks": [1, 1],
    "vit_dim": 16, "vit_depth": 1, "vit_heads": 2, "vit_mlp_ratio": 2.0, "vit_grid": 2,
    "den_dim": 16, "den_layers": 1, "den_heads": 2, "den_ff": 32, "den_time_dim": 8,
}


def line_bags(root, sequences: int = 2, frames: int = 16) -> list[str]:
    """Bags of a sensor driving a gentle curve through one wall scene (sequence s 3 m to the side and
    turned by s rad), 10 Hz, points cropped to +-14 m; returns their paths."""
    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.geometry import se3_from_pose2d

    world = wall_scene(0, walls=25, extent=30, half_length=3, points=300, height=5)
    out = []
    for s in range(sequences):
        path = root / f"seq{s}"
        with BagWriter(path, map_info={"map_frame": "map", "sequence": f"seq{s}", "dataset": "unit"}) as w:
            for k in range(frames):
                T = se3_from_pose2d(0.7 * k - 5, 3.0 * s, 0.05 * k + s, 1.0)
                p = (world - T[:3, 3]) @ T[:3, :3]
                pts = p[np.abs(p[:, :2]).max(1) < 14].astype(np.float32)
                w.write(Frame(stamp_ns=10**9 + k * 10**8, points=pts, pose=T, frame_id="lidar"))
        out.append(str(path))
    return out
