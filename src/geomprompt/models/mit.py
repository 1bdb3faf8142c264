"""The shared two-modality Mix Transformer (MiT) encoder of GeminiFusion.

Reimplements the encoder of "GeminiFusion: Efficient Pixel-wise Multimodal Fusion for Vision
Transformer" (Jia et al., ICML 2024); original code: https://github.com/JiaDingCN/GeminiFusion
(MIT licence), itself built on SegFormer's MiT. Written from the released behaviour, not copied.

One set of Linear/Conv weights serves both modalities; only the LayerNorms are per modality
(``ln_0`` RGB, ``ln_1`` depth). The official code runs shared layers once per modality; here the
two modalities are stacked along the batch axis, ``(2B, N, C)`` with RGB first, so every shared
layer runs once. Shared layers sit in a :class:`Shared` wrapper so that state-dict keys read
``...proj.module.weight`` like the official files.

Inside every attention block, after the per-modality spatial-reduction self-attention and before
the shared output projection, :meth:`Attention.fuse` performs GeminiFusion's pixel-wise fusion: for
each token, an attention over two entries (a noised copy of itself and the other modality).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from timm.layers import DropPath
from torch import nn

#: Number of modalities (RGB, depth); fixed by the released checkpoints.
NUM_MODALITIES = 2


@dataclass(frozen=True)
class MiTConfig:
    """Widths and depths of one MiT variant (the official ``mit_b0`` ... ``mit_b5``)."""

    embed_dims: tuple[int, int, int, int]
    depths: tuple[int, int, int, int]
    num_heads: tuple[int, int, int, int] = (1, 2, 5, 8)
    sr_ratios: tuple[int, int, int, int] = (8, 4, 2, 1)
    mlp_ratio: float = 4.0


_WIDE = (64, 128, 320, 512)
MIT_CONFIGS: dict[str, MiTConfig] = {
    "mit_b0": MiTConfig((32, 64, 160, 256), (2, 2, 2, 2)),
    "mit_b1": MiTConfig(_WIDE, (2, 2, 2, 2)),
    "mit_b2": MiTConfig(_WIDE, (3, 4, 6, 3)),
    "mit_b3": MiTConfig(_WIDE, (3, 4, 18, 3)),
    "mit_b4": MiTConfig(_WIDE, (3, 8, 27, 3)),
    "mit_b5": MiTConfig(_WIDE, (3, 6, 40, 3)),
}

#: Smallest input side the encoder accepts: stage 1 runs at ceil(H/4) and its spatial reduction
#: is an 8x8 stride-8 convolution, so ceil(H/4) must be at least 8 (the official code fails alike).
MIN_INPUT_SIZE = 29


class Shared(nn.Module):
    """One layer applied to both modalities (keys ``<name>.module.*``, the official wrapper)."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.module(x)


class ModalityLayerNorm(nn.Module):
    """A LayerNorm per modality (``ln_0`` RGB, ``ln_1`` depth), eps 1e-6.

    ``(2B, ..., C) -> (2B, ..., C)``; the first half of the batch is RGB, the second depth.
    """

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.ln_0 = nn.LayerNorm(dim, eps=eps)
        self.ln_1 = nn.LayerNorm(dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rgb, depth = x.chunk(NUM_MODALITIES, dim=0)
        return torch.cat([self.ln_0(rgb), self.ln_1(depth)], dim=0)


class DWConv(nn.Module):
    """3x3 depth-wise convolution on a token sequence: ``(B, H*W, C) -> (B, H*W, C)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, 1, 1, groups=dim)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        b, n, c = x.shape
        x = self.dwconv(x.transpose(1, 2).reshape(b, c, h, w))
        return x.flatten(2).transpose(1, 2)


class MixFFN(nn.Module):
    """MiT feed-forward: shared fc1, depth-wise conv, GELU, shared fc2 (``(2B,N,C) -> (2B,N,C)``)."""

    def __init__(self, dim: int, hidden: int, drop: float = 0.0) -> None:
        super().__init__()
        self.fc1 = Shared(nn.Linear(dim, hidden))
        self.dwconv = DWConv(hidden)
        self.act = nn.GELU()
        self.fc2 = Shared(nn.Linear(hidden, dim))
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = self.drop(self.act(self.dwconv(self.fc1(x), h, w)))
        return self.drop(self.fc2(x))


class RelationJudgerMLP(nn.Module):
    """The relation judger's MLP ``2C -> C -> C`` with GELU (keys ``fc1``, ``fc2``)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _attend_two(
    mha: nn.MultiheadAttention, query: torch.Tensor, keys: torch.Tensor, values: torch.Tensor
) -> torch.Tensor:
    """``mha(query[None], keys, values)[0][0]`` for one query over two entries.

    The same projections as :class:`torch.nn.MultiheadAttention` (its weights, so checkpoints
    load unchanged), but the two-entry softmax is written out elementwise in float32: a fused
    attention kernel spends most of its time on set-up for a sequence this short (on CPU the
    flash kernel's backward was ~10% of a GeminiFusion training step).

    Args:
        mha: a ``batch_first=False`` module without attention dropout.
        query: ``(M, C)``, one query per token.
        keys: ``(2, M, C)``.
        values: ``(2, M, C)``.

    Returns:
        ``(M, C)``.
    """
    m, c = query.shape
    heads = mha.num_heads
    wq, wk, wv = mha.in_proj_weight.chunk(3)
    bq, bk, bv = mha.in_proj_bias.chunk(3)
    q = F.linear(query, wq, bq).float().reshape(1, m, heads, c // heads)
    k = F.linear(keys, wk, bk).float().reshape(2, m, heads, c // heads)
    v = F.linear(values, wv, bv).float().reshape(2, m, heads, c // heads)
    weights = ((q * k).sum(-1, keepdim=True) * (c // heads) ** -0.5).softmax(0)
    out = (weights * v).sum(0).reshape(m, c).to(query.dtype)
    return F.linear(out, mha.out_proj.weight, mha.out_proj.bias)


class Attention(nn.Module):
    """Spatial-reduction self-attention per modality followed by GeminiFusion's pixel-wise fusion.

    ``(2B, N, C) -> (2B, N, C)``.

    Args:
        dim: channels ``C``.
        num_heads: heads of the self-attention.
        sr_ratio: spatial reduction of keys/values (an ``sr x sr`` stride-``sr`` convolution).
        fusion_heads: heads of the two per-token ``nn.MultiheadAttention`` modules (official: 8).
        attn_drop: dropout on the self-attention weights.
        proj_drop: dropout after the output projection.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        sr_ratio: int,
        fusion_heads: int = 8,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.attn_drop = attn_drop
        self.q = Shared(nn.Linear(dim, dim))
        self.kv = Shared(nn.Linear(dim, 2 * dim))
        self.proj = Shared(nn.Linear(dim, dim))
        self.proj_drop = nn.Dropout(proj_drop)
        self.sr_ratio = sr_ratio
        if sr_ratio > 1:
            self.sr = Shared(nn.Conv2d(dim, dim, kernel_size=sr_ratio, stride=sr_ratio))
            self.norm = ModalityLayerNorm(dim)
        self.cross_attn_0_to_1 = nn.MultiheadAttention(dim, fusion_heads)
        self.cross_attn_1_to_0 = nn.MultiheadAttention(dim, fusion_heads)
        self.relation_judger = nn.Sequential(
            RelationJudgerMLP(2 * dim, dim, dim), nn.Softmax(dim=-1)
        )
        self.k_noise = nn.Embedding(NUM_MODALITIES, dim)
        self.v_noise = nn.Embedding(NUM_MODALITIES, dim)

    def self_attention(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """Per-modality efficient self-attention, ``(2B, N, C) -> (2B, N, C)`` (before ``proj``)."""
        b2, n, c = x.shape
        heads, hd = self.num_heads, c // self.num_heads
        q = self.q(x).reshape(b2, n, heads, hd).transpose(1, 2)
        if self.sr_ratio > 1:
            y = self.sr(x.transpose(1, 2).reshape(b2, c, h, w))
            x = self.norm(y.flatten(2).transpose(1, 2))
        k, v = self.kv(x).reshape(b2, -1, 2, heads, hd).permute(2, 0, 3, 1, 4).unbind(0)
        drop = self.attn_drop if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=drop)
        return out.transpose(1, 2).reshape(b2, n, c)

    def fuse(self, x: torch.Tensor) -> torch.Tensor:
        """Pixel-wise fusion of the two modalities, vectorised over batch and tokens.

        For modality ``a`` with partner ``b`` (``0 -> 1`` uses ``cross_attn_0_to_1``), per token:
        ``r = softmax_C(relation_judger([x_a, x_b]))``, query ``x_a``, keys
        ``[x_a + k_noise[a], x_a * r]``, values ``[x_a + v_noise[a], x_b]``, and
        ``x_a <- x_a + MHA(query, keys, values)``. Both directions read the un-fused inputs.

        Args:
            x: ``(2B, N, C)`` self-attention outputs, RGB first.

        Returns:
            ``(2B, N, C)``.
        """
        xa, xb = x.chunk(NUM_MODALITIES, dim=0)
        b, n, c = xa.shape
        # Every token is its own "batch" entry of nn.MultiheadAttention (sequence-first layout):
        # a query of length 1 attends over 2 entries.
        own = torch.stack([xa, xb]).reshape(NUM_MODALITIES, b * n, c)
        other = own.flip(0)
        relation = self.relation_judger(torch.cat([own, other], dim=-1))
        k_noise = self.k_noise.weight[:, None, :]
        v_noise = self.v_noise.weight[:, None, :]
        keys = torch.stack([own + k_noise, own * relation], dim=1)  # (2, 2, BN, C)
        values = torch.stack([own + v_noise, other], dim=1)
        fused = []
        for m, mha in enumerate((self.cross_attn_0_to_1, self.cross_attn_1_to_0)):
            fused.append(own[m] + _attend_two(mha, own[m], keys[m], values[m]))
        return torch.cat(fused, dim=0).reshape(NUM_MODALITIES * b, n, c)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = self.fuse(self.self_attention(x, h, w))
        return self.proj_drop(self.proj(x))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm1(x))``, then ``x + mlp(norm2(x))``."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        sr_ratio: int,
        mlp_ratio: float = 4.0,
        fusion_heads: int = 8,
        drop: float = 0.0,
        attn_drop: float = 0.0,
        drop_path: float = 0.0,
    ) -> None:
        super().__init__()
        self.norm1 = ModalityLayerNorm(dim)
        self.attn = Attention(dim, num_heads, sr_ratio, fusion_heads, attn_drop, drop)
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.norm2 = ModalityLayerNorm(dim)
        self.mlp = MixFFN(dim, int(dim * mlp_ratio), drop)

    def forward(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x), h, w))
        return x + self.drop_path(self.mlp(self.norm2(x), h, w))


class OverlapPatchEmbed(nn.Module):
    """Overlapping strided conv patch embedding: ``(2B, Cin, H, W) -> (2B, H'*W', C), H', W'``."""

    def __init__(self, in_chans: int, dim: int, patch_size: int, stride: int) -> None:
        super().__init__()
        self.proj = Shared(
            nn.Conv2d(in_chans, dim, patch_size, stride=stride, padding=patch_size // 2)
        )
        self.norm = ModalityLayerNorm(dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
        x = self.proj(x)
        h, w = x.shape[-2:]
        return self.norm(x.flatten(2).transpose(1, 2)), h, w


class MixTransformer(nn.Module):
    """GeminiFusion's shared MiT encoder for RGB and depth.

    Args:
        config: a :data:`MIT_CONFIGS` entry.
        fusion_heads: heads of the per-token fusion attention (official ``n_heads``, 8).
        drop_rate: dropout in the MLPs and after attention projections (official 0.0).
        drop_path_rate: stochastic depth, linearly increasing over all blocks to this value.
    """

    def __init__(
        self,
        config: MiTConfig,
        fusion_heads: int = 8,
        drop_rate: float = 0.0,
        drop_path_rate: float = 0.0,
    ) -> None:
        super().__init__()
        self.embed_dims = list(config.embed_dims)
        self.depths = list(config.depths)
        # Explicit CPU device: the loader builds models under ``torch.device("meta")``.
        rates = torch.linspace(0, drop_path_rate, sum(config.depths), device="cpu").tolist()
        in_chans, start = 3, 0
        for i, (dim, depth) in enumerate(zip(config.embed_dims, config.depths), start=1):
            patch, stride = (7, 4) if i == 1 else (3, 2)
            setattr(self, f"patch_embed{i}", OverlapPatchEmbed(in_chans, dim, patch, stride))
            blocks = [
                Block(
                    dim,
                    config.num_heads[i - 1],
                    config.sr_ratios[i - 1],
                    config.mlp_ratio,
                    fusion_heads,
                    drop=drop_rate,
                    drop_path=rates[start + j],
                )
                for j in range(depth)
            ]
            setattr(self, f"block{i}", nn.ModuleList(blocks))
            setattr(self, f"norm{i}", ModalityLayerNorm(dim))
            in_chans, start = dim, start + depth

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> list[torch.Tensor]:
        """Encode both modalities.

        Args:
            rgb: ``(B,3,H,W)``.
            depth: ``(B,3,H,W)``.

        Returns:
            Four stacked feature maps ``(2B, C_i, H/2^(i+1), W/2^(i+1))`` (sizes rounded up),
            RGB in the first ``B`` entries, depth in the last ``B``.
        """
        x = torch.cat([rgb, depth], dim=0)
        feats = []
        for i in range(1, 5):
            tokens, h, w = getattr(self, f"patch_embed{i}")(x)
            for block in getattr(self, f"block{i}"):
                tokens = block(tokens, h, w)
            tokens = getattr(self, f"norm{i}")(tokens)
            x = tokens.reshape(tokens.shape[0], h, w, -1).permute(0, 3, 1, 2).contiguous()
            feats.append(x)
        return feats
