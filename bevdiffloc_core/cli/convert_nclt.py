"""convert_nclt: an NCLT session (velodyne_sync/ or velodyne_hits.bin + ground truth) -> a bag.

Example::

    convert_nclt data/nclt/2012-01-22 data/bags/nclt_2012-01-22
    convert_nclt data/nclt/2012-01-22 OUT --source hits --groundtruth data/nclt/groundtruth_2012-01-22.csv

Sync points are in the body frame, so by default the cloud's frame is ``body`` and the pose is the
body's ground truth. ``--velodyne-extrinsic`` treats the points as Velodyne-frame points and writes
the Velodyne pose (body -> velodyne, default 0.002 -0.004 -0.957 m, 0.807 0.166 -90.703 deg).
The map origin (default 0 0 0: NCLT's own frame, ENU order) is recorded in the bag's metadata.
Exit status: 0 on success, 2 on bad input (the message names the file and line).
"""

from __future__ import annotations

import argparse
import sys

from bevdiffloc_core.cli._convert import add_bag_options, convert, converter_parser, dropped_note
from bevdiffloc_core.datasets.nclt import DEFAULT_ORIGIN, NCLT_BODY_TO_VELODYNE, NCLTSequence


def build_parser() -> argparse.ArgumentParser:
    p = converter_parser("convert_nclt", __doc__, "session",
                         "session folder (velodyne_sync/ or velodyne_hits.bin)")
    p.add_argument(
        "--source",
        choices=("auto", "sync", "hits"),
        default="auto",
        help="velodyne_sync scans or velodyne_hits.bin cut into sweeps (auto: sync if present)",
    )
    p.add_argument("--groundtruth", help="groundtruth_<date>.csv (default: found next to the session)")
    p.add_argument(
        "--velodyne-extrinsic",
        action="store_true",
        help="points are in the Velodyne frame: write the Velodyne pose (body -> velodyne)",
    )
    p.add_argument(
        "--extrinsic",
        nargs=6,
        type=float,
        default=list(NCLT_BODY_TO_VELODYNE),
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="body -> velodyne, metres and degrees (default %(default)s)",
    )
    p.add_argument(
        "--origin",
        nargs=3,
        type=float,
        default=list(DEFAULT_ORIGIN),
        metavar=("E", "N", "UP"),
        help="map origin in the ENU version of NCLT's frame (default %(default)s)",
    )
    p.add_argument(
        "--max-gap", type=float, default=0.5, help="largest ground-truth gap (s) interpolated across"
    )
    return add_bag_options(p)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def open_session() -> NCLTSequence:
        return NCLTSequence(
            args.session,
            source=args.source,
            groundtruth=args.groundtruth,
            velodyne_extrinsic=args.velodyne_extrinsic,
            extrinsic=args.extrinsic,
            origin=args.origin,
            max_gap_s=args.max_gap,
        )

    def report(seq: NCLTSequence, n: int) -> None:
        print(f"wrote {n} scans ({seq.source}, frame {seq.frame_id}) to {args.output}; "
              f"{dropped_note(seq.dropped)}")
        print(f"ground-truth rows with NaN skipped: {seq.nan_rows}")

    return convert("convert_nclt", args, open_session, report, desc=lambda seq: seq.root.name,
                   total=lambda seq: len(seq) or None)


if __name__ == "__main__":
    sys.exit(main())
