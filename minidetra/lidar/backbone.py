"""The LiDAR backbone: a 2D ResNet on the BEV grid (paper §3.1, supplementary §A.1 "Backbone").

    BEV grid (B, C, L, W)
      -> stem: 3 x [conv 3x3 + BN + ReLU], the first with stride 2           -> (B, C, L/2,  W/2)
      -> 10 residual layers; layers 0, 2, 4 downsample by 2 (stride 2):
           layer 0 -> L/4, layer 1 -> L/4 (kept), layer 2 -> L/8, layer 3 -> L/8 (kept),
           layer 4 -> L/16, layers 5..9 -> L/16 (layer 9 kept)
      -> [f4 (B, C, L/4, W/4), f8 (B, C, L/8, W/8), f16 (B, C, L/16, W/16)]

Each residual layer is, in the paper's words, "dynamic convolution, batch-normalization, ReLU, dynamic
convolution, batch-normalization, squeeze-and-excitation, and dropout":

    y = Dropout( SE( BN( DynConv( ReLU( BN( DynConv(x) ) ) ) ) ) )
    out = ReLU( y + shortcut(x) )      # shortcut = identity, or 1x1 conv (stride 2) + BN when downsampling

Squeeze-and-excitation (Hu et al. 2018) rescales each channel by a gate in (0, 1) computed from the whole map:
s = sigmoid(W_2 ReLU(W_1 GAP(x))), out = s * x.

Differences from the paper (it leaves these open): the width stays C in every layer (the paper's shapes say
(C, L/4, W/4) ... (C, L/16, W/16)); a ReLU follows the residual sum, as in ResNet; the shortcut of a
downsampling layer is a 1x1 stride-2 convolution + BN (ResNet's "projection shortcut").
"""
from __future__ import annotations

import torch
from torch import nn

from minidetra.lidar.dynamic_conv import DynamicConv2d

DOWNSAMPLE_LAYERS = (0, 2, 4)     # residual layers with stride 2 (supplementary §A.1)
OUTPUT_LAYERS = (1, 3, 9)         # their outputs are the L/4, L/8, L/16 maps


class SqueezeExcitation(nn.Module):
    """Channel gates s = sigmoid(W2 ReLU(W1 GAP(x))) in (0, 1); (B, C, H, W) -> (B, C, H, W).

    The last gates are kept in `self.last_gates` (B, C), detached, for inspection (notebook 01).
    """

    def __init__(self, channels: int, reduction: int = 4) -> None:
        super().__init__()
        hidden = max(4, channels // reduction)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)
        self.last_gates: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gates = torch.sigmoid(self.fc2(torch.relu(self.fc1(x.mean(dim=(2, 3))))))  # (B, C)
        self.last_gates = gates.detach()
        return x * gates[:, :, None, None]                                       # (B, C, H, W)


class ResidualLayer(nn.Module):
    """DynConv-BN-ReLU-DynConv-BN-SE-Dropout with a residual connection; stride 2 halves H and W."""

    def __init__(self, channels: int, stride: int, num_kernels: int, reduction: int, se_reduction: int,
                 temperature: float, dropout: float) -> None:
        super().__init__()
        self.conv1 = DynamicConv2d(channels, channels, 3, stride, num_kernels, reduction, temperature)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = DynamicConv2d(channels, channels, 3, 1, num_kernels, reduction, temperature)
        self.bn2 = nn.BatchNorm2d(channels)
        self.se = SqueezeExcitation(channels, se_reduction)
        self.dropout = nn.Dropout(dropout)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1:
            self.shortcut = nn.Sequential(nn.Conv2d(channels, channels, 1, stride, bias=False),
                                          nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))                # (B, C, H', W')
        y = self.dropout(self.se(self.bn2(self.conv2(y))))     # (B, C, H', W')
        return torch.relu(y + self.shortcut(x))                # (B, C, H', W')


class LidarBackbone(nn.Module):
    """BEV grid (B, C, L, W) -> [f4, f8, f16] with shapes (B, C, L/s, W/s), s = 4, 8, 16.

    L and W must be divisible by 16.
    """

    def __init__(self, channels: int, num_layers: int = 10, num_kernels: int = 4, reduction: int = 4,
                 se_reduction: int = 4, temperature: float = 1.0, dropout: float = 0.1) -> None:
        super().__init__()
        if num_layers <= max(OUTPUT_LAYERS):
            raise ValueError(f"LidarBackbone: need more than {max(OUTPUT_LAYERS)} residual layers, got {num_layers}")
        layers: list[nn.Module] = []
        for i in range(3):   # the stem: three conv + BN + ReLU, the first with stride 2
            layers += [nn.Conv2d(channels, channels, 3, 2 if i == 0 else 1, 1, bias=False),
                       nn.BatchNorm2d(channels), nn.ReLU(inplace=True)]
        self.stem = nn.Sequential(*layers)
        self.layers = nn.ModuleList(
            ResidualLayer(channels, 2 if i in DOWNSAMPLE_LAYERS else 1, num_kernels, reduction, se_reduction,
                          temperature, dropout)
            for i in range(num_layers))

    def forward(self, bev: torch.Tensor) -> list[torch.Tensor]:
        if bev.dim() != 4 or bev.shape[-1] % 16 or bev.shape[-2] % 16:
            raise ValueError(f"LidarBackbone: expected (B, C, L, W) with L, W divisible by 16, got {tuple(bev.shape)}")
        x = self.stem(bev)                                     # (B, C, L/2, W/2)
        outputs = []
        for i, layer in enumerate(self.layers):
            x = layer(x)                                       # (B, C, L/s, W/s)
            if i in OUTPUT_LAYERS:
                outputs.append(x)
        return outputs                                         # [f4, f8, f16]
