"""The frozen VAE teacher: diffusers ``AutoencoderKL`` (Stable Diffusion VAE layout) from a local directory.

Each canonical view is encoded on its own (a batch of three independent images: the VAE has no
cross-sample operations), the posterior mean is multiplied by ``config.scaling_factor`` and the three
latents are stacked -> ``Z_m [3, C, h, w]`` (SD: C = 4, 224^2 views -> 28^2). Views whose side is not
``latent_grid x downsampling`` are resized first (bicubic), so the latent grid is the configured one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mindvla.teachers.vggt import TeacherLoadError, load_failure


class SDVAE:
    """``encode_views(rgb [3, S, S, 3] uint8, mask | None) -> [3, C, g, g] float32``."""

    def __init__(self, vae, latent_grid: int = 28, device: str = "cpu", name: str = "sd-vae"):
        self.vae = vae.to(device).eval().requires_grad_(False)
        self.device = device
        self.latent_grid = latent_grid
        self.down = 2 ** (len(vae.config.block_out_channels) - 1)
        self.scaling = float(vae.config.scaling_factor)
        self.name = name

    def _prepare(self, rgb: np.ndarray, mask: np.ndarray | None) -> torch.Tensor:
        from PIL import Image

        side = self.latent_grid * self.down
        views = []
        for i, img in enumerate(np.asarray(rgb, np.uint8)):
            if mask is not None:  # background -> white, as the VGGT teacher sees it
                img = np.where(np.asarray(mask[i], bool)[..., None], img, 255).astype(np.uint8)
            if img.shape[:2] != (side, side):
                img = np.asarray(Image.fromarray(img).resize((side, side), Image.Resampling.BICUBIC))
            views.append(torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(2, 0, 1))
        return torch.stack(views)  # [3, 3, side, side] in [-1, 1]

    @torch.no_grad()
    def encode_views(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        x = self._prepare(rgb, mask).to(self.device, dtype=self.vae.dtype)
        z = self.vae.encode(x).latent_dist.mean * self.scaling  # [3, C, g, g]
        return z.float().cpu().numpy().astype(np.float32)


def load_vae(path: str | Path, latent_grid: int = 28, device: str = "cpu") -> SDVAE:
    """Load ``AutoencoderKL`` from ``path`` (the VAE folder, or a Stable Diffusion folder with ``vae/``)."""
    from diffusers import AutoencoderKL

    path = Path(path)
    if not path.exists():
        raise TeacherLoadError(f"{path}: VAE directory not found")
    sub = "vae" if (path / "vae" / "config.json").exists() and not (path / "config.json").exists() else None
    try:
        vae = AutoencoderKL.from_pretrained(str(path), subfolder=sub, local_files_only=True)
    except Exception as e:  # noqa: BLE001 - whatever diffusers raises, it is the user's directory
        raise load_failure(path, "diffusers AutoencoderKL directory", e) from None
    return SDVAE(vae, latent_grid, device, name=f"sd-vae:{path}")
