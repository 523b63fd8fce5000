"""Batches of training tuples for one rank: the rank's share of an epoch order, and the collate.

Global batch j of an epoch is ``order[j·b : (j+1)·b]``; rank r of W takes its slice
``[r·b/W, (r+1)·b/W)`` of every global batch, so W ranks with batch b/W see exactly the items one
process with batch b sees, in the same steps.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["collate", "ListSampler", "rank_items", "rank_loader"]


def collate(items: list[dict]) -> dict:
    """``TupleDataset`` items -> a batch: images (b, T, 1, H, W), poses (b, T, 3), kind / seq /
    index (b,) tensors, seed a list of b ints."""
    return {
        "images": torch.stack([it["images"] for it in items]),
        "poses": torch.stack([it["poses"] for it in items]),
        "kind": torch.tensor([it["kind"] for it in items]),
        "seed": [it["seed"] for it in items],
        "seq": torch.tensor([it["seq"] for it in items]),
        "index": torch.tensor([it["index"] for it in items]),
    }


class ListSampler(torch.utils.data.Sampler):
    """Yields a fixed list of dataset indices in order."""

    def __init__(self, indices) -> None:
        self.indices = [int(i) for i in indices]

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def rank_items(order: np.ndarray, batch_size: int, rank: int, world: int) -> np.ndarray:
    """The items rank ``rank`` of ``world`` takes from an epoch ``order`` of whole global batches
    of ``batch_size``, in step order (``batch_size // world`` per step)."""
    lb, b = batch_size // world, batch_size
    if not len(order):
        return order
    steps = range(len(order) // b)
    return np.concatenate([order[j * b + rank * lb : j * b + (rank + 1) * lb] for j in steps])


def rank_loader(dataset, order: np.ndarray, batch_size: int, rank: int, world: int, *,
                skip_steps: int = 0, num_workers: int = 0) -> torch.utils.data.DataLoader:
    """DataLoader over this rank's share of ``order``, starting after ``skip_steps`` steps (resume)."""
    lb = batch_size // world
    local = rank_items(order, batch_size, rank, world)[skip_steps * lb :]
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=lb,
        sampler=ListSampler(local),
        num_workers=num_workers,
        collate_fn=collate,
        persistent_workers=False,
        drop_last=True,
    )
