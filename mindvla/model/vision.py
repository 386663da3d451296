"""Image encoders and the perceiver resampler: one camera image -> n_resampler_latents tokens + 1 CLS.

- ``vision="cnn"`` (tiny preset): a small trainable conv net (GroupNorm, no batch statistics, so
  padded windows never leak into valid ones) whose feature-map cells are the patch tokens; CLS =
  projected spatial mean.
- ``vision="mae"`` (paper preset, DreamVLA): a frozen ``transformers.ViTMAEModel`` from a local dir
  with ``mask_ratio`` 0 and an identity ``noise`` so that the patches keep their order; CLS is the
  MAE's CLS token. Tests use a tiny random ViTMAE saved with ``save_pretrained``.
Both feed the same :class:`PerceiverResampler` (Flamingo style).

``norm="batch"`` puts a BatchNorm (no affine; running statistics at inference) on the encoder's patch
features and summary before they are projected to tokens. Every image of a task shares the static scene,
so per token the part that differs between episodes is tiny: in the tiny preset at init, 0.2% of the
agentview CLS token's second moment in reach-v3 (the goal is a 2-px dot) and 0.0% of the action
queries'. A per-token LayerNorm keeps that ratio; BatchNorm removes what the batch shares. Measured
(scratch probe, reach-v3 first frames, MSE readout of the action queries, 800 steps): R^2 of the x / z
action 0.90 / 0.93 with "batch", about 0 with "layer". Padded window steps (copies of an episode's
first frame) take part in the batch statistics.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from mindvla.errors import UserError


class VisionModelError(UserError):
    """A vision-model directory that cannot be used."""


def spatial_softmax(f: torch.Tensor) -> torch.Tensor:
    """[N, K, h, w] -> [N, 2K]: per channel, the expected (x, y) in [-1, 1] under a softmax over the cells."""
    N, K, h, w = f.shape
    p = F.softmax(f.flatten(2), -1).view(N, K, h, w)
    ys = torch.linspace(-1.0, 1.0, h, device=f.device, dtype=f.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=f.device, dtype=f.dtype)
    return torch.cat([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=1)


class CnnEncoder(nn.Module):
    """[N, 3, H, W] in [0, 1] -> patch tokens [N, (H/8)*(W/8), width], three stride-2 convs.

    ReLU, not GELU: on CPU the exact GELU of the full-resolution maps cost more than the convs themselves.
    The summary (CLS) is the spatial mean of the cells (``readout="mean"``) or ``width/2`` spatial-softmax
    keypoints, (x, y) each (``readout="keypoints"``, robomimic style: where things are, not what).
    """

    def __init__(self, width: int, image_size: int, readout: str = "mean"):
        super().__init__()
        if readout not in ("mean", "keypoints"):
            raise VisionModelError(f"model.vision_readout must be 'mean' or 'keypoints', got {readout!r}")
        w = width
        self.net = nn.Sequential(
            nn.Conv2d(3, w // 2, 3, stride=2, padding=1), nn.GroupNorm(8, w // 2), nn.ReLU(),
            nn.Conv2d(w // 2, w, 3, stride=2, padding=1), nn.GroupNorm(8, w), nn.ReLU(),
            nn.Conv2d(w, w, 3, stride=2, padding=1), nn.GroupNorm(8, w), nn.ReLU(),
            nn.Conv2d(w, w, 3, padding=1),
        )
        side = -(-image_size // 8)
        self.pos = nn.Parameter(torch.randn(side * side, w) * 0.02)
        self.keypoints = nn.Conv2d(w, w // 2, 1) if readout == "keypoints" else None
        self.out_dim = w

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.net(x * 2.0 - 1.0)  # [N, w, h, w']
        tokens = f.flatten(2).transpose(1, 2) + self.pos  # [N, P, w]
        if self.keypoints is not None:
            return tokens, spatial_softmax(self.keypoints(f))  # patches, keypoints [N, w]
        return tokens, tokens.mean(1)  # patches, cls-like summary [N, w]


class MaeEncoder(nn.Module):
    """Frozen ViTMAE from a local dir; no masking, patch order kept; -> (patches [N, P, D], cls [N, D])."""

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, path: str | Path, image_size: int):
        super().__init__()
        from transformers import ViTMAEModel

        path = Path(path)
        if not path.is_dir():
            raise VisionModelError(f"{path}: model.vision_path is not a directory")
        try:
            self.mae = ViTMAEModel.from_pretrained(str(path), mask_ratio=0.0)
        except (OSError, ValueError) as e:
            raise VisionModelError(f"{path}: cannot load a ViTMAEModel ({str(e).splitlines()[0]})") from None
        self.mae.requires_grad_(False).eval()
        c = self.mae.config
        self.n_patches = (image_size // c.patch_size) ** 2
        self.interpolate = image_size != c.image_size
        self.out_dim = c.hidden_size
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> MaeEncoder:
        super().train(mode)
        self.mae.eval()
        return self

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (x - self.mean) / self.std
        noise = torch.arange(self.n_patches, device=x.device, dtype=torch.float32).expand(x.shape[0], -1)
        with torch.no_grad():
            h = self.mae(pixel_values=x, noise=noise, interpolate_pos_encoding=self.interpolate).last_hidden_state
        return h[:, 1:], h[:, 0]  # [N, P, D], [N, D]


class PerceiverLayer(nn.Module):
    def __init__(self, dim: int, n_head: int):
        super().__init__()
        self.ln_x, self.ln_l = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, n_head, batch_first=True)
        self.ff = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor, lat: torch.Tensor) -> torch.Tensor:
        kv = torch.cat([self.ln_x(x), self.ln_l(lat)], dim=1)  # latents read the patches and themselves
        lat = lat + self.attn(self.ln_l(lat), kv, kv, need_weights=False)[0]
        return lat + self.ff(lat)


class PerceiverResampler(nn.Module):
    """Patch tokens [N, P, dim] -> n_latents tokens [N, n_latents, dim]."""

    def __init__(self, dim: int, n_latents: int, depth: int, n_head: int):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(n_latents, dim) * 0.02)
        self.layers = nn.ModuleList(PerceiverLayer(dim, n_head) for _ in range(depth))
        self.ln = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lat = self.latents.expand(x.shape[0], -1, -1)
        for layer in self.layers:
            lat = layer(x, lat)
        return self.ln(lat)


class VisionTokenizer(nn.Module):
    """Images [N, 3, H, W] -> (resampled tokens [N, n_latents, E], CLS token [N, E])."""

    def __init__(self, vision: str, vision_path: str | None, image_size: int, vision_width: int, n_embd: int,
                 n_latents: int, depth: int, n_head: int, readout: str = "mean", norm: str = "layer"):
        super().__init__()
        if vision == "mae":
            if not vision_path:
                raise VisionModelError("model.vision='mae' needs model.vision_path (a local ViTMAEModel dir)")
            self.encoder: nn.Module = MaeEncoder(vision_path, image_size)
        else:
            self.encoder = CnnEncoder(vision_width, image_size, readout)
        d = self.encoder.out_dim
        if norm not in ("layer", "batch"):
            raise VisionModelError(f"model.vision_norm must be 'layer' or 'batch', got {norm!r}")
        self.patch_norm = nn.BatchNorm1d(d, affine=False) if norm == "batch" else None
        self.cls_norm = nn.BatchNorm1d(d, affine=False) if norm == "batch" else None
        self.proj = nn.Linear(d, n_embd)
        self.cls_proj = nn.Linear(d, n_embd)
        self.resampler = PerceiverResampler(n_embd, n_latents, depth, n_head)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        patches, cls = self.encoder(images)  # [N, P, d], [N, d]
        if self.patch_norm is not None:
            patches = self.patch_norm(patches.flatten(0, 1)).view_as(patches)
            cls = self.cls_norm(cls)
        else:
            cls = F.layer_norm(cls, cls.shape[-1:])
        return self.resampler(self.proj(patches)), self.cls_proj(cls)
