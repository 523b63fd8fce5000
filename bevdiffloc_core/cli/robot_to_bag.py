"""robot_to_bag: your robot's recording (a PointCloud2 topic + poses) -> a bag in the project's layout.

Examples::

    robot_to_bag run1.bag data/bags/robot_run1 --tum run1_poses.txt --extrinsic 0.3 0 1.2 0 0 0
    robot_to_bag run1/ data/bags/robot_run1 --pose-topic /odometry/filtered
    robot_to_bag run1/ data/bags/robot_run1 --tf --map-frame map

Poses from --tum or --pose-topic are the robot base's; --extrinsic x y z roll pitch yaw (metres,
radians, R = Rz·Ry·Rx; --degrees for degrees) is the sensor's pose in the base. With --tf the TF
chain from --map-frame to the cloud's frame is used (or to --base-frame, then the extrinsic).
Exit status: 0 on success, 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bevdiffloc_core.cli._convert import add_bag_options, convert, converter_parser, dropped_note
from bevdiffloc_core.datasets import parse_xyzrpy
from bevdiffloc_core.datasets.robot import RobotRecording
from bevdiffloc_core.geometry import euler_to_matrix, se3


def build_parser() -> argparse.ArgumentParser:
    p = converter_parser("robot_to_bag", __doc__, "input",
                         "input bag: rosbag2 folder, .mcap/.db3 file or ROS 1 .bag")
    p.add_argument("--points-topic", help="PointCloud2 topic (default: the only one in the bag)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--tum", help="TUM trajectory file: stamp_s tx ty tz qx qy qz qw")
    src.add_argument(
        "--pose-topic", help="Odometry / PoseStamped / PoseWithCovarianceStamped topic in the bag"
    )
    src.add_argument("--tf", action="store_true", help="look poses up in the bag's /tf and /tf_static")
    p.add_argument("--map-frame", default="map", help="TF map frame (with --tf; default %(default)s)")
    p.add_argument("--base-frame", help="TF base frame the extrinsic is relative to (with --tf)")
    p.add_argument(
        "--extrinsic",
        nargs=6,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="sensor pose in the base frame (default: identity)",
    )
    p.add_argument("--degrees", action="store_true", help="--extrinsic angles in degrees")
    p.add_argument("--sensor-frame", help="frame_id to write for the points (default: the cloud's own)")
    p.add_argument("--max-gap", type=float, default=0.5, help="largest pose gap (s) interpolated across")
    p.add_argument(
        "--dataset", default="robot", help="dataset name recorded in the bag (default %(default)s)"
    )
    p.add_argument("--sequence", help="sequence name recorded in the bag (default: the input's name)")
    p.add_argument(
        "--origin",
        nargs=3,
        type=float,
        default=[0.0, 0.0, 0.0],
        metavar=("X", "Y", "Z"),
        help="map origin recorded in the bag's metadata (poses are not shifted)",
    )
    return add_bag_options(p)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def open_recording() -> RobotRecording:
        extrinsic = None
        if args.extrinsic is not None:
            x, y, z, r, pi, yw = parse_xyzrpy(args.extrinsic, "--extrinsic")
            if args.degrees:
                r, pi, yw = np.radians([r, pi, yw])
            extrinsic = se3(euler_to_matrix(r, pi, yw), [x, y, z])
        return RobotRecording(
            args.input,
            points_topic=args.points_topic,
            tum=args.tum,
            pose_topic=args.pose_topic,
            use_tf=args.tf,
            map_frame=args.map_frame,
            base_frame=args.base_frame,
            extrinsic=extrinsic,
            sensor_frame=args.sensor_frame,
            max_gap_s=args.max_gap,
        )

    def map_info(rec: RobotRecording) -> dict:
        return {
            "map_frame": "map",
            "map_origin": list(args.origin),
            "dataset": args.dataset,
            "sequence": args.sequence or Path(args.input).stem,
            "pose_source": rec.source,
        }

    def report(rec: RobotRecording, n: int) -> None:
        print(f"wrote {n} scans from {rec.points_topic} (poses: {rec.source}) to {args.output}; "
              f"{dropped_note(rec.dropped)}")

    return convert("robot_to_bag", args, open_recording, report, desc=lambda rec: Path(args.input).name,
                   map_info=map_info)


if __name__ == "__main__":
    sys.exit(main())
