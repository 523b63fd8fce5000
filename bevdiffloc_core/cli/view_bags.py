"""view_bags: draw the ground-truth trajectories of bags on one map, and a few BEV images, to PNG.

Writes ``OUT/trajectories.png`` (every bag's trajectory in the map frame, one colour per bag;
training bags solid, test bags dashed, others dotted — the split comes from the bag's
``bevdiffloc.split`` metadata, else from the bag's name) and ``OUT/bev_<bag>.png`` (``--bev-count``
BEV images, paper Eq. 1, of frames spread evenly through each bag, with their stamps and poses).

Example: ``view_bags data/synth/train_* data/synth/test_* --out runs/view``

Exit codes: 0 done, 2 unreadable bag, missing topic or no ground truth in any bag.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "bag_split"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="view_bags",
        description="Draw all bags' ground-truth trajectories on one map and a few BEV images per bag (PNG).",
    )
    p.add_argument("bags", nargs="+", type=Path, help="bags (rosbag2 folders, .mcap/.db3 files, ROS 1 .bag)")
    p.add_argument("--out", required=True, type=Path, help="output folder for the PNG files")
    p.add_argument("--bev-count", type=int, default=4, help="BEV images per bag (default 4, 0: none)")
    p.add_argument("--points-topic", default=None, help="PointCloud2 topic (default: auto-detect)")
    p.add_argument("--pose-topic", default=None, help="ground-truth topic (default: auto-detect)")
    p.add_argument("--half-size", type=float, default=50.0, help="BEV half size in metres (default 50)")
    p.add_argument("--resolution", type=float, default=0.4, help="BEV metres per pixel (default 0.4)")
    p.add_argument("--dpi", type=int, default=110, help="figure resolution (default 110)")
    return p


def bag_split(name: str, map_info: dict) -> str:
    """"train", "test" or "other", from ``map_info['split']`` or the bag's name."""
    split = str(map_info.get("split", "")).lower()
    if split in ("train", "test"):
        return split
    low = name.lower()
    if "test" in low:
        return "test"
    if "train" in low:
        return "train"
    return "other"


_STYLE = {"train": "-", "test": "--", "other": ":"}


def _bag_name(path: Path) -> str:
    return path.stem if path.is_file() else path.name


def _bev_frames(reader, count: int) -> list:
    """Frames at ``count`` evenly spread indices (decoding stops after the last one)."""
    n = len(reader)
    if count <= 0 or n == 0:
        return []
    wanted = sorted({int(round(v)) for v in np.linspace(0, n - 1, min(count, n))})
    out = []
    for k, frame in enumerate(reader):
        if k in wanted:
            out.append(frame)
        if k >= wanted[-1]:
            break
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the tool; returns 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevdiffloc_core.bags import BagError, BagReader
    from bevdiffloc_core.bev import bev_image
    from bevdiffloc_core.evaluate import map_axes
    from bevdiffloc_core.geometry import yaw_of

    try:
        args.out.mkdir(parents=True, exist_ok=True)
        cmap = plt.get_cmap("tab10" if len(args.bags) <= 10 else "tab20")
        fig, ax = plt.subplots(figsize=(9, 9))
        drawn = []
        written = []
        for i, path in enumerate(args.bags):
            name = _bag_name(path)
            with BagReader(path, args.points_topic, args.pose_topic) as reader:
                split = bag_split(name, reader.map_info)
                pos = reader.ground_truth.positions
                colour = cmap(i % cmap.N)
                if len(pos):
                    ax.plot(pos[:, 0], pos[:, 1], _STYLE[split], color=colour, lw=1.4,
                            label=f"{name} ({split}, {len(reader)} scans)")
                    ax.plot(pos[0, 0], pos[0, 1], "o", color=colour, ms=5)
                    drawn.append(pos)
                frames = _bev_frames(reader, args.bev_count)
            if frames:
                fig_b, axs = plt.subplots(1, len(frames), figsize=(3.6 * len(frames), 3.9), squeeze=False)
                for a, fr in zip(axs[0], frames, strict=True):
                    img = bev_image(fr.points, half_size=args.half_size, resolution=args.resolution)
                    a.imshow(img, cmap="gray_r", vmin=0.0, vmax=1.0)
                    occupied = int(np.count_nonzero(img))
                    title = f"scan {fr.index}, {fr.stamp_ns / 1e9:.1f} s\n{occupied} px occupied"
                    if fr.pose is not None:
                        yaw = np.degrees(yaw_of(fr.pose))
                        title += f"\nx {fr.pose[0, 3]:.1f} y {fr.pose[1, 3]:.1f} yaw {yaw:.0f}°"
                        ax.plot(fr.pose[0, 3], fr.pose[1, 3], "s", color=colour, ms=4, mfc="none")
                    a.set_title(title, fontsize=8)
                    a.set_xticks([])
                    a.set_yticks([])
                fig_b.suptitle(f"{name}: BEV images (x forward = up, {args.resolution} m/px)", fontsize=10)
                fig_b.tight_layout(rect=(0, 0, 1, 0.9))
                out_b = args.out / f"bev_{name}.png"
                fig_b.savefig(out_b, dpi=args.dpi)
                plt.close(fig_b)
                written.append(out_b)
        if not drawn:
            raise BagError("no bag has ground-truth poses to draw; "
                           "pass --pose-topic if the topic has another name")
        map_axes(ax, *drawn)
        ax.set_xlabel("x (m, map)")
        ax.set_ylabel("y (m, map)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        ax.set_title("ground-truth trajectories (solid: train, dashed: test; o start, □ BEV frames)")
        fig.tight_layout()
        out_t = args.out / "trajectories.png"
        fig.savefig(out_t, dpi=args.dpi)
        plt.close(fig)
        written.insert(0, out_t)
        for w in written:
            print(w)
        return 0
    except (BagError, ValueError, OSError) as exc:
        print(f"view_bags: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
