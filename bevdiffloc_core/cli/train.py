"""train: fit BEVDiffLoc on bags in the project's layout (staged CPU recipe, or the paper's end-to-end
recipe on CPU, one GPU or torchrun DDP).

Examples::

    train --config config/train_small.yaml                       # staged: bank, encoder, cache, denoiser
    train --config config/train_small.yaml --set encoder.steps=500 --out runs/quick
    train --config config/train_paper.yaml                       # end-to-end (paper recipe)
    train --config config/train_e2e_small.yaml --set epochs=10 --set augment.enabled=false
    torchrun --nproc_per_node=4 -m bevdiffloc_core.cli.train --config config/train_paper.yaml

A config with ``recipe: staged`` runs the staged recipe (``bevdiffloc_core.train.staged``): every
stage resumes from its state in the run directory, so rerunning the same command continues. The
end-to-end recipe resumes from ``last_state.pt``. Either way the run directory ends with
``model.pt``, a checkpoint the localizer, ``bag_to_poses`` and ``evaluate`` load.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    p.add_argument("--config", help="YAML file of train settings (see config/train_small.yaml)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting (dotted keys, YAML values), e.g. --set augment.tau=3; repeatable",
    )
    p.add_argument("--train-bags", nargs="+", help="training bags (replaces train_bags)")
    p.add_argument("--val-bags", nargs="+", help="validation bags (replaces val_bags)")
    p.add_argument("--out", help="run directory (out_dir)")
    p.add_argument("--preset", choices=["small", "paper"], help="model preset")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int, help="global batch (split across ranks under torchrun)")
    p.add_argument("--device", help="auto, cpu, cuda")
    p.add_argument("--workers", type=int, help="data-loader worker processes")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if out_dir holds a state")
    p.add_argument("--no-augmentation", action="store_true", help="ablation: no augmentation")
    p.add_argument("--no-mfa", action="store_true", help="ablation: plain CNN instead of MFA")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _overrides(args) -> list[str]:
    over = list(args.overrides)

    def add(key, value):
        if value is not None:
            over.append(f"{key}={value}")

    if args.train_bags:
        over.append("train_bags=[" + ", ".join(repr(b) for b in args.train_bags) + "]")
    if args.val_bags:
        over.append("val_bags=[" + ", ".join(repr(b) for b in args.val_bags) + "]")
    add("out_dir", repr(args.out) if args.out else None)
    add("preset", args.preset)
    add("epochs", args.epochs)
    add("batch_size", args.batch_size)
    add("device", args.device)
    add("num_workers", args.workers)
    add("threads", args.threads)
    if args.no_resume:
        over.append("resume=false")
    if args.no_augmentation:
        over.append("augment.enabled=false")
    if args.no_mfa:
        over.append("mfa=false")
    if args.no_progress:
        over.append("progress=false")
    return over


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from ..bags import BagError
    from ..checkpoint import CheckpointError
    from ..model.presets import ConfigError
    from ..train.config import read_config
    from ..train.e2e.trainer import Trainer, TrainError, load_config

    try:
        d = read_config(args.config, _overrides(args))
        if d.get("recipe", "end_to_end") == "staged":
            return _staged(d)
        cfg = load_config(args.config, _overrides(args))
        trainer = Trainer(cfg)
        history = trainer.fit()
    except (TrainError, BagError, ConfigError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"train: error: {exc}", file=sys.stderr)
        return 2
    if trainer.rank == 0 and history:
        last = history[-1]
        print(
            f"train: {trainer.epoch} epochs, final loss {last['loss']:.4f}; model {trainer.out / 'model.pt'}"
        )
    return 0


_END_TO_END_ONLY = ("val_bags", "epochs", "batch_size", "device", "num_workers", "resume", "augment", "mfa")


def _staged(d: dict) -> int:
    """Run the staged recipe; settings of the end-to-end recipe are refused by name."""
    from ..train.staged import load_staged_config, run_all

    wrong = sorted(k for k in d if k in _END_TO_END_ONLY)
    if wrong:
        raise ValueError(f"{wrong} are settings of the end-to-end recipe; a 'recipe: staged' config sets "
                         f"encoder.* / denoiser.* / bank.* instead (see config/train_small.yaml)")
    path = run_all(load_staged_config(d))
    print(f"train: model {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
