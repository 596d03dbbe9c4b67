"""Data-parallel training with `torch.distributed`: W processes ("ranks"), each with a copy of the model and its
share of every batch, through PyTorch's `DistributedDataParallel` (DDP). Everything distributed lives here; the
training step of `minidetra.train` is the single-process step, and its calls into this module (`whole_batch` in the
step; `data_parallel`, `share`, `any` and `from_main` around it) do nothing in one process.

    torchrun --nproc_per_node 2 -m minidetra train --config tiny --out RUN_DIR          # 2 ranks on this machine
    torchrun --nnodes 2 --node_rank K --nproc_per_node 4 --master_addr HOST --master_port 29500 \\
             -m minidetra train --config paper --device cuda --out RUN_DIR               # 2 machines x 4 GPUs

`torchrun` starts the ranks and sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT, which
`process_group` reads (backend gloo on the CPU, nccl on CUDA; rank r uses GPU LOCAL_RANK of its machine).

One step with W ranks, and why it equals one process that trains on the same global batch of B scenes:

1. `batch_indices(step)` gives the global batch, as in one process; rank r takes positions r B/W .. (r+1) B/W - 1
   (`Ranks.share`), each scene augmented with the seed of its position in the global batch.
2. Forward of its B/W scenes. BatchNorm uses the statistics of the global batch (`sync_batchnorm`): a plain
   BatchNorm would normalise by the statistics of B/W scenes, and the ranks' weights would drift apart.
3. `Ranks.whole_batch`: every rank gathers the outputs of all ranks (differentiably) and their targets, and computes
   the loss of the whole global batch. The losses divide by counts over the batch (matched boxes, positive pixels,
   valid waypoints), so the mean of W per-rank losses would not be the loss of the batch. Each rank holds the same
   loss terms: a non-finite term stops every rank at the same step, and rank 0 logs the global batch's terms.
4. Backward: the gather's gradient adds up every rank's gradient for this rank's slice (W times the slice's share of
   the loss); DDP averages the parameter gradients over the W ranks: together, the gradient of the batch's loss.
5. Gradient clipping and AdamW see identical gradients on every rank, so the weights stay identical.

Two details keep the ranks in step. The ranks' graphs may differ: a batch without left/right-neighbour lanes makes
the map encoder skip those edge types' MLPs. DDP therefore runs with ``find_unused_parameters=True``; without it, the
rank that skipped them would wait for their gradients while its peers went on (a collective mismatch: gloo says
"Received data size doesn't match expected size"); with it, such a parameter gets a zero gradient from that rank and
the others' gradients, as one process computes it. And the collectives inside the backward pass (the gather's and
BatchNorm's) run on a process group of their own (`Ranks.group`), apart from the gradient buckets that DDP sends
asynchronously on the default group, at moments that depend on each rank's graph.

Only rank 0 writes into RUN_DIR (log, checkpoints, config) and shows the progress bar; on `--resume` it reads
last.pt and sends it to the other ranks (`Ranks.from_main`), so machines need not share a filesystem (each needs its
copy of the data folder). `--batch-size` must be a multiple of W.

Differences from one process: the sums are taken in another order, so a W-rank step equals the one-process step to
float tolerance, not bit for bit (tests/test_distributed.py), and over many steps the runs drift apart as runs at two
thread counts do (NMS and matching are discrete choices that turn tiny differences into other boxes). Each rank
draws its own dropout masks (`minidetra.train` reseeds per step and rank), so with dropout > 0 the runs differ as
two seeds do. Every rank computes the loss, matching included, of the whole global batch: the price of exactness,
small next to the forward pass.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
from torch import nn

from minidetra.errors import UsageError

LOSS_TARGETS = ("boxes", "boxes_valid", "futures", "future_valid")   # the batch keys `total_loss` reads


@dataclass(frozen=True)
class Ranks:
    """This process's place among the W ranks (one process: rank 0 of 1, and every method is the identity)."""
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    group: Any = None              # the process group of the collectives inside the backward pass (module docstring)

    @property
    def main(self) -> bool:
        """Rank 0: the one that logs, shows the bar and writes the run folder."""
        return self.rank == 0

    def share(self, indices: list[int]) -> tuple[list[int], int]:
        """This rank's scenes of a global batch, and the position of the first in the global batch."""
        per = len(indices) // self.world
        return indices[self.rank * per:(self.rank + 1) * per], self.rank * per

    def whole_batch(self, outputs: dict, batch: dict) -> tuple[dict, dict]:
        """The outputs and targets (`LOSS_TARGETS`) of every rank, concatenated in rank order along the batch axis:
        what one process would hold for the global batch (targets padded to the longest object axis)."""
        if self.world == 1:
            return outputs, batch
        return _gather_tree(outputs, self.group), {key: _gather_padded(batch[key]) for key in LOSS_TARGETS}

    def any(self, flag: bool) -> bool:
        """Whether `flag` is true on any rank (e.g. a stop request that reached one rank only)."""
        if self.world == 1:
            return flag
        value = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def from_main(self, fn: Callable[[], Any]) -> Any:
        """Run `fn` on rank 0 only and hand its result to every rank; an error it raises is raised on every rank."""
        if self.world == 1:
            return fn()
        payload: list[Any] = [None]
        if self.main:
            try:
                payload = [("ok", fn())]
            except Exception as err:                     # noqa: BLE001 -- every rank must hear of it, then raise it
                payload = [("error", err)]
        dist.broadcast_object_list(payload, src=0)
        kind, value = payload[0]
        if kind == "error":
            raise value
        return value


def rank_from_environment() -> int:
    """The rank that `torchrun` gave this process (0 outside torchrun)."""
    return int(os.environ.get("RANK", "0"))


@contextlib.contextmanager
def process_group(device: torch.device) -> Iterator[Ranks]:
    """Join the ranks that `torchrun` started (environment WORLD_SIZE > 1), or stay alone (`Ranks()` on `device`).
    The group is left on exit if this call joined it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        yield Ranks(device=device)
        return
    if device.type not in ("cpu", "cuda"):
        raise UsageError(f"--device {device.type}: torch.distributed runs on cpu (gloo) or cuda (nccl) only")
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise UsageError(f"rank {rank}: LOCAL_RANK {local} but this machine has {torch.cuda.device_count()} "
                             f"GPU(s); start at most that many processes per machine (--nproc_per_node)")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    joined = not dist.is_initialized()
    backend = "nccl" if device.type == "cuda" else "gloo"
    if joined:
        dist.init_process_group(backend)
    try:
        yield Ranks(rank, world, device, dist.new_group(backend=backend))
    finally:
        if joined:
            dist.destroy_process_group()


def data_parallel(model: nn.Module, ranks: Ranks) -> tuple[nn.Module, nn.Module]:
    """(model, the module the training step calls). One process: the model twice. W ranks: the model with global-batch
    BatchNorm (same state keys, so its checkpoints load anywhere) and the DDP wrapper around it, on the rank's device.
    Build the optimizer afterwards: the BatchNorm layers are new modules."""
    if ranks.world == 1:
        return model, model
    model = sync_batchnorm(model, ranks.device, ranks.group).to(ranks.device)
    # forward_sync_buffers=False: the buffers (global-batch BatchNorm statistics, fixed centroids) agree on every
    # rank by construction, so they are not sent from rank 0 before every forward pass (only once, here);
    # find_unused_parameters: see the module docstring
    wrapped = nn.parallel.DistributedDataParallel(
        model, device_ids=[ranks.device.index] if ranks.device.type == "cuda" else None, forward_sync_buffers=False,
        find_unused_parameters=True)
    return model, wrapped


def sync_batchnorm(model: nn.Module, device: torch.device, group: Any = None) -> nn.Module:
    """Every BatchNorm2d of `model` normalised by the statistics of the global batch, its collectives on `group`:
    torch's `SyncBatchNorm` on CUDA; `GlobalBatchNorm2d` elsewhere (torch's refuses CPU tensors)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model, process_group=group)
    for name, child in model.named_children():
        if type(child) is nn.BatchNorm2d:
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats, group=group)
            new.load_state_dict(child.state_dict())
            setattr(model, name, new)
        else:
            sync_batchnorm(child, device, group)
    return model


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """`nn.BatchNorm2d` whose training statistics are those of the global batch: each rank's per-channel sums are
    added up over the ranks (`_SumOverRanks`, differentiable), so W ranks of B/W scenes normalise, learn and update
    their running statistics as one process with B scenes. Outside training, or in one process, it is BatchNorm2d.
    `group`: the process group of its collectives (None: the default group)."""

    def __init__(self, *args: Any, group: Any = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.group = group

    def forward(self, x: torch.Tensor) -> torch.Tensor:                            # x (B/W, C, H, W)
        if not (self.training and dist.is_initialized() and dist.get_world_size(self.group) > 1):
            return super().forward(x)
        n = x.numel() // x.shape[1] * dist.get_world_size(self.group)              # values per channel, all ranks
        xf = x.float()                                                              # statistics in fp32
        mean = _SumOverRanks.apply(xf.sum((0, 2, 3)), self.group) / n               # (C,)
        centred = xf - mean[None, :, None, None]                                    # (B/W, C, H, W)
        var = _SumOverRanks.apply((centred * centred).sum((0, 2, 3)), self.group) / n   # (C,) biased, as BN
        y = centred * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(m * mean)
                self.running_var.mul_(1 - m).add_(m * var * n / (n - 1))            # unbiased, as BatchNorm
        return y.to(x.dtype)


class _SumOverRanks(torch.autograd.Function):
    """all_reduce(SUM) with its gradient: every rank's result is the sum over ranks, so the gradient of a rank's
    input is the sum over ranks of the gradients of their results."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, group: Any) -> torch.Tensor:
        ctx.group = group
        x = x.clone()
        dist.all_reduce(x, group=group)
        return x

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        grad = grad.clone()
        dist.all_reduce(grad, group=ctx.group)
        return grad, None


class _GatherBatch(torch.autograd.Function):
    """all_gather along the batch axis (B/W, ...) -> (B, ...), rank order. Its gradient for this rank's slice is the
    sum over ranks of their gradients for that slice (every rank's loss reads every rank's outputs)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, group: Any) -> torch.Tensor:
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size(group))]
        dist.all_gather(parts, x.contiguous(), group=group)
        ctx.rows, ctx.group = x.shape[0], group
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        grad = grad.contiguous()
        dist.all_reduce(grad, group=ctx.group)
        rank = dist.get_rank(ctx.group)
        return grad[rank * ctx.rows:(rank + 1) * ctx.rows], None


def _gather_tree(tree: Any, group: Any) -> Any:
    """`_GatherBatch` on every tensor of a (nested) dict / list of the model's outputs; None stays None."""
    if torch.is_tensor(tree):
        return _GatherBatch.apply(tree, group)
    if isinstance(tree, dict):
        return {key: _gather_tree(value, group) for key, value in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(_gather_tree(value, group) for value in tree)
    return tree


def _gather_padded(x: torch.Tensor) -> torch.Tensor:
    """Targets (B/W, M_r, ...) of every rank -> (B, max_r M_r, ...), padded with zeros (False for masks), as
    `collate_scenes` pads the objects of one batch. No gradient (targets have none)."""
    size = torch.tensor([x.shape[1]], device=x.device)
    dist.all_reduce(size, op=dist.ReduceOp.MAX)
    pad = x.new_zeros((x.shape[0], int(size.item()) - x.shape[1], *x.shape[2:]))
    x = torch.cat([x, pad], dim=1).contiguous()
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x)
    return torch.cat(parts)
