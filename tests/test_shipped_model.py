"""The shipped checkpoint still localises the committed sample bag.

`bevdiffloc_core/models/bevdiffloc_small_synth.pt` (the staged recipe with the plain-CNN encoder:
`config/train_small_cnn.yaml`, `config/train_small_cnn_long.yaml`, then
`config/train_small_cnn_long2.yaml`, then `compact_checkpoint` with its defaults; reports in
`docs/results/synth_small_cnn/` and `docs/results/bench/compact.md`) on
`bags/sample_test` (150 scans of the benchmark's test_00) through the batch path (Localizer +
Estimator with the default parameters: the denoiser guided by the feature database, fused with the
scan's nearest entries, 4 query turns, past-only tuples i-4, i-2, i, 8 samples, 2 DDIM steps, seed
0). A change to the simulator, the BEV, the model, the database, the retrieval guidance, the sampler
or the fused pose that breaks localisation fails here.

Thresholds: the SR measured on this bag when the checkpoint was committed minus 5 points (or 80 %,
whichever is lower), the median position error at 1.5 x and the median yaw error at 2 x the
measured values. The checkpoints this one replaced scored here: the same model with its whole
database (219,585 entries of 256 int8 axes, 83.5 MB; this one is its `compact_checkpoint`, 24.3 MB)
SR 87.0 %, 0.81 m / 0.45 deg; the encoder's second cycle (the
denoiser's pose) SR 82.9 %, 0.74 m / 0.72 deg; its first cycle, without the wide entries, 61.0 %,
1.51 m / 0.54 deg; the ViT-encoder one 35.6 %, 3.37 m / 1.37 deg (10 DDIM steps); the end-to-end
one 0.0 %, 19.7 m / 6.15 deg. Set the *_MEASURED values anew whenever a better checkpoint is
committed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "sample_test"
# measured when the checkpoint was committed (docs/results/bench/compact.md, "The shipped model")
SR_MEASURED = 87.0  # percent
MEDIAN_T_MEASURED = 0.85  # metres
MEDIAN_Y_MEASURED = 0.39  # degrees
SR_THRESHOLD = min(SR_MEASURED - 5.0, 80.0)


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file() or not SAMPLE.is_dir(), reason="shipped files missing")
def test_shipped_checkpoint_localises_the_sample_bag():
    import torch

    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.batch import BatchOptions, localize_frames
    from bevdiffloc_core.estimator import Estimator
    from bevdiffloc_core.evaluate import pose_errors, summarise
    from bevdiffloc_core.localizer import Localizer

    torch.manual_seed(0)
    est = Estimator.from_checkpoint(None, threads=2)
    assert est.map_info.get("dataset") == "bevdiffloc-synth"
    with BagReader(SAMPLE) as reader:
        rows = [r for r in localize_frames(Localizer(est), reader, BatchOptions(batch_size=50)) if r.ok]
    assert len(rows) == 146  # 150 scans, the first 4 have no past tuple
    pred = np.stack([r.pose for r in rows])
    gt = np.stack([r.gt for r in rows])
    s = summarise(*pose_errors(pred, gt))
    assert s.sr >= SR_THRESHOLD, f"SR {s.sr:.1f} % < {SR_THRESHOLD} % (measured {SR_MEASURED} %)"
    assert s.median_t <= 1.5 * MEDIAN_T_MEASURED, (
        f"median e_t {s.median_t:.1f} m (measured {MEDIAN_T_MEASURED})"
    )
    assert s.median_y <= 2.0 * MEDIAN_Y_MEASURED, (
        f"median e_y {s.median_y:.1f} deg (measured {MEDIAN_Y_MEASURED})"
    )
