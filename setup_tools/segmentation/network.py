"""The pin/body network: a light DGCNN (EdgeConv on a fixed xyz neighbour graph + PointNet-style head).

The only module besides ``train`` that imports torch.  Inputs (see ``sampling``):
``features`` (B, N, 6) float32 (network-frame xyz and unit normal) and
``neighbours`` (B, N, k) int64 (each point's k nearest points in xyz, itself
first, computed outside the net: the dense N x N distances of the original
DGCNN cost ~20x on a CPU).  Output: (B, N, 2) logits (body, pin).
Tensors stay channels-last (B, N, C): the gather then needs no transposes.
"""

from __future__ import annotations

import torch
from torch import nn


def _gather(x: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), neighbours (B, N, k) -> neighbour features (B, N, k, C)."""
    b, n, c = x.shape
    offset = (torch.arange(b, device=x.device) * n).view(b, 1, 1)
    return nn.functional.embedding(neighbours + offset, x.reshape(b * n, c))


class _PointNorm(nn.Module):
    """BatchNorm over the channels of (B, N, C)."""

    def __init__(self, c: int):
        super().__init__()
        self.norm = nn.BatchNorm1d(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return self.norm(x.reshape(b * n, c)).view(b, n, c)


def _pointwise(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out, bias=False), _PointNorm(c_out), nn.LeakyReLU(0.2))


class EdgeConv(nn.Module):
    """max_j h(x_i, x_j - x_i) over the k neighbours, h = a linear map of the edge feature.

    W [x_i; x_j - x_i] = (W_a - W_b) x_i + W_b x_j, and the max over j commutes with the
    per-point term, so the edge step is one gather and a max of W_b x_j: no (B, N, k, 2C)
    edge tensor is multiplied.  Normalisation and LeakyReLU follow the max.
    """

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.centre = nn.Linear(c_in, c_out, bias=False)
        self.neighbour = nn.Linear(c_in, c_out, bias=False)
        self.norm = _PointNorm(c_out)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        nb = self.neighbour(x)
        edge = self.centre(x) - nb + _gather(nb, neighbours).amax(dim=2)
        return self.act(self.norm(edge))


class PinSegmenter(nn.Module):
    """EdgeConv layers on the fixed graph, a max-pooled global feature, a per-point segmentation head."""

    def __init__(self, *, width: int = 64, layers: int = 4, global_width: int = 256, in_channels: int = 6):
        super().__init__()
        self.edge = nn.ModuleList([EdgeConv(in_channels if i == 0 else width, width) for i in range(layers)])
        self.embed = _pointwise(layers * width, global_width)
        self.head = nn.Sequential(
            _pointwise(layers * width + global_width, 128), nn.Dropout(0.3), _pointwise(128, 64), nn.Linear(64, 2)
        )

    def forward(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        x, local = features, []
        for layer in self.edge:
            x = layer(x, neighbours)
            local.append(x)
        local = torch.cat(local, dim=2)
        glob = self.embed(local).amax(dim=1, keepdim=True).expand(-1, local.shape[1], -1)
        return self.head(torch.cat([local, glob], dim=2))
