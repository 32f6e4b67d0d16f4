"""The masked pose auto-encoder (torch). Exportable: plain linear layers, reshapes, matmuls and softmax.

One token per (frame, slot): the slot's heading-free canonical quaternion and its observed bit through
Linear(5, d) and LeakyReLU. Masked and absent tokens carry the heuristic fill of ``moma_rt.fills``
(temporal interpolation, chain fill, mean pose), and the decoded quaternion is a correction applied to the
input token, initialised to none: the untrained model is the heuristic. (``residual=False`` is model v1:
zero quaternions for masked tokens, the paper's masking, and the rotation decoded directly.) Added to each
token: a learnable spatial embedding (per slot), a learnable temporal one (per frame of the window), and the
target's static token embedded per slot (rest offset / height and presence), which selects the target's
joints and describes its proportions, so a character never seen in training can be a target. A pre-norm
transformer encoder follows, with attention either ``full`` (all W x S tokens, the paper) or ``factorized``
(across slots within a frame, then across frames within a slot). Linear(d, 4) decodes, then normalises.

``forward`` has no randomness: masks are inputs.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class ModelConfig:
    num_slots: int = 62
    window: int = 32
    d_model: int = 96
    layers: int = 4
    heads: int = 4
    ffn_mult: int = 2
    attention: str = "factorized"
    dropout: float = 0.0
    # Model v2: unobserved tokens carry the heuristic fill (moma_rt.fills) and the mask as a fifth input
    # channel, and the network predicts a rotation on top of its input, starting from none at all.
    residual: bool = True

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z); ``a`` need not be unit."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


class Attention(nn.Module):
    """Multi-head self-attention over the second-to-last axis of (N, L, d)."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        if d % heads:
            raise ValueError(f"d_model {d} must be divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)
        self.scale = 1.0 / math.sqrt(d // heads)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = x.shape[-1]
        h = self.heads
        # Heads are sliced off the last axis (q of every head, then k, then v) and attended one by one:
        # the same numbers as a (3, heads) reshape and permute, without the transposed copies of q, k, v
        # and of the result, which took a fifth of onnxruntime's time (benchmarks/bench_network.py).
        parts = self.qkv(x).split(d // h, dim=-1)
        ys = []
        for i in range(h):
            att = torch.softmax(torch.matmul(parts[i], parts[h + i].transpose(-1, -2)) * self.scale, dim=-1)
            ys.append(torch.matmul(self.drop(att), parts[2 * h + i]))
        return self.out(ys[0] if h == 1 else torch.cat(ys, dim=-1))


class FeedForward(nn.Module):
    def __init__(self, d: int, mult: int, dropout: float):
        super().__init__()
        self.up = nn.Linear(d, mult * d)
        self.down = nn.Linear(mult * d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(self.drop(F.gelu(self.up(x))))


class Block(nn.Module):
    """One pre-norm encoder layer on tokens shaped (B, W, S, d)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.mode = cfg.attention
        self.norm_a = nn.LayerNorm(d)
        self.attn_a = Attention(d, cfg.heads, cfg.dropout)
        if self.mode == "factorized":
            self.norm_b = nn.LayerNorm(d)
            self.attn_b = Attention(d, cfg.heads, cfg.dropout)
        elif self.mode != "full":
            raise ValueError(f"attention must be 'full' or 'factorized', got {self.mode!r}")
        self.norm_f = nn.LayerNorm(d)
        self.ffn = FeedForward(d, cfg.ffn_mult, cfg.dropout)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        b, w, s, d = h.shape
        if self.mode == "full":
            flat = h.reshape(b, w * s, d)
            h = h + self.attn_a(self.norm_a(flat)).reshape(b, w, s, d)
        else:
            # Within each frame, across slots.
            h = h + self.attn_a(self.norm_a(h).reshape(b * w, s, d)).reshape(b, w, s, d)
            # Within each slot, across frames.
            t = self.norm_b(h).transpose(1, 2).reshape(b * s, w, d)
            h = h + self.attn_b(t).reshape(b, s, w, d).transpose(1, 2)
        return h + self.ffn(self.norm_f(h))


class MaskedPoseAutoencoder(nn.Module):
    """rotations (B, W, S, 4), source_mask (B, W, S), target_static (B, S, 4) -> rotations_out (B, W, S, 4)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.token = nn.Linear(5 if cfg.residual else 4, d)
        self.static = nn.Sequential(nn.Linear(4, d), nn.LeakyReLU(0.1), nn.Linear(d, d))
        self.spatial = nn.Parameter(torch.randn(cfg.num_slots, d) * 0.02)
        self.temporal = nn.Parameter(torch.randn(cfg.window, d) * 0.02)
        self.register_buffer("unit", torch.tensor([1.0, 0.0, 0.0, 0.0]), persistent=False)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 4)
        if cfg.residual:
            # An untrained residual model returns its input: the heuristic fill where a slot is unobserved.
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def forward(self, rotations: torch.Tensor, source_mask: torch.Tensor, target_static: torch.Tensor) -> torch.Tensor:
        w = rotations.shape[1]
        if self.cfg.residual:
            x = torch.cat([rotations, source_mask.unsqueeze(-1)], dim=-1)
        else:
            x = rotations * source_mask.unsqueeze(-1)
        h = F.leaky_relu(self.token(x), 0.1)
        h = h + self.spatial + self.temporal[:w].unsqueeze(1) + self.static(target_static).unsqueeze(1)
        for blk in self.blocks:
            h = blk(h)
        q = self.head(self.norm(h))
        if self.cfg.residual:
            # A correction in the heading-free world frame, applied to the input: (1 + q) normalised, times x.
            q = quat_mul(q + self.unit, rotations)
        return q / torch.clamp(torch.linalg.vector_norm(q, dim=-1, keepdim=True), min=1e-6)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
