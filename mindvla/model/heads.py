"""Output heads read from the backbone: object-query latent head, alignment projectors phi_j, dream decoder.

- :class:`LatentHead` (Mind-VLA, L_tri): the n_object_queries outputs of one step, flattened ->
  2-layer MLP -> the stacked three-view VAE latent Z_t [3, C, h, w].
- :class:`GeoProjector` (Mind-VLA, L_geo): mean of one step's visual tokens at VLA layer j ->
  2-layer MLP phi_j -> the teacher (VGGT) width.
- :class:`DreamDecoder` (DreamVLA, L_pred / L_dyn): MAE-style patch decoder; one mask token per
  patch per camera (+ positional and camera embeddings) reads the dream-query outputs through a few
  transformer layers and predicts that patch's pixels of the frame at t + future_offset.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def mlp2(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """The 2-layer MLP used by every head."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class LatentHead(nn.Module):
    """Object-query outputs [..., n_q, E] -> Z_hat [..., *latent_shape]."""

    def __init__(self, n_queries: int, n_embd: int, latent_shape: tuple[int, ...], hidden: int):
        super().__init__()
        self.latent_shape = tuple(latent_shape)
        self.mlp = mlp2(n_queries * n_embd, hidden, math.prod(latent_shape))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.mlp(q.flatten(-2)).unflatten(-1, self.latent_shape)


class GeoProjector(nn.Module):
    """Visual tokens of one layer [..., n_vis, E] -> phi_j(mean) [..., teacher_dim]."""

    def __init__(self, n_embd: int, hidden: int, teacher_dim: int):
        super().__init__()
        self.mlp = mlp2(n_embd, hidden, teacher_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(tokens.mean(-2))


class DreamDecoder(nn.Module):
    """Dream-query outputs [N, n_dream, E] -> future frames [N, n_cams, 3, H, W]."""

    def __init__(self, n_embd: int, n_cams: int, image_size: int, patch: int, width: int, depth: int, n_head: int):
        super().__init__()
        if image_size % patch:
            raise ValueError(f"image_size {image_size} is not a multiple of the dream patch size {patch}")
        self.n_cams, self.image_size, self.patch = n_cams, image_size, patch
        self.side = image_size // patch
        n_patches = n_cams * self.side * self.side
        self.inp = nn.Linear(n_embd, width)
        self.mask_token = nn.Parameter(torch.zeros(width))
        self.pos = nn.Parameter(torch.randn(n_patches, width) * 0.02)  # (camera, row, col) embedding
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(width, n_head, 4 * width, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(depth)
        )
        self.ln = nn.LayerNorm(width)
        self.out = nn.Linear(width, 3 * patch * patch)

    def forward(self, dream: torch.Tensor) -> torch.Tensor:
        N, nd, _ = dream.shape
        patches = (self.mask_token + self.pos).expand(N, -1, -1)
        h = torch.cat([self.inp(dream), patches], dim=1)
        for layer in self.layers:
            h = layer(h)
        px = self.out(self.ln(h[:, nd:]))  # [N, cams*s*s, 3*p*p]
        c, s, p = self.n_cams, self.side, self.patch
        px = px.view(N, c, s, s, 3, p, p).permute(0, 1, 4, 2, 5, 3, 6)  # [N, c, 3, s, p, s, p]
        return px.reshape(N, c, 3, s * p, s * p)
