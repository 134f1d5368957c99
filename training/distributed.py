"""Data-parallel training with torch.distributed, for `torchrun --nproc_per_node N -m training.train`.

torchrun sets RANK / WORLD_SIZE / LOCAL_RANK; without them (a plain `python -m training.train`)
everything here is a one-process no-op. Backend gloo on CPU, NCCL on CUDA.

One global batch of B samples is split over the W ranks: rank r takes its rows r, r + W, ...
(DistributedSampler's interleaving), each rank's loss is its share of the global batch's loss,
and the gradients are summed over the ranks (one all-reduce of a flat buffer per step). Batch
norm statistics are those of the global batch (DistBatchNorm) and dropout masks are drawn for
the global batch (RankDropout), so W processes at global batch B give the weights of one
process at batch B (training/tests/test_distributed.py).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler


@dataclass
class Dist:
    """This process's place: rank, world size, device; `main` is the rank that writes."""
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def setup(device: str = "auto") -> Dist:
    """Join the process group torchrun describes (or none): device "cpu", "cuda" or
    "auto" (CUDA where present); NCCL on CUDA, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device is available")
        torch.cuda.set_device(local % torch.cuda.device_count())
        dev = torch.device("cuda", torch.cuda.current_device())
    else:
        dev = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
    return Dist(rank, world, dev)


def teardown(d: Dist) -> None:
    if d.active and dist.is_initialized():
        dist.destroy_process_group()


class _Indices(torch.utils.data.Dataset):
    """The sample indices 0..n-1, a dataset for the sampler (the clouds stay in memory)."""

    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> int:
        return i


def epoch_order(n: int, seed: int, epoch: int, d: Dist) -> tuple[list[int], list[int]]:
    """(the global order of this epoch, this rank's share of it): DistributedSampler with the
    run's seed, so rank r's k-th batch of B / W is rows r::W of the k-th global batch of B."""
    def order(replicas: int, rank: int) -> list[int]:
        s = DistributedSampler(_Indices(n), num_replicas=replicas, rank=rank, shuffle=True, seed=seed)
        s.set_epoch(epoch)
        return list(s)

    full = order(1, 0)
    return full, (order(d.world, d.rank) if d.active else full)


class DistBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm over the global batch: the per-channel sums of every rank all-reduced (with
    autograd), then normalised as one batch; the same parameters and buffers as nn.BatchNorm*d
    (checkpoints and export unchanged). Eval, or one process, is nn.BatchNorm's own forward."""

    def _check_input_dim(self, x):
        if x.dim() < 2:
            raise ValueError(f"expected at least 2-D input, got {x.dim()}-D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        dims = [0] + list(range(2, x.dim()))
        x64 = x.double()  # float64 sums: E[x^2] - E[x]^2 without the float32 cancellation
        count = x64.new_tensor([x.numel() // c])
        stats = all_reduce(torch.cat([x64.sum(dims), (x64 * x64).sum(dims), count]))
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c:2 * c] / n - mean * mean).clamp(min=0.0)
        shape = [1, c] + [1] * (x.dim() - 2)
        y = (x - mean.to(x.dtype).view(shape)) * torch.rsqrt(var.to(x.dtype).view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(m * mean.to(x.dtype))
                self.running_var.mul_(1 - m).add_(m * (var * n / (n - 1).clamp(min=1)).to(x.dtype))
        return y


class RankDropout(nn.Module):
    """Dropout whose mask is drawn for the global batch (B_local x W rows, the same draws on
    every rank) and cut to this rank's rows r::W: W ranks drop what one process drops."""

    def __init__(self, p: float, rank: int = 0, world: int = 1):
        super().__init__()
        self.p, self.rank, self.world = float(p), rank, world

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        full = torch.empty((x.shape[0] * self.world, *x.shape[1:]), device="cpu").bernoulli_(1.0 - self.p)
        return x * full[self.rank::self.world].to(x.device) / (1.0 - self.p)


def prepare_model(model: nn.Module, d: Dist) -> nn.Module:
    """The model for (data-parallel) training: its batch norms computed over the global batch,
    its dropouts drawn for it, moved to the device, rank 0's weights on every rank. The
    state_dict keys stay those of the model as built (checkpoints load into build_model)."""
    _swap_layers(model, d)
    model.to(d.device)
    if d.active:
        for t in list(model.parameters()) + list(model.buffers()):
            dist.broadcast(t.data, src=0)
    return model


def _swap_layers(module: nn.Module, d: Dist) -> None:
    for name, child in list(module.named_children()):
        if isinstance(child, nn.modules.batchnorm._BatchNorm) and d.active:
            bn = DistBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                               child.track_running_stats)
            bn.load_state_dict(child.state_dict())
            setattr(module, name, bn)
        elif isinstance(child, nn.Dropout):
            setattr(module, name, RankDropout(child.p, d.rank, d.world))
        else:
            _swap_layers(child, d)


def sum_gradients(model: nn.Module, d: Dist, flag: float = 0.0) -> bool:
    """Sum every parameter's gradient over the ranks (one all-reduce of a flat buffer), with
    rank 0's `flag` (out of time) carried in the same call; returns whether it was set."""
    if not d.active:
        return bool(flag)
    params = [p for p in model.parameters() if p.requires_grad]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads]
                     + [torch.tensor([flag if d.main else 0.0], dtype=grads[0].dtype, device=grads[0].device)])
    dist.all_reduce(flat)
    k = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = flat[k:k + n].view_as(g).clone()
        k += n
    return bool(flat[-1].item() > 0)


def all_sum(values: dict[str, float], d: Dist) -> dict[str, float]:
    """The sums of a few logged numbers over the ranks (every rank gets them)."""
    if not d.active or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64,
                     device=d.device if d.device.type == "cuda" else "cpu")
    dist.all_reduce(t)
    return dict(zip(keys, t.tolist()))


def barrier(d: Dist) -> None:
    if d.active:
        dist.barrier()


def broadcast_flag(flag: bool, d: Dist) -> bool:
    """Rank 0's decision, on every rank."""
    if not d.active:
        return flag
    t = torch.tensor([1.0 if (flag and d.main) else 0.0], device=d.device if d.device.type == "cuda" else "cpu")
    dist.all_reduce(t)
    return bool(t.item() > 0)
