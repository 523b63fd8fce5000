"""Per-rank batches: W ranks with batch b/W see exactly the items of one process with batch b."""

from __future__ import annotations

import numpy as np
import torch

from bevdiffloc_core.train.config import epoch_order
from bevdiffloc_core.train.e2e.loader import collate, rank_items, rank_loader


class _Items(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 40

    def __getitem__(self, k: int) -> dict:
        return {"images": torch.full((3, 1, 2, 2), float(k)), "poses": torch.zeros(3, 3), "kind": 0,
                "seq": 0, "index": k, "seed": 1000 + k}


def test_rank_slices_partition_every_global_batch():
    order = epoch_order(40, epoch=2, seed=7, take=None, batch_size=8)
    parts = [rank_items(order, 8, r, 4) for r in range(4)]
    for step in range(len(order) // 8):
        got = np.concatenate([p[step * 2 : (step + 1) * 2] for p in parts])
        np.testing.assert_array_equal(got, order[step * 8 : (step + 1) * 8])
    assert len(rank_items(order[:0], 8, 0, 4)) == 0


def test_rank_loader_resumes_after_skipped_steps_and_collates():
    order = epoch_order(40, epoch=0, seed=1, take=None, batch_size=8)
    full = [b["index"].tolist() for b in rank_loader(_Items(), order, 8, 1, 2)]
    resumed = [b["index"].tolist() for b in rank_loader(_Items(), order, 8, 1, 2, skip_steps=2)]
    assert len(full) == 5 and resumed == full[2:]
    batch = collate([_Items()[3], _Items()[5]])
    assert batch["images"].shape == (2, 3, 1, 2, 2) and batch["seed"] == [1003, 1005]
    assert batch["index"].tolist() == [3, 5]
