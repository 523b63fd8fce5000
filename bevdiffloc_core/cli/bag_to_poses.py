"""bag_to_poses: localise every scan of one or more bags offline, in batches.

For each input bag, ``OUT/<bag name>/`` gets a rosbag2 MCAP bag of
``geometry_msgs/msg/PoseWithCovarianceStamped`` (``poses/``), a TUM trajectory (``poses.tum``), a CSV
with one row per scan (``poses.csv``: pose, covariance, confidence, status and reason) and
``summary.json``; with ground truth in the bag also the evaluation table (``evaluation.md``) and the
trajectory figures, computed by ``bevdiffloc_core.evaluate`` like the ``evaluate`` executable.
Outputs appear only when complete; rerunning after an interruption completes the missing bags.

Exit codes: 0 done, 2 bad input (unreadable/truncated bag, no or ambiguous cloud topic, checkpoint
that cannot be loaded or was trained on another map, output conflict).

The poses are what the ``localizer`` node publishes for the same scans and parameters (one
``Localizer`` object): read the node's own parameter file with ``--params-file`` and override any
of its entries with the flag of the same name (``--num-samples 16``, ``--base-to-sensor 0.5 0 1.8 0 0 0``).

Example: ``bag_to_poses bags/sample_test --out runs/poses --params-file config/localizer.yaml``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (flags documented in ``--help``)."""
    from bevdiffloc_core.param_files import add_param_flags

    p = argparse.ArgumentParser(
        prog="bag_to_poses",
        description="Localise every scan of rosbag2 bags (MCAP or sqlite3) with a BEVDiffLoc checkpoint, as "
        "the localizer node would with the same parameters; write a pose bag, a TUM trajectory, a "
        "per-scan CSV and, with ground truth, the evaluation.",
    )
    p.add_argument("bags", nargs="+", type=Path, help="input bags (rosbag2 directories or bag files)")
    p.add_argument("--out", required=True, type=Path, help="output directory (one subdirectory per bag)")
    p.add_argument("--points-topic", default=None, help="PointCloud2 topic (default: the bag's only one)")
    p.add_argument("--pose-topic", default=None,
                   help="topic of the output poses (default: '/' + the node's output_topic, /pose)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="tuples per denoiser call (default: BatchOptions' default, 32)")
    p.add_argument(
        "--encode-batch-size", type=int, default=None,
        help="scans per encoder call (default: the model's hint, 16 for the small preset, 1 for paper)",
    )
    p.add_argument("--no-pipeline", action="store_true",
                   help="denoise in the reading thread (default: a second thread denoises meanwhile)")
    p.add_argument("--overwrite", action="store_true", help="replace outputs made with other settings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_param_flags(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the tool; returns 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    from bevdiffloc_core.bags import BagError
    from bevdiffloc_core.batch import BatchError, BatchOptions
    from bevdiffloc_core.checkpoint import CheckpointError
    from bevdiffloc_core.localizer import load_localizer
    from bevdiffloc_core.mapping import MapError
    from bevdiffloc_core.outputs import output_name, process_bag
    from bevdiffloc_core.param_files import params_from_args
    from bevdiffloc_core.params import ParamError, checkpoint_path

    try:
        params = params_from_args(args)
        given = {"batch_size": args.batch_size, "encode_batch_size": args.encode_batch_size}
        options = BatchOptions(**{k: v for k, v in given.items() if v is not None},
                               pipelined=not args.no_pipeline)
        _check_bags(args.bags, output_name)
    except (BatchError, ParamError) as exc:
        print(f"bag_to_poses: error: {exc}", file=sys.stderr)
        return 2
    checkpoint = checkpoint_path(params.checkpoint)
    pose_topic = args.pose_topic or "/" + params.output_topic.lstrip("/")
    try:
        try:
            localizer = load_localizer(params)
        except (CheckpointError, MapError):
            raise
        except (ValueError, RuntimeError) as exc:  # unknown or unavailable device
            raise BatchError(
                f"cannot run checkpoint {checkpoint} on device {params.device!r} with threads "
                f"{params.threads}: {exc}. Fix: check --device (e.g. cpu, cuda) and --threads (>= 0)."
            ) from exc
        summaries = []
        for bag in args.bags:
            summaries.append(process_bag(
                localizer, bag, args.out, options, points_topic=args.points_topic, pose_topic=pose_topic,
                checkpoint=str(checkpoint), overwrite=args.overwrite, progress=not args.no_progress))
            print(summaries[-1].line())
    except (BagError, BatchError, CheckpointError, MapError) as exc:
        print(f"bag_to_poses: error: {exc}", file=sys.stderr)
        return 2
    scans = sum(s.scans for s in summaries)
    posed = sum(s.posed for s in summaries)
    print(f"total: {len(summaries)} bags, {scans} scans, {posed} poses, {scans - posed} without a pose")
    for s in summaries:
        if s.metrics:
            m = s.metrics
            print(f"{s.bag}: SR {m['sr']:.1f} %, e_t mean {m['mean_t']:.2f} / median {m['median_t']:.2f} m, "
                  f"e_y mean {m['mean_y']:.2f} / median {m['median_y']:.2f} deg over {m['frames']} scans "
                  f"(table and figures in {s.output})")
    return 0


def _check_bags(bags: list[Path], output_name) -> None:
    """Every bag exists and the output names are distinct (else BatchError naming the bag)."""
    from bevdiffloc_core.batch import BatchError

    seen: dict[str, Path] = {}
    for bag in bags:
        if not bag.exists():
            raise BatchError(f"bag {bag} does not exist. Fix: give a rosbag2 directory or a bag file.")
        name = output_name(bag)
        if name in seen:
            raise BatchError(
                f"bags {seen[name]} and {bag} would both write to <out>/{name}. "
                "Fix: run them with different --out directories."
            )
        seen[name] = bag


if __name__ == "__main__":
    sys.exit(main())
