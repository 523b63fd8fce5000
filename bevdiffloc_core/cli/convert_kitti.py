"""convert_kitti: a KITTI odometry sequence (velodyne/, times.txt, calib.txt + poses/NN.txt) -> a bag.

Example::

    convert_kitti data/kitti/dataset/sequences/00 data/bags/kitti_00
    convert_kitti data/kitti/dataset/sequences/11 data/bags/kitti_11     # 11-21: no poses, no /ground_truth
    convert_kitti SEQ OUT --poses my_poses/00.txt --calib SEQ/calib.txt --t0 0.5

Points stay in the Velodyne frame (frame ``velodyne``, reflectance as intensity). The poses file
(default DATASET/poses/NN.txt, two levels above sequences/NN) holds cam0 poses P_i; the pose written
on /ground_truth is the Velodyne's, Tr^-1 · P_i · Tr with Tr (Velodyne -> cam0) from calib.txt. The
map frame is the first scan's Velodyne frame (origin 0 0 0, recorded in the bag's metadata with the
sequence name); each sequence has its own. Stamps are --t0 + times.txt, exact to the nanosecond.
Exit status: 0 on success, 2 on bad input (the message names the file and line).
"""

from __future__ import annotations

import argparse
import sys
from decimal import Decimal, InvalidOperation

from bevdiffloc_core.cli._convert import add_bag_options, convert, converter_parser
from bevdiffloc_core.datasets.kitti import DEFAULT_T0, KITTISequence


def _seconds(text: str) -> Decimal:
    try:
        d = Decimal(text)
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not d.is_finite():
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number of seconds")
    return d


def build_parser() -> argparse.ArgumentParser:
    p = converter_parser("convert_kitti", __doc__, "sequence",
                         "sequence folder DATASET/sequences/NN (velodyne/, times.txt, calib.txt)")
    p.add_argument(
        "--poses",
        metavar="FILE",
        help="poses file, 12 numbers a line (default: DATASET/poses/NN.txt; without one the bag "
        "has no /ground_truth)",
    )
    p.add_argument(
        "--calib", metavar="FILE", help="calib.txt with the Tr line (default: SEQUENCE/calib.txt)"
    )
    p.add_argument(
        "--t0",
        type=_seconds,
        default=Decimal(DEFAULT_T0),
        metavar="SECONDS",
        help="stamp of times.txt's 0 s, seconds since the epoch (default %(default)s = "
        "2011-10-03 13:00 UTC, the recording day of sequence 00)",
    )
    return add_bag_options(p)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def open_sequence() -> KITTISequence:
        seq = KITTISequence(args.sequence, poses=args.poses, calib=args.calib, t0=args.t0)
        if not seq.has_poses:
            print(
                f"note: sequence {seq.name} has no poses file ({seq.default_poses_path} not found; KITTI "
                "publishes poses for 00-10 only): the bag gets no /ground_truth. Give one with --poses"
            )
        return seq

    def report(seq: KITTISequence, n: int) -> None:
        gt = f"ground truth from {seq.poses_path}" if seq.has_poses else "no ground truth"
        print(f"wrote {n} scans (frame velodyne) to {args.output}; {gt}")
        print(f"stamps: t0 {seq.t0} s + times.txt; map frame: the first scan's Velodyne frame (origin 0 0 0)")

    return convert("convert_kitti", args, open_sequence, report, desc=lambda seq: seq.name)


if __name__ == "__main__":
    sys.exit(main())
