"""Feature databases of several times the checkpoint's entries from real encodings of distinct places,
for ``bench_scale.py --real-dir``: drives of a larger town, generated and encoded one at a time.

    python bench/scale_database.py --checkpoint runs/compact/model.pt --out data/scale --drives 16
    python bench/scale_database.py --checkpoint runs/compact/model.pt --out data/scale --drives 80

Each drive is a training drive of one town (``make_benchmark --town-size``, 2 km a side by default: 16
times the shipped town's area), written as a bag in ``OUT/drives`` and encoded by the checkpoint's
encoder as the shipped database was (``config/train_small_cnn.yaml``'s database stage): every valid
frame, 15 augmented encodings with shifts of up to 4 px and 15 with up to 8 px, each turned by an exact
90° turn. The encodings become keys the checkpoint's way (``FeatureDatabase.transform``), are thinned
to one entry per pose cell as the checkpoint's (1.75 m x 10°), and are stored in ``OUT/keys/NAME.npz``
(float16 keys, poses, ids). The bank's rendered views are left out (they need the map's rendering:
hours more): these entries are real frames and their augmented encodings only.

Resumable: a drive whose keys are stored is skipped, a bag that is complete is not simulated again,
so the command may be stopped at any time and run again, in as many goes as it takes. A drive costs
about 4 minutes of one core (AMD EPYC) and gives about 18,000 entries. ``--drives`` is the number of
drives wanted in all; ``--first`` lets a second command start further on (each drive depends only on
the town and the drives before it, never on which command makes it).

``scale_entries`` (used by ``bench_scale.py``) reads the stored drives in order, thins them again
across drives (the first entry of a cell is kept, so drive order decides) and returns the entries a
database of ``factor`` times the checkpoint's needs beyond the checkpoint's own.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

#: the database stage of config/train_small_cnn.yaml: (copies, largest shift in px, seed offset)
AUGMENTED = ((15, 4, 0), (15, 8, 1))
THIN_CELL = 1.75
THIN_YAW = 10.0
#: the ids of the new town's drives start here (the checkpoint's training sequences are 0..3)
SEQ_BASE = 1000


def drive_name(i: int) -> str:
    return f"train_{i:02d}"


def encode_drive(model, bag: Path, seq: int, cache_dir: Path, seed: int = 0) -> dict:
    """One drive's thinned keys (float16), poses, ids and kinds, encoded as the shipped database was."""
    import torch

    from bevdiffloc_core.train.dataset import load_sequences
    from bevdiffloc_core.train.staged.features import encode_augmented, encode_views
    from bevdiffloc_core.train.staged.recipe import real_views

    db = model.database
    seqs = load_sequences([bag], model.config.bev, cache_dir, progress=False)
    real, ids = real_views(seqs, model.config.bev)
    ids[:, 0] = seq
    feats = [encode_views(model, real.dense, len(real), progress=False)]
    poses, src, kinds = [real.poses], [np.arange(len(real))], [np.zeros(len(real), np.uint8)]
    for copies, shift, s in AUGMENTED:
        f, lab, source = encode_augmented(model, real.dense, real.poses, copies, shift, seed + s,
                                          progress=False)
        feats.append(f)
        poses.append(lab)
        src.append(source)
        kinds.append(np.ones(len(lab), np.uint8))
    with torch.no_grad():
        keys = db.transform(torch.cat(feats))
    thin = db.like(keys, np.concatenate(poses), ids[np.concatenate(src)],
                   np.concatenate(kinds)).thinned(THIN_CELL, THIN_YAW)
    return {"keys": thin.keys.numpy().astype(np.float16), "poses": thin.poses, "ids": thin.ids,
            "kinds": thin.kinds, "encoded": np.int64(len(keys)), "frames": np.int64(len(real))}


def stored_drives(out: Path) -> list[Path]:
    """The drives' key files in drive order."""
    return sorted(p for p in (out / "keys").glob("train_*.npz") if p.stem[len("train_"):].isdigit())


def scale_entries(db, out: Path, factor: int):
    """The entries beyond the checkpoint's own ``db`` for a database of ``factor`` x its size, from the
    stored drives (their poses moved along x to start 100 m beyond the checkpoint's) ->
    (FeatureDatabase of the extra entries, number of drives read). Raises ValueError naming the
    command to run when too few drives are stored."""
    import torch

    want = (int(factor) - 1) * len(db)
    keys, poses, ids, kinds = [], [], [], []
    have, files, counted = 0, stored_drives(out), "before thinning across drives"
    for n, f in enumerate(files, 1):
        with np.load(f) as z:
            keys.append(torch.from_numpy(z["keys"].astype(np.float32)))
            poses.append(z["poses"])
            ids.append(z["ids"])
            kinds.append(z["kinds"])
        have = sum(map(len, poses))
        if have < want:  # thinning across drives only removes entries
            continue
        extra = db.like(torch.cat(keys), np.concatenate(poses), np.concatenate(ids),
                        np.concatenate(kinds)).thinned(THIN_CELL, THIN_YAW)
        have, counted = len(extra), "after thinning across drives"
        if have >= want:
            p = extra.poses[:want].copy()
            p[:, 0] += db.poses[:, 0].max() + 100.0 - p[:, 0].min()
            return db.like(extra.keys[:want], p, extra.ids[:want], extra.kinds[:want]), n
    raise ValueError(f"{out}: {len(files)} drives give {have:,} entries ({counted}), a {factor}x database "
                     f"needs {want:,} "
                     f"beyond the checkpoint's; run bench/scale_database.py --out {out} --drives N with more "
                     "drives")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="scale_database", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="", help="model whose encoder and key transform are used "
                   "('' = the shipped one)")
    p.add_argument("--out", type=Path, required=True, help="folder of the drives, their keys and caches")
    p.add_argument("--drives", type=int, required=True, help="drives wanted in all (resumes where it "
                   "stopped)")
    p.add_argument("--first", type=int, default=0, help="the first drive this command makes (default 0): "
                   "two commands with different --first share the work on two cores")
    p.add_argument("--town-size", type=float, default=2000.0, help="the town's side in metres (default 2000)")
    p.add_argument("--seed", type=int, default=7, help="the town's seed (default 7; the shipped town's is 0)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from bevdiffloc_core.cli.make_benchmark import main as make_benchmark

    ckpt = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    model, _ = load_checkpoint(ckpt)
    model.eval()
    (args.out / "keys").mkdir(parents=True, exist_ok=True)
    todo = [i for i in range(args.first, args.drives)
            if not (args.out / "keys" / f"{drive_name(i)}.npz").is_file()]
    print(f"{args.drives} drives of a {args.town_size:.0f} m town (seed {args.seed}) in {args.out}: "
          f"{len(stored_drives(args.out))} stored, {len(todo)} to go from drive {args.first}", flush=True)
    t_start = time.perf_counter()
    for done, i in enumerate(todo, 1):
        name = drive_name(i)
        t0 = time.perf_counter()
        rc = make_benchmark(["--out", str(args.out / "drives"), "--seed", str(args.seed), "--n-train",
                             str(args.drives), "--n-test", "0", "--town-size", str(args.town_size),
                             "--only", name, "--no-progress"])
        if rc:
            print(f"scale_database: make_benchmark could not write {name} (exit {rc})", file=sys.stderr)
            return rc
        t1 = time.perf_counter()
        got = encode_drive(model, args.out / "drives" / name, SEQ_BASE + i, args.out / "cache", seed=i)
        path = args.out / "keys" / f"{name}.npz"
        tmp = path.with_name(f".{name}.partial")  # not a drive until it is whole
        with open(tmp, "wb") as fh:
            np.savez(fh, **got)
        tmp.replace(path)
        spent = time.perf_counter() - t_start
        print(f"{name}: {got['frames']} frames, {got['encoded']:,} encodings -> {len(got['keys']):,} "
              "entries; "
              f"simulated in {t1 - t0:.0f} s, encoded in {time.perf_counter() - t1:.0f} s; "
              f"{done}/{len(todo)}, about {spent / done * (len(todo) - done) / 60:.0f} min to go", flush=True)
    total = 0
    for f in stored_drives(args.out):
        with np.load(f) as z:
            total += len(z["poses"])
    print(f"{len(stored_drives(args.out))} drives stored, {total:,} entries before thinning across drives; "
          f"the checkpoint holds {len(model.database):,}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
