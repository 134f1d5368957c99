"""PointNet-style point baseline with SMA-Net's multi-task head (the paper's "†" models).

points (B, N, 3) (canonical, scaled by the largest extent: addon.preprocess.preprocess_points),
size (B, 7) -> logits (B, n_classes), params (B, P_total).
"""
from __future__ import annotations

import torch
from torch import nn

from .model import MultiTaskHead


class PointNetBaseline(nn.Module):
    def __init__(self, n_classes: int, groups, p_total: int, widths=(64, 128, 256), feat_dim: int = 256):
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for w in widths:
            layers += [nn.Conv1d(cin, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            cin = w
        self.shared = nn.Sequential(*layers)
        self.merge = nn.Sequential(nn.Linear(cin + 7, feat_dim), nn.BatchNorm1d(feat_dim), nn.ReLU(inplace=True))
        self.head = MultiTaskHead(feat_dim, n_classes, groups, p_total)

    def forward(self, points: torch.Tensor, size: torch.Tensor):
        f = self.shared(points.transpose(1, 2)).amax(dim=2)
        return self.head(self.merge(torch.cat([f, size], dim=1)))
