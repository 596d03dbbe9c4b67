"""Dynamic convolution (Chen et al., CVPR 2020), used by DeTra's LiDAR backbone (supplementary §A.1).

An ordinary convolution applies the same kernel to every input. A dynamic convolution owns K kernels
W_1 ... W_K (and biases b_1 ... b_K) and mixes them *per sample* with attention weights computed from the input:

    pi(x) = softmax( MLP( GAP(x) ) / tau )            # (K,), sums to 1; GAP = global average pooling
    W~(x) = sum_k pi_k(x) W_k,   b~(x) = sum_k pi_k(x) b_k
    y     = W~(x) * x + b~(x)                          # one convolution with the sample's own kernel

Because the kernels are mixed *before* convolving, the cost is one convolution per sample, not K. We run all B
samples at once as a grouped convolution: the batch is folded into channels, (1, B * C_in, H, W), and the B
mixed kernels are stacked into (B * C_out, C_in, k, k) with `groups=B`, so group b only sees sample b.

Differences from the paper / Chen et al.
* Chen et al. anneal the temperature tau from 30 to 1 over the first epochs; here tau is a fixed constructor
  argument (`LidarEncoderConfig.dynamic_temperature`) that a training loop may change through the
  `temperature` attribute.
* The attention MLP is GAP -> Linear(C_in, C_in / reduction) -> ReLU -> Linear(-> K), as in Chen et al.;
  the hidden width is at least 4.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class DynamicConv2d(nn.Module):
    """A k x k convolution whose kernel is a per-sample softmax mixture of K kernels.

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size: k (square kernel); padding is k // 2 ("same" size for stride 1).
        stride: convolution stride.
        num_kernels: K. With K = 1 this is exactly an ordinary `nn.Conv2d` (the softmax weight is 1).
        reduction: width reduction of the attention MLP's hidden layer.
        temperature: tau of the softmax; larger tau gives more uniform mixing weights.
        bias: whether each kernel has a bias (False when a batch norm follows).

    Input (B, C_in, H, W) -> output (B, C_out, H', W'). The last mixing weights are kept in
    `self.last_attention` (B, K), detached, for inspection (notebook 01).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 num_kernels: int = 4, reduction: int = 4, temperature: float = 1.0, bias: bool = False) -> None:
        super().__init__()
        if num_kernels < 1:
            raise ValueError(f"DynamicConv2d: num_kernels must be >= 1, got {num_kernels}")
        if temperature <= 0:
            raise ValueError(f"DynamicConv2d: temperature must be > 0, got {temperature}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.padding = kernel_size, stride, kernel_size // 2
        self.num_kernels = num_kernels
        self.temperature = float(temperature)
        # K independent kernels, each initialised like an nn.Conv2d kernel.
        self.weight = nn.Parameter(torch.empty(num_kernels, out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(num_kernels, out_channels)) if bias else None
        for k in range(num_kernels):
            nn.init.kaiming_uniform_(self.weight[k], a=math.sqrt(5))
        hidden = max(4, in_channels // reduction)
        self.attention = nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(inplace=True),
                                       nn.Linear(hidden, num_kernels))
        self.last_attention: torch.Tensor | None = None

    def mixing_weights(self, x: torch.Tensor) -> torch.Tensor:
        """pi(x): softmax(MLP(GAP(x)) / tau), shape (B, K); rows sum to 1."""
        pooled = x.mean(dim=(2, 3))                                            # (B, C_in)
        return torch.softmax(self.attention(pooled) / self.temperature, dim=-1)  # (B, K)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"DynamicConv2d: expected (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        B, C, H, W = x.shape
        pi = self.mixing_weights(x)                                            # (B, K)
        self.last_attention = pi.detach()
        # 1) mix the K kernels per sample: (B, K) x (K, C_out, C_in, k, k) -> (B, C_out, C_in, k, k)
        weight = torch.einsum("bk,koihw->boihw", pi, self.weight)
        weight = weight.reshape(B * self.out_channels, C, self.kernel_size, self.kernel_size)
        bias = (pi @ self.bias).reshape(B * self.out_channels) if self.bias is not None else None  # (B*C_out,)
        # 2) one grouped convolution: group b convolves sample b with its own kernel
        y = F.conv2d(x.reshape(1, B * C, H, W), weight, bias, stride=self.stride, padding=self.padding,
                     groups=B)                                                 # (1, B*C_out, H', W')
        return y.reshape(B, self.out_channels, y.shape[-2], y.shape[-1])       # (B, C_out, H', W')

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"K={self.num_kernels}, temperature={self.temperature}")
