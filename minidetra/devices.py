"""Where the numbers are computed: the device (CPU, a CUDA GPU, Apple's MPS) and the precision (fp32 or bf16).

    --device {auto,cpu,cuda,mps}    auto: cuda when present, else mps, else cpu. Default cpu: every shipped result
                                    (checkpoint, logs, evaluations) was made there, and stays reproducible.
    --precision {fp32,bf16}         bf16: mixed precision with `torch.autocast` (CPU and CUDA).

The model's code knows nothing of either: `train`, `evaluate` and `bench` move the model (`model.to(device)`) and
each batch (`to_device`) once, and every tensor the model makes inside its forward is made on the device of its
inputs (`x.new_zeros`, `device=x.device`). What stays on the CPU, on purpose: scene loading, lane graphs and
collation (numpy, in the data path), the Hungarian assignment (`scipy.optimize.linear_sum_assignment` in
`minidetra.losses.matcher`, on a float64 copy of each cost matrix), the greedy pass of rotated NMS
(`minidetra.geometry.rotated_nms`, a Python loop over a boolean overlap matrix) and every metric (numpy, after
`minidetra.metrics.evaluate.predictions_from_output`). Each of those copies a small matrix to the CPU once per
scene: they are inherently sequential, and small next to the convolutions and attention that stay on the device.

bf16 (`autocast`): matrix products and convolutions run in bfloat16 (8 bits of mantissa, fp32's exponent range, so
no loss scaling is needed, unlike fp16 -- which is why fp16 is not offered); the weights, the optimiser and the
gradients stay fp32. Three places are kept in fp32 explicitly, because bf16 steps there are larger than what the
model learns:

1. **Boxes and poses** (`autocast_forward`): the header's outputs are cast to fp32 as they leave it, so box decoding,
   rotated NMS (its IoU clips polygons) and every pose after it are fp32 -- each refinement block adds its bf16
   residual to an fp32 pose, which keeps it fp32. bf16 spaces the numbers between 16 and 32 m 0.125 m apart:
   rounding moves a coordinate by up to 6 cm (a 2 m wide car shifted sideways by 6 cm loses 6 % of its IoU), and
   every block would round again.
2. **The loss** (`as_fp32` + outside `autocast`, in `minidetra.train`): matching costs, rotated IoU / gIoU (polygon
   clipping: differences of nearly equal products), the focal loss and the Laplacian NLL (log sigma + |e| / sigma:
   small scales divide) are computed on fp32 copies of the outputs, with autocast off.
3. **Metrics**: `minidetra.evaluate` casts the outputs to fp32 before they become numpy arrays (numpy has no
   bf16, and AP and the forecasting errors compare distances to thresholds in metres).

Differences from the paper: the paper says nothing about precision or devices (it trains on GPUs).
"""
from __future__ import annotations

import argparse
import contextlib
from typing import Any, Iterator

import torch
from torch import nn

from minidetra.config import PRECISIONS
from minidetra.errors import UsageError

DEVICES = ("auto", "cpu", "cuda", "mps")


def resolve_device(name: str) -> torch.device:
    """The torch device of a `--device` choice; a device this machine lacks is a one-line `UsageError`."""
    if name not in DEVICES:
        raise UsageError(f"--device must be one of {', '.join(DEVICES)}, not {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "mps" if _mps_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: this machine has no CUDA device that torch can use "
                         f"(torch {torch.__version__}); use --device cpu")
    if name == "mps" and not _mps_available():
        raise UsageError("--device mps: Apple's MPS backend is not available here; use --device cpu")
    return torch.device(name)


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return mps is not None and mps.is_available()


def check_precision(precision: str, device: torch.device) -> None:
    """A one-line `UsageError` for a precision the device cannot run."""
    if precision not in PRECISIONS:
        raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise UsageError("--precision bf16: this GPU has no bfloat16 support (it needs compute capability >= 8.0, "
                         "e.g. an A100); use --precision fp32")


@contextlib.contextmanager
def autocast_forward(model: nn.Module, device: torch.device, precision: str) -> Iterator[None]:
    """The context of `model`'s forward pass (a `DeTra`, or the model inside a DDP wrapper). fp32: nothing at all, so
    the default path is the code without this module. bf16: `torch.autocast`, with the boxes and poses kept fp32
    (module docstring, item 1) by a forward hook on `model.header` that casts its heatmap and box parameters to
    fp32; the hook is removed on exit."""
    if precision == "fp32":
        yield
        return
    hook = model.header.register_forward_hook(lambda _module, _inputs, outputs: as_fp32(outputs))
    try:
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            yield
    finally:
        hook.remove()


def as_fp32(tree: Any) -> Any:
    """`tree` (tensors in dicts, lists, tuples) with every floating tensor in fp32 (differentiable; an fp32 tensor
    is returned as it is)."""
    if torch.is_tensor(tree):
        return tree.float() if tree.is_floating_point() else tree
    if isinstance(tree, dict):
        return {k: as_fp32(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(as_fp32(v) for v in tree)
    return tree


def to_device(tree: Any, device: torch.device) -> Any:
    """`tree` (a collated batch: tensors in dicts and lists, plus strings) with every tensor on `device`. On the CPU
    it is returned as it is."""
    if device.type == "cpu":
        return tree
    if torch.is_tensor(tree):
        return tree.to(device, non_blocking=True)
    if isinstance(tree, dict):
        return {k: to_device(v, device) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_device(v, device) for v in tree)
    return tree


def add_device_options(parser: argparse.ArgumentParser, precision_default: str | None = "fp32") -> None:
    """`--device` and `--precision` for a command. precision_default None: the option defaults to None, which means
    "as the config says" (`train`, whose config carries the precision)."""
    parser.add_argument("--device", choices=DEVICES, default="cpu",
                        help="where to compute: auto (cuda, else mps, else cpu), cpu (default), cuda, mps")
    parser.add_argument("--precision", choices=PRECISIONS, default=precision_default,
                        help="fp32, or bf16 mixed precision (autocast; boxes, losses and metrics stay fp32)"
                             + (f" (default {precision_default})" if precision_default else
                                " (default: the config's, fp32 for the presets)"))
