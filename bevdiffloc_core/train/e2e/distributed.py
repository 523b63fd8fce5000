"""Distributed training helpers (torchrun / DDP): process group, device, BatchNorm synchronisation.

Under torchrun the environment variables RANK / WORLD_SIZE / LOCAL_RANK select the role; one
process (WORLD_SIZE unset or 1) is rank 0 of a world of 1 and every helper here is then a no-op.
Backend: nccl on CUDA, gloo on the CPU. torch's own ``nn.SyncBatchNorm`` needs a GPU, so on the CPU
:class:`DistSyncBatchNorm` all-reduces the batch statistics through gloo instead.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "DistSyncBatchNorm",
    "convert_sync_batchnorm",
    "init_distributed",
    "pick_device",
    "barrier",
    "mean_over_ranks",
    "wrap_for_ranks",
]


def init_distributed(device: str = "auto") -> tuple[int, int]:
    """(rank, world size): joins the process group torchrun describes (WORLD_SIZE > 1), else (0, 1).

    device: the run's ``TrainConfig.device``; "cpu" forces the gloo backend even where CUDA exists.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and device != "cpu" else "gloo"
        dist.init_process_group(backend=backend)
    return dist.get_rank(), dist.get_world_size()


def pick_device(want: str, world: int, error: type[Exception] = ValueError) -> torch.device:
    """The torch device for ``want`` ("auto", "cpu", "cuda", "cuda:N"); under DDP on CUDA, the GPU
    LOCAL_RANK names. ``error`` is raised (naming ``train.device``) when CUDA is asked for but absent."""
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    if want.startswith("cuda"):
        if not torch.cuda.is_available():
            raise error("train.device is cuda but no CUDA device is available; use device=cpu")
        if world > 1:
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return torch.device("cuda", local)
    return torch.device(want)


def barrier(world: int) -> None:
    """Wait for every rank (nothing in a single process)."""
    if world > 1:
        dist.barrier()


def mean_over_ranks(values: list[float], world: int) -> list[float]:
    """Mean over ranks of each of ``values`` (float64 all-reduce; the values themselves when world 1)."""
    t = torch.tensor(values, dtype=torch.float64)
    if world > 1:
        dist.all_reduce(t)
        t /= world
    return [float(v) for v in t]


def wrap_for_ranks(module: nn.Module, device: torch.device, world: int) -> nn.Module:
    """``module`` with synchronised BatchNorm, wrapped in DistributedDataParallel (world > 1).

    Returns ``module`` itself in a single process. On the CPU the BatchNorm layers become
    :class:`DistSyncBatchNorm` (gloo), on CUDA ``nn.SyncBatchNorm``. The caller reaches the inner
    module (with its converted layers) as ``.module`` of the result.
    """
    if world <= 1:
        return module
    synced = (
        convert_sync_batchnorm(module)
        if device.type == "cpu"
        else nn.SyncBatchNorm.convert_sync_batchnorm(module)
    )
    ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(synced, device_ids=ids, broadcast_buffers=False)


class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks whose backward is again the sum over ranks (gradient of a global statistic)."""

    @staticmethod
    def forward(ctx, x):
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.clone()
        dist.all_reduce(g)
        return g


class DistSyncBatchNorm(nn.BatchNorm2d):
    """BatchNorm2d with batch statistics over all ranks; works with gloo on CPU (torch's needs a GPU).

    Training: mean and biased variance from the all-reduced per-channel count, sum and sum of
    squares; running statistics updated with the unbiased variance like nn.BatchNorm2d. Evaluation
    and a single process: plain BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (
            self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
        ):
            return super().forward(x)
        c = x.shape[1]
        xd = x.double()
        n_local = torch.tensor([x.numel() / c], dtype=torch.float64, device=x.device)
        stats = torch.cat([xd.sum(dim=(0, 2, 3)), (xd * xd).sum(dim=(0, 2, 3)), n_local])
        stats = _AllReduceSum.apply(stats)
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * n / (n - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - m).add_(m * mean.to(self.running_mean.dtype))
                self.running_var.mul_(1 - m).add_(m * unbiased.to(self.running_var.dtype))
        inv = torch.rsqrt(var + self.eps)
        y = (xd - mean.view(1, c, 1, 1)) * inv.view(1, c, 1, 1)
        y = y.to(x.dtype)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every nn.BatchNorm2d by DistSyncBatchNorm (same parameters and buffers)."""
    out = module
    if isinstance(module, nn.BatchNorm2d) and not isinstance(module, DistSyncBatchNorm):
        out = DistSyncBatchNorm(
            module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats
        )
        out.load_state_dict(module.state_dict())
    for name, child in module.named_children():
        out.add_module(name, convert_sync_batchnorm(child))
    return out
