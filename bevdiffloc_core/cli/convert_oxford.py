"""convert_oxford: an Oxford Radar RobotCar sequence folder -> a bag in the project's layout.

Example::

    convert_oxford data/oxford/2019-01-11-14-02-26-radar-oxford-10k data/bags/oxford_2019-01-11-14-02-26
    convert_oxford SEQ OUT --merge-right --extrinsic velodyne_left -0.6 -0.34 -0.27 0 -0.042 -3.1337

All sequences share one map frame: the origin defaults to UTM 30U (E 620000, N 5735000, up 0) m
(``--origin E N UP`` or ``--origin first``) and is recorded in the bag's metadata.
Exit status: 0 on success, 2 on bad input (the message names the file and line).
"""

from __future__ import annotations

import argparse
import sys

from bevdiffloc_core.cli._convert import add_bag_options, convert, converter_parser, dropped_note
from bevdiffloc_core.datasets import DatasetError, parse_xyzrpy
from bevdiffloc_core.datasets.oxford import DEFAULT_ORIGIN, OXFORD_EXTRINSICS, OxfordSequence


def build_parser() -> argparse.ArgumentParser:
    p = converter_parser("convert_oxford", __doc__, "sequence",
                         "sequence folder (velodyne_left/, velodyne_left.timestamps, gps/ins.csv)")
    p.add_argument(
        "--merge-right",
        action="store_true",
        help="merge velodyne_right sweeps (paired by nearest stamp) into the left cloud",
    )
    p.add_argument(
        "--format",
        choices=("auto", "bin", "png"),
        default="auto",
        help="scan files to read: planar .bin, raw .png packets, or auto (.bin, else .png)",
    )
    p.add_argument(
        "--origin",
        nargs="+",
        metavar="V",
        default=[str(v) for v in DEFAULT_ORIGIN],
        help="map origin 'E N UP' in UTM metres, or 'first' (this sequence's first INS row); "
        "default %(default)s, shared by all sequences",
    )
    p.add_argument(
        "--extrinsic",
        nargs=7,
        action="append",
        default=[],
        metavar=("NAME", "X", "Y", "Z", "R", "P", "Y"),
        help=f"override an extrinsic ({', '.join(OXFORD_EXTRINSICS)}): x y z roll pitch yaw in "
        "metres/radians in the stereo-camera frame; repeatable",
    )
    p.add_argument("--max-gap", type=float, default=0.5, help="largest INS gap (s) interpolated across")
    p.add_argument(
        "--pair-tolerance",
        type=float,
        default=0.025,
        help="largest left/right stamp difference (s) for merging",
    )
    return add_bag_options(p)


def _origin(values: list[str]):
    if values == ["first"]:
        return "first"
    if len(values) != 3:
        raise DatasetError(f"--origin takes 'first' or three numbers E N UP, got {' '.join(values)!r}")
    try:
        return tuple(float(v) for v in values)
    except ValueError as exc:
        raise DatasetError(f"--origin: {exc}") from None


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def open_sequence() -> OxfordSequence:
        extrinsics = {name: parse_xyzrpy(vals, f"--extrinsic {name}") for name, *vals in args.extrinsic}
        return OxfordSequence(
            args.sequence,
            merge_right=args.merge_right,
            extrinsics=extrinsics,
            origin=_origin(args.origin),
            fmt=args.format,
            max_gap_s=args.max_gap,
            pair_tol_s=args.pair_tolerance,
        )

    def report(seq: OxfordSequence, n: int) -> None:
        print(f"wrote {n} scans to {args.output}; {dropped_note(seq.dropped)}")
        if args.merge_right:
            print(f"left scans without a right partner within {args.pair_tolerance} s: {seq.unpaired}")
        print(f"map origin (UTM 30U E, N, up): {list(seq.origin)}")

    return convert("convert_oxford", args, open_sequence, report, desc=lambda seq: seq.root.name)


if __name__ == "__main__":
    sys.exit(main())
