"""The promptable segmentation network (SAM-style, small): image encoder, point-prompt
encoder, two-way-attention mask decoder. Torch only; see :mod:`polyhop.perception.promptable`.

Shapes, for an input image of ``H × W`` (the segmenter feeds half the camera resolution):

* **image encoder** — a convolutional pyramid: ``f1 (B, c1, H/2, W/2)``, ``f2 (B, c2, H/4, W/4)``,
  ``f3 (B, dim, H/8, W/8)`` (the image embedding, with a dilated block for context);
* **prompt encoder** — each click ``(u, v)`` (pixels of the input image) becomes a token: random
  Fourier features of its normalised position (the same encoding is added to every image
  token, so clicks and pixels share one coordinate frame) plus a learned embedding of its
  label (positive / negative / padding);
* **mask decoder** — a learned mask token and the point tokens exchange information with the
  image tokens through ``depth`` two-way attention blocks (token self-attention, tokens → image,
  image → tokens), as in SAM's decoder; an MLP of the mask token gives per-channel weights
  that, dotted with the updated image embedding, make coarse mask logits at ``H/8``, refined
  to ``H/2`` with the encoder's finer features (U-Net-style skips). Output: logits
  ``(B, 1, H/2, W/2)``.

The encoder runs once per image; the decoder once per prompt set (batched over objects).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["PromptableNet", "MODEL_CONFIG"]

MODEL_CONFIG = {"dim": 48, "depth": 2, "heads": 4, "fourier": 24, "c1": 12, "c2": 24}


def _block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ImageEncoder(nn.Module):
    """Convolutional pyramid: ``x (B, 3, H, W)`` → ``f1, f2, f3`` (module docstring)."""

    def __init__(self, dim: int = 48, c1: int = 12, c2: int = 24) -> None:
        super().__init__()
        self.s1 = nn.Sequential(_block(3, c1, 2), _block(c1, c1))
        self.s2 = nn.Sequential(_block(c1, c2, 2), _block(c2, c2))
        self.s3 = nn.Sequential(_block(c2, dim, 2), _block(dim, dim, dilation=2))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f1 = self.s1(x)
        f2 = self.s2(f1)
        return f1, f2, self.s3(f2)


class PositionEncoding(nn.Module):
    """Random Fourier features of positions normalised to ``[0, 1]`` (fixed, not learned)."""

    B: torch.Tensor  # (2, n) the buffer of frequencies

    def __init__(self, n: int, dim: int) -> None:
        super().__init__()
        self.register_buffer("B", torch.randn(2, n) * 6.0)
        self.proj = nn.Linear(2 * n, dim)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        """``xy (..., 2)`` in [0, 1] → ``(..., dim)``."""
        z = 2 * math.pi * (xy @ self.B)
        return self.proj(torch.cat([z.sin(), z.cos()], dim=-1))


class TwoWayBlock(nn.Module):
    """Token self-attention, tokens → image cross-attention, MLP, image → tokens attention."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.t2i = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.i2t = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = nn.Sequential(
            nn.Linear(dim, 2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim)
        )
        self.n1, self.n2, self.n3, self.n4 = (nn.LayerNorm(dim) for _ in range(4))

    def forward(
        self,
        tok: torch.Tensor,
        img: torch.Tensor,
        tok_pe: torch.Tensor,
        img_pe: torch.Tensor,
        pad: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        q = tok + tok_pe
        tok = self.n1(tok + self.self_attn(q, q, tok, key_padding_mask=pad)[0])
        tok = self.n2(tok + self.t2i(tok + tok_pe, img + img_pe, img)[0])
        tok = self.n3(tok + self.mlp(tok))
        img = self.n4(img + self.i2t(img + img_pe, tok + tok_pe, tok, key_padding_mask=pad)[0])
        return tok, img


class PromptableNet(nn.Module):
    """The whole network (module docstring)."""

    def __init__(
        self,
        dim: int = 48,
        depth: int = 2,
        heads: int = 4,
        fourier: int = 24,
        c1: int = 12,
        c2: int = 24,
    ) -> None:
        super().__init__()
        self.encoder = ImageEncoder(dim, c1, c2)
        self.pe = PositionEncoding(fourier, dim)
        self.label_embed = nn.Embedding(3, dim)  # 0 negative, 1 positive, 2 padding
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList(TwoWayBlock(dim, heads) for _ in range(depth))
        self.final_t2i = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.final_norm = nn.LayerNorm(dim)
        self.hyper = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, 32))
        self.embed_proj = nn.Conv2d(dim, 32, 1)
        self.up2 = nn.Sequential(_block(c2 + 1 + 1, 16), nn.Conv2d(16, 1, 3, padding=1))
        self.up1 = nn.Sequential(_block(c1 + 1 + 1, 8), nn.Conv2d(8, 1, 3, padding=1))

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``images (B, 3, H, W)`` float in [0, 1] → the pyramid ``(f1, f2, f3)``."""
        mean = images.new_tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1)
        return self.encoder((images - mean) / 0.25)

    def decode(
        self,
        feats: tuple[torch.Tensor, ...],
        points: torch.Tensor,
        labels: torch.Tensor,
        size: tuple[int, int],
    ) -> torch.Tensor:
        """Mask logits for prompts.

        Args:
            feats: ``encode`` output for ``B`` images (or one image, broadcast over ``B``).
            points: ``(B, P, 2)`` click positions, pixels ``(u, v)`` of the input image.
            labels: ``(B, P)`` long, 1 positive, 0 negative, 2 padding.
            size: ``(H, W)`` of the input image.

        Returns:
            ``(B, 1, H/2, W/2)`` logits (object > 0).
        """
        f1, f2, f3 = feats
        b = points.shape[0]
        if f3.shape[0] == 1 and b > 1:
            f1, f2, f3 = (f.expand(b, -1, -1, -1) for f in (f1, f2, f3))
        h, w = size
        _, c, gh, gw = f3.shape
        dev = f3.device
        ys = (torch.arange(gh, device=dev, dtype=f3.dtype) + 0.5) / gh
        xs = (torch.arange(gw, device=dev, dtype=f3.dtype) + 0.5) / gw
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(1, gh * gw, 2)
        img_pe = self.pe(grid).expand(b, -1, -1)
        img = f3.flatten(2).transpose(1, 2)  # (B, N, C)
        norm = torch.stack([(points[..., 0] + 0.5) / w, (points[..., 1] + 0.5) / h], dim=-1)
        pt_pe = self.pe(norm) * (labels != 2).unsqueeze(-1)
        tok = torch.cat([self.mask_token.expand(b, -1, -1), self.label_embed(labels)], dim=1)
        tok_pe = torch.cat([torch.zeros_like(tok[:, :1]), pt_pe], dim=1)
        pad = torch.cat([torch.zeros_like(labels[:, :1], dtype=torch.bool), labels == 2], dim=1)
        for blk in self.blocks:
            tok, img = blk(tok, img, tok_pe, img_pe, pad)
        tok = self.final_norm(tok + self.final_t2i(tok + tok_pe, img + img_pe, img)[0])
        emb = self.embed_proj(img.transpose(1, 2).reshape(b, c, gh, gw))  # (B, 32, gh, gw)
        weights = self.hyper(tok[:, 0])  # (B, 32)
        coarse = (emb * weights[:, :, None, None]).sum(1, keepdim=True)  # logits at H/8
        click = self._click_map(points, labels, f2.shape[-2:], (h, w))
        x = F.interpolate(coarse, size=f2.shape[-2:], mode="bilinear", align_corners=False)
        x = x + self.up2(torch.cat([f2, x, click], dim=1))
        click = self._click_map(points, labels, f1.shape[-2:], (h, w))
        x = F.interpolate(x, size=f1.shape[-2:], mode="bilinear", align_corners=False)
        return x + self.up1(torch.cat([f1, x, click], dim=1))

    @staticmethod
    def _click_map(points: torch.Tensor, labels: torch.Tensor, shape, size) -> torch.Tensor:
        """``(B, 1, h, w)``: +1/-1 Gaussian bumps (sigma 2 cells) at positive/negative clicks."""
        h, w = shape
        dev, dt = points.device, points.dtype
        sy, sx = h / size[0], w / size[1]
        ys = torch.arange(h, device=dev, dtype=dt).view(1, 1, h, 1)
        xs = torch.arange(w, device=dev, dtype=dt).view(1, 1, 1, w)
        px = ((points[..., 0] + 0.5) * sx - 0.5)[:, :, None, None]
        py = ((points[..., 1] + 0.5) * sy - 0.5)[:, :, None, None]
        g = torch.exp(-((xs - px) ** 2 + (ys - py) ** 2) / 8.0)
        sign = torch.where(labels == 1, 1.0, torch.where(labels == 0, -1.0, 0.0)).to(dt)
        return (g * sign[:, :, None, None]).sum(1, keepdim=True)
