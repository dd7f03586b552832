"""Swin Transformer image encoder, laid out so the GeoText-1652 checkpoint's ``vision_encoder.*`` keys load.

Module and buffer names follow the official model (``patch_embed``, ``layers.i.blocks.j.attn.qkv``,
``relative_position_bias_table``, the persistent ``relative_position_index`` and ``attn_mask``
buffers, ``layers.i.downsample.reduction``, ``norm``). The output is the X-VLM form: the mean of
the last stage's tokens first, then the tokens in raster order, ``(B, 1 + grid**2, width)``.
Attention runs through ``scaled_dot_product_attention`` with the relative-position bias (and the
shifted-window mask) as an additive mask, which is the same computation as the reference softmax.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .config import SwinConfig


class DropPath(nn.Module):
    """Stochastic depth: drop the residual branch per sample with probability ``p`` while training."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep


def relative_position_index(window: int) -> torch.Tensor:
    """(w*w, w*w) index into the ``(2w-1)**2`` bias table for each (query, key) pair of a window."""
    ys, xs = torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")
    coords = torch.stack([ys.flatten(), xs.flatten()])            # 2, w*w
    rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
    return rel[..., 0] * (2 * window - 1) + rel[..., 1]


def shifted_window_mask(side: int, window: int, shift: int) -> torch.Tensor:
    """(num_windows, w*w, w*w) additive mask: -100 between tokens that came from different regions
    before the cyclic shift, 0 otherwise."""
    regions = torch.zeros(side, side)
    bounds = ((0, side - window), (side - window, side - shift), (side - shift, side))
    label = 0
    for y0, y1 in bounds:
        for x0, x1 in bounds:
            regions[y0:y1, x0:x1] = label
            label += 1
    windows = partition(regions[None, :, :, None], window).reshape(-1, window * window)
    diff = windows[:, None, :] - windows[:, :, None]
    return torch.where(diff != 0, torch.tensor(-100.0), torch.tensor(0.0))


def partition(x: torch.Tensor, window: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * H/w * W/w, w, w, C), windows in raster order."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // window, window, w // window, window, c)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, window, window, c)


def unpartition(windows: torch.Tensor, window: int, h: int, w: int) -> torch.Tensor:
    b = windows.shape[0] // ((h // window) * (w // window))
    x = windows.reshape(b, h // window, w // window, window, window, -1)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, -1)


class WindowAttention(nn.Module):
    def __init__(self, dim: int, window: int, heads: int) -> None:
        super().__init__()
        self.window = window
        self.heads = heads
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        self.register_buffer("relative_position_index", relative_position_index(window))
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def bias(self) -> torch.Tensor:
        n = self.window * self.window
        table = self.relative_position_bias_table[self.relative_position_index.reshape(-1)]
        return table.reshape(n, n, self.heads).permute(2, 0, 1)     # heads, n, n

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, batch: int) -> torch.Tensor:
        """``x``: (batch * windows, n, C); ``mask``: (windows, n, n) or None."""
        bw, n, c = x.shape
        windows, heads = bw // batch, self.heads
        # (3, batch, windows * heads, n, d): 4-D for the fused attention kernels, the bias
        # broadcasting over the batch
        qkv = (self.qkv(x).reshape(batch, windows, n, 3, heads, c // heads).permute(3, 0, 1, 4, 2, 5)
               .reshape(3, batch, windows * heads, n, c // heads))
        bias = self.bias().to(x.dtype)[None]                        # 1, heads, n, n
        if mask is not None:
            bias = bias + mask.to(x.dtype)[:, None]                 # windows, heads, n, n
        bias = bias.expand(windows, heads, n, n).reshape(1, windows * heads, n, n)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=bias)
        out = out.reshape(batch, windows, heads, n, c // heads).permute(0, 1, 3, 2, 4)
        return self.proj(out.reshape(bw, n, c))


class SwinBlock(nn.Module):
    def __init__(self, dim: int, side: int, heads: int, window: int, shift: int, mlp_ratio: float,
                 drop_path: float) -> None:
        super().__init__()
        if side <= window:  # the window covers the whole map: no partition, no shift
            window, shift = side, 0
        self.side, self.window, self.shift = side, window, shift
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, window, heads)
        self.drop_path = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(OrderedDict(fc1=nn.Linear(dim, hidden), act=nn.GELU(), fc2=nn.Linear(hidden, dim)))
        self.register_buffer("attn_mask", shifted_window_mask(side, window, shift) if shift else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, c = x.shape
        h = self.norm1(x).reshape(b, self.side, self.side, c)
        if self.shift:
            h = torch.roll(h, shifts=(-self.shift, -self.shift), dims=(1, 2))
        windows = partition(h, self.window).reshape(-1, self.window * self.window, c)
        windows = self.attn(windows, self.attn_mask, b)
        h = unpartition(windows.reshape(-1, self.window, self.window, c), self.window, self.side, self.side)
        if self.shift:
            h = torch.roll(h, shifts=(self.shift, self.shift), dims=(1, 2))
        x = x + self.drop_path(h.reshape(b, length, c))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class PatchMerging(nn.Module):
    """2x2 neighbourhood -> one token of twice the channels (concatenation order as the reference)."""

    def __init__(self, dim: int, side: int) -> None:
        super().__init__()
        self.side = side
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)
        self.norm = nn.LayerNorm(4 * dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, c = x.shape
        x = x.reshape(b, self.side, self.side, c)
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
        return self.reduction(self.norm(x.reshape(b, -1, 4 * c)))


class Stage(nn.Module):
    def __init__(self, dim: int, side: int, depth: int, heads: int, window: int, mlp_ratio: float,
                 drop_paths: list[float], downsample: bool) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([
            SwinBlock(dim, side, heads, window, 0 if i % 2 == 0 else window // 2, mlp_ratio, drop_paths[i])
            for i in range(depth)])
        self.downsample = PatchMerging(dim, side) if downsample else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        return self.downsample(x) if self.downsample is not None else x


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(x).flatten(2).transpose(1, 2))


class SwinTransformer(nn.Module):
    def __init__(self, config: SwinConfig) -> None:
        super().__init__()
        self.config = config
        self.patch_embed = PatchEmbed(config.patch_size, config.embed_dim)
        total = sum(config.depths)
        rates = [config.drop_path_rate * i / max(total - 1, 1) for i in range(total)]  # linear decay rule
        side = config.image_res // config.patch_size
        self.layers = nn.ModuleList()
        start = 0
        for i, (depth, heads) in enumerate(zip(config.depths, config.num_heads)):
            last = i == len(config.depths) - 1
            self.layers.append(Stage(config.embed_dim * 2 ** i, side >> i, depth, heads, config.window_size,
                                     config.mlp_ratio, rates[start:start + depth], downsample=not last))
            start += depth
        self.norm = nn.LayerNorm(config.width)
        self.apply(_init)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) normalised pixels -> (B, 1 + grid**2, width); token 0 is the mean token."""
        res = self.config.image_res
        if pixels.shape[-2:] != (res, res):
            raise ValueError(f"swin expects {res}x{res} images, got {tuple(pixels.shape[-2:])}")
        x = self.patch_embed(pixels)
        for layer in self.layers:
            x = layer(x)
        x = self.norm(x)
        return torch.cat([x.mean(dim=1, keepdim=True), x], dim=1)


def _init(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
