"""SMA-Net (Hu, Polette, Pernot 2022) in PyTorch, with dense 3D convolutions.

Parts, as in the paper (../shared/paper/NOTES.md, Sect. 3.2-3.5):
  UNet3D           U-Net-like 3D CNN with skip connections, keeps N_l = 3 levels
  SpatialAttention per level: Cat(maxpool_c, avgpool_c) -> Conv -> IN -> ReLU -> Conv -> sigmoid
  DataMerge        global max pool per level, V_c = Cat(V_s M_s, G_r M_r), channel
                   reshape into L tokens of Ct dims, 2 pre-norm transformer blocks,
                   channel attention
  MultiTaskHead    classifier MLP (2 hidden) + one regressor MLP per class group
                   (4 hidden, no batch norm in the last two)

Outputs: logits (B, n_classes), params (B, P_total): every class's parameters,
normalised to [0, 1] by the registry ranges, concatenated in class order.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class UNet3D(nn.Module):
    """Encoder 32->16->8->4, decoder 4->8->16 with skips. Returns the feature maps
    at three resolutions: bottleneck (G/8), decoder G/4 and decoder G/2."""

    def __init__(self, in_ch: int, width: int = 8):
        super().__init__()
        w = width
        self.enc1 = conv_block(in_ch, w)            # G
        self.enc2 = conv_block(w, 2 * w, 2)         # G/2
        self.enc3 = conv_block(2 * w, 4 * w, 2)     # G/4
        self.enc4 = nn.Sequential(conv_block(4 * w, 8 * w, 2), conv_block(8 * w, 8 * w))  # G/8
        self.up3 = nn.ConvTranspose3d(8 * w, 4 * w, 2, stride=2)
        self.dec3 = conv_block(8 * w, 4 * w)        # G/4
        self.up2 = nn.ConvTranspose3d(4 * w, 2 * w, 2, stride=2)
        self.dec2 = conv_block(4 * w, 2 * w)        # G/2
        self.channels = (8 * w, 4 * w, 2 * w)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        e4 = self.enc4(e3)
        d3 = self.dec3(torch.cat([self.up3(e4), e3], dim=1))
        d2 = self.dec2(torch.cat([self.up2(d3), e2], dim=1))
        return [e4, d3, d2]


class SpatialAttention(nn.Module):
    """M = sigmoid(Conv(ReLU(IN(Conv(Cat(max_c F, avg_c F)))))); returns M * F."""

    def __init__(self, hidden: int = 4):
        super().__init__()
        self.conv1 = nn.Conv3d(2, hidden, 3, padding=1)
        self.norm = nn.InstanceNorm3d(hidden, affine=True)
        self.conv2 = nn.Conv3d(hidden, 1, 3, padding=1)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        desc = torch.cat([f.amax(dim=1, keepdim=True), f.mean(dim=1, keepdim=True)], dim=1)
        m = torch.sigmoid(self.conv2(F.relu(self.norm(self.conv1(desc)))))
        return f * m


class SelfAttention(nn.Module):
    """Multi-head self-attention written out (exports to plain ONNX ops; the fused
    nn.MultiheadAttention fast path does not). x (B, L, D) -> (B, L, D)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.hd = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, l, d = x.shape
        q, k, v = self.qkv(x).reshape(b, l, 3, self.heads, self.hd).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-2, -1) * self.hd ** -0.5, dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(b, l, d))


class TransformerBlock(nn.Module):
    """Pre-norm block: x + MHSA(LN(x)); x + FFN(LN(x)), FFN hidden = 4 x dim."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads)
        self.ln2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.ffn(self.ln2(x))


class ChannelAttention(nn.Module):
    """Tokens (B, L, Ct): shared MLP over the max- and avg-pooled (over tokens)
    descriptors, sigmoid, per-channel reweighting; returns (B, L * Ct)."""

    def __init__(self, dim: int, reduction: int = 4):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim // reduction), nn.ReLU(inplace=True),
                                 nn.Linear(dim // reduction, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(self.mlp(t.amax(dim=1)) + self.mlp(t.mean(dim=1)))
        return (t * w.unsqueeze(1)).flatten(1)


class DataMerge(nn.Module):
    """V_s (B, sum C_j) and G_r (B, 7) -> V_t (B, L * Ct)."""

    def __init__(self, vs_dim: int, tokens: int = 8, token_dim: int = 32, heads: int = 4,
                 blocks: int = 2):
        super().__init__()
        self.tokens, self.token_dim = tokens, token_dim
        self.ms = nn.Linear(vs_dim, (tokens - 1) * token_dim)
        self.mr = nn.Linear(7, token_dim)
        self.blocks = nn.Sequential(*[TransformerBlock(token_dim, heads) for _ in range(blocks)])
        self.ca = ChannelAttention(token_dim)
        self.out_dim = tokens * token_dim

    def forward(self, vs: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        vc = torch.cat([self.ms(vs), self.mr(size)], dim=1)
        t = vc.reshape(-1, self.tokens, self.token_dim)
        return self.ca(self.blocks(t))


def mlp(dims: Sequence[int], bn_layers: int) -> nn.Sequential:
    """Linear layers dims[0] -> ... -> dims[-1]; the first `bn_layers` hidden layers
    carry batch norm, the others only ReLU; no activation after the last."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        last = i == len(dims) - 2
        layers.append(nn.Linear(a, b))
        if not last:
            if i < bn_layers:
                layers.append(nn.BatchNorm1d(b))
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class MultiTaskHead(nn.Module):
    """Classifier (2 hidden layers) + one regressor per group (4 hidden layers,
    no BN in the last two). `group_slices[g]` lists the [start, stop) of the
    global params vector each class of group g owns; the regressors' outputs
    are scattered into class order."""

    def __init__(self, in_dim: int, n_classes: int, groups: Sequence[Sequence[tuple[int, int]]],
                 p_total: int, dropout: float = 0.3):
        super().__init__()
        self.classifier = nn.Sequential(nn.Linear(in_dim, 128), nn.BatchNorm1d(128), nn.ReLU(inplace=True),
                                        nn.Dropout(dropout), nn.Linear(128, 64), nn.BatchNorm1d(64),
                                        nn.ReLU(inplace=True), nn.Linear(64, n_classes))
        self.regressors = nn.ModuleList()
        order: list[int] = []
        for slices in groups:
            k = sum(b - a for a, b in slices)
            self.regressors.append(mlp([in_dim, 256, 128, 64, 64, k], bn_layers=2))
            for a, b in slices:
                order.extend(range(a, b))
        if sorted(order) != list(range(p_total)):
            raise ValueError("group slices must cover every parameter exactly once")
        inverse = [0] * p_total
        for pos, idx in enumerate(order):
            inverse[idx] = pos
        self.register_buffer("inverse", torch.tensor(inverse, dtype=torch.long), persistent=False)

    def forward(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.classifier(v)
        grouped = torch.cat([r(v) for r in self.regressors], dim=1)
        return logits, grouped.index_select(1, self.inverse)


class SMANet(nn.Module):
    """voxels (B, C, G, G, G), size (B, 7) -> logits (B, n_classes), params (B, P_total)."""

    def __init__(self, in_ch: int, n_classes: int, groups, p_total: int, width: int = 8,
                 tokens: int = 8, token_dim: int = 32):
        super().__init__()
        self.backbone = UNet3D(in_ch, width)
        self.attention = nn.ModuleList([SpatialAttention() for _ in self.backbone.channels])
        self.merge = DataMerge(sum(self.backbone.channels), tokens, token_dim)
        self.head = MultiTaskHead(self.merge.out_dim, n_classes, groups, p_total)

    def forward(self, voxels: torch.Tensor, size: torch.Tensor):
        feats = self.backbone(voxels)
        vs = torch.cat([sa(f).amax(dim=(2, 3, 4)) for sa, f in zip(self.attention, feats)], dim=1)
        return self.head(self.merge(vs, size))


def size_features(size: torch.Tensor) -> torch.Tensor:
    """G_r is in metres (~0..2.5); used as is (already O(1))."""
    return size


def multitask_loss(logits: torch.Tensor, params: torch.Tensor, target_class: torch.Tensor,
                   target_params: torch.Tensor, mask: torch.Tensor, group_of_class: torch.Tensor,
                   n_groups: int, lambdas: Sequence[float] | None = None,
                   totals: tuple[int, Sequence[int]] | None = None) -> tuple[torch.Tensor, dict]:
    """L = CE + sum_g lambda_g L_reg,g.

    params, target_params, mask: (B, P_total); mask is 1 on the true class's
    slice. L_reg,g is the smooth-L1 residual on normalised parameters (the
    paper's Eq. 10 in spirit), averaged over the true class's parameters of the
    samples of group g. `totals` (the global batch's size, its samples per group) where
    this batch is one rank's share of it: the means are then the global batch's, so the
    ranks' losses sum to its loss (training/distributed.py)."""
    if totals is None:
        ce = F.cross_entropy(logits, target_class)
    else:
        ce = F.cross_entropy(logits, target_class, reduction="sum") / totals[0]
    resid = F.smooth_l1_loss(params, target_params, reduction="none", beta=0.02) * mask
    per_sample = resid.sum(1) / mask.sum(1).clamp(min=1)
    g = group_of_class[target_class]
    total = ce
    parts = {"ce": float(ce.detach())}
    for gi in range(n_groups):
        sel = g == gi
        if totals is not None and totals[1][gi]:
            lg = per_sample[sel].sum() / totals[1][gi]
        elif totals is None and sel.any():
            lg = per_sample[sel].mean()
        else:
            continue
        total = total + (1.0 if lambdas is None else lambdas[gi]) * lg
        parts[f"reg{gi}"] = float(lg.detach())
    return total, parts
