"""The VGGT aggregator (Wang et al., "VGGT: Visual Geometry Grounded Transformer", CVPR 2025), written here.

Only the aggregator is needed: a DINOv2 ViT-L/14 patch embedding with registers, then 24 alternating
frame-attention / global-attention blocks (qk-norm, 2D RoPE) over [camera, 4 registers, patches] tokens
per frame. Parameter names and shapes follow facebookresearch/vggt (``vggt/models/aggregator.py``,
``vggt/layers/{block,attention,rope,vision_transformer,patch_embed}.py``), so the ``aggregator.*`` keys of
the official ``facebook/VGGT-1B`` checkpoint load with strict key matching::

    teacher = load_vggt("/models/VGGT-1B/model.safetensors", layers=(4, 11, 17, 23))
    g = teacher.canonical(rgb, depth, mask)     # [J, 2048] float32, g_{m,j}
    f = teacher.frames(frames)                  # [N, J, 2048] float32, each frame alone (S=1)

The weights (CC-BY-NC) are never downloaded; tests run a tiny random configuration of the same code.
Checked against a transcription of the official modules (random weights, DINOv2 ViT-S/14 patch embed,
3 blocks, B=2 S=3 at 56^2 and 42x70, S=1): all layer outputs identical (max |diff| = 0.0), and the
official-size key set (1210 tensors, 909M parameters) equal in names and shapes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from mindvla.errors import UserError

_RESNET_MEAN = [0.485, 0.456, 0.406]  # the aggregator normalises [0, 1] images itself
_RESNET_STD = [0.229, 0.224, 0.225]


class TeacherLoadError(UserError):
    """A teacher path that does not load; the message names the path and what failed."""


def load_failure(path: str | Path, what: str, e: Exception) -> TeacherLoadError:
    """One-line error for a teacher directory that ``from_pretrained`` could not load."""
    msg = str(e).strip().split("\n")[0][:200]
    return TeacherLoadError(f"{path}: not a {what} ({type(e).__name__}: {msg})")


@dataclass
class VGGTConfig:
    """Aggregator hyper-parameters; ``official()`` is facebook/VGGT-1B, ``tiny()`` is for tests."""

    img_size: int = 518  # input side in pixels (width; height follows the aspect, multiple of patch)
    patch_size: int = 14  # patch side in pixels
    embed_dim: int = 1024  # token width C (outputs are 2C: frame and global concatenated)
    depth: int = 24  # number of frame blocks (= number of global blocks = number of outputs)
    num_heads: int = 16  # attention heads in the frame/global blocks
    mlp_ratio: float = 4.0  # MLP hidden width / C
    num_register_tokens: int = 4  # register tokens per frame (aggregator and DINOv2 alike)
    qk_norm: bool = True  # LayerNorm on q and k per head in the frame/global blocks
    rope_freq: float = 100.0  # 2D RoPE base frequency; <= 0 disables RoPE
    init_values: float = 0.01  # layer-scale init of the frame/global blocks
    dino_dim: int = 1024  # DINOv2 patch-embed width (ViT-L: 1024); must equal embed_dim
    dino_depth: int = 24  # DINOv2 blocks (ViT-L: 24)
    dino_heads: int = 16  # DINOv2 heads (ViT-L: 16)
    dino_init_values: float = 1.0  # DINOv2 layer-scale init

    @classmethod
    def official(cls) -> VGGTConfig:
        return cls()

    @classmethod
    def tiny(cls) -> VGGTConfig:
        # DINOv2 heads are 64 wide in every released size, which is how a checkpoint's shapes give them back
        return cls(img_size=56, patch_size=14, embed_dim=64, depth=4, num_heads=2, dino_dim=64,
                   dino_depth=2, dino_heads=1)

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_register_tokens  # camera token + registers come first


# ----------------------------------------------------------------------------- layers (VGGT names)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float):
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: the first half of each head is rotated by the row index, the second by the column."""

    def __init__(self, frequency: float = 100.0):
        super().__init__()
        self.base_frequency = frequency

    def _cos_sin(self, dim: int, n: int, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        inv_freq = 1.0 / (self.base_frequency ** (torch.arange(0, dim, 2, device=device).float() / dim))
        angles = torch.einsum("i,j->ij", torch.arange(n, device=device, dtype=inv_freq.dtype), inv_freq)
        angles = torch.cat((angles, angles), dim=-1).to(dtype)
        return angles.cos(), angles.sin()

    @staticmethod
    def _rotate(x: torch.Tensor) -> torch.Tensor:
        x1, x2 = x.chunk(2, dim=-1)
        return torch.cat((-x2, x1), dim=-1)

    def _rope1d(self, x: torch.Tensor, pos: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        cos = F.embedding(pos, cos)[:, None]  # [B, 1, N, d]
        sin = F.embedding(pos, sin)[:, None]
        return x * cos + self._rotate(x) * sin

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        # x [B, heads, N, head_dim], pos [B, N, 2] (row, col) integer positions
        cos, sin = self._cos_sin(x.size(-1) // 2, int(pos.max()) + 1, x.device, x.dtype)
        xy, xx = x.chunk(2, dim=-1)
        return torch.cat((self._rope1d(xy, pos[..., 0], cos, sin), self._rope1d(xx, pos[..., 1], cos, sin)), -1)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool, rope: RotaryPositionEmbedding2D | None):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [B, heads, N, head_dim]
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, init_values: float, qk_norm: bool = False,
                 rope: RotaryPositionEmbedding2D | None = None, eps: float = 1e-5):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads, qk_norm, rope)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # [B, h*w, C]


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT with registers (``vit_large(num_register_tokens=4)``); returns normalised patch tokens."""

    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        d, n = cfg.dino_dim, (cfg.img_size // cfg.patch_size) ** 2
        self.patch_size = cfg.patch_size
        self.num_register_tokens = cfg.num_register_tokens
        self.patch_embed = PatchEmbed(cfg.patch_size, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, n + 1, d))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d), requires_grad=False)  # unused; in the checkpoint
        self.blocks = nn.ModuleList(
            [Block(d, cfg.dino_heads, cfg.mlp_ratio, cfg.dino_init_values, eps=1e-6) for _ in range(cfg.dino_depth)]
        )
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def interpolate_pos_encoding(self, h: int, w: int) -> torch.Tensor:
        # DINOv2's bicubic (antialiased) resize of the patch position grid to (h//p, w//p)
        n = self.pos_embed.shape[1] - 1
        h0, w0 = h // self.patch_size, w // self.patch_size
        if n == h0 * w0 and h == w:
            return self.pos_embed
        m, dim = int(math.sqrt(n)), self.pos_embed.shape[-1]
        pe = self.pos_embed.float()
        grid = pe[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h0, w0), mode="bicubic", antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((pe[:, :1], grid), dim=1).to(self.pos_embed.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        x = self.patch_embed(x)  # [B, P, d]
        x = torch.cat((self.cls_token.expand(B, -1, -1), x), dim=1)
        x = x + self.interpolate_pos_encoding(H, W)
        x = torch.cat((x[:, :1], self.register_tokens.expand(B, -1, -1), x[:, 1:]), dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1 + self.num_register_tokens:]  # x_norm_patchtokens [B, P, d]


def _first_and_rest(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    # token [1, 2, n, C]: slot 0 for the first frame of each sequence, slot 1 for the others -> [B*S, n, C]
    first = token[:, 0:1].expand(B, 1, *token.shape[2:])
    rest = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating frame/global attention; ``forward`` returns the requested layers' [B, S, P, 2C] tokens."""

    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        if cfg.dino_dim != cfg.embed_dim:
            raise ValueError("dino_dim must equal embed_dim (VGGT feeds DINOv2 tokens to the blocks directly)")
        self.cfg = cfg
        C = cfg.embed_dim
        self.patch_embed = DinoVisionTransformer(cfg)
        self.rope = RotaryPositionEmbedding2D(cfg.rope_freq) if cfg.rope_freq > 0 else None
        blocks = lambda: nn.ModuleList(  # noqa: E731
            [Block(C, cfg.num_heads, cfg.mlp_ratio, cfg.init_values, cfg.qk_norm, self.rope) for _ in range(cfg.depth)]
        )
        self.frame_blocks, self.global_blocks = blocks(), blocks()
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, C) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, cfg.num_register_tokens, C) * 1e-6)
        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def _positions(self, n: int, h: int, w: int, device) -> torch.Tensor:
        # patch (row, col) + 1; special tokens sit at position 0 -> [n, 5 + h*w, 2]
        yy, xx = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        pos = torch.stack([yy.flatten(), xx.flatten()], dim=-1) + 1
        special = torch.zeros(self.cfg.patch_start_idx, 2, dtype=pos.dtype, device=device)
        return torch.cat([special, pos], dim=0)[None].expand(n, -1, -1)

    def forward(self, images: torch.Tensor, layers: Sequence[int] | None = None) -> list[torch.Tensor]:
        # images [B, S, 3, H, W] in [0, 1] -> one [B, S, P, 2C] tensor per requested layer (default: all)
        layers = list(range(self.cfg.depth)) if layers is None else list(layers)
        B, S, _, H, W = images.shape
        images = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(images)  # [B*S, h*w, C]
        tokens = torch.cat([_first_and_rest(self.camera_token, B, S),
                            _first_and_rest(self.register_token, B, S), patches], dim=1)
        _, P, C = tokens.shape
        pos = self._positions(B * S, H // self.cfg.patch_size, W // self.cfg.patch_size, images.device)
        pos = pos if self.rope is not None else None
        out: dict[int, torch.Tensor] = {}
        for i in range(max(layers) + 1):
            frame = self.frame_blocks[i](tokens.reshape(B * S, P, C), pos=pos)  # within each frame
            gpos = None if pos is None else pos.reshape(B, S * P, 2)
            glob = self.global_blocks[i](frame.reshape(B, S * P, C), pos=gpos)  # across the sequence
            tokens = glob
            if i in layers:
                out[i] = torch.cat([frame.reshape(B, S, P, C), glob.reshape(B, S, P, C)], dim=-1)
        return [out[i] for i in layers]


# ----------------------------------------------------------------------------- preprocessing


def preprocess(images: np.ndarray, img_size: int = 518, patch_size: int = 14,
               mask: np.ndarray | None = None) -> torch.Tensor:
    """[N, H, W, 3] uint8 -> [N, 3, H', W'] float in [0, 1], as ``load_and_preprocess_images(mode="crop")``.

    Width becomes ``img_size``, height keeps the aspect rounded to a multiple of ``patch_size`` (bicubic,
    PIL), then a centre crop to ``img_size`` if taller. With ``mask`` [N, H, W], pixels outside it turn
    white, as VGGT's loader composites RGBA images on white.
    """
    from PIL import Image

    out = []
    for i, img in enumerate(np.asarray(images)):
        if mask is not None:
            img = np.where(np.asarray(mask[i], bool)[..., None], img, 255).astype(np.uint8)
        h, w = img.shape[:2]
        new_h = round(h * (img_size / w) / patch_size) * patch_size
        pil = Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).resize((img_size, new_h),
                                                                               Image.Resampling.BICUBIC)
        t = torch.from_numpy(np.asarray(pil, dtype=np.float32) / 255.0).permute(2, 0, 1)
        if new_h > img_size:
            top = (new_h - img_size) // 2
            t = t[:, top:top + img_size]
        out.append(t)
    return torch.stack(out)


# ----------------------------------------------------------------------------- checkpoints


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if path.is_dir():
        for name in ("model.safetensors", "model.pt", "model.pth", "pytorch_model.bin"):
            if (path / name).exists():
                path = path / name
                break
        else:
            raise TeacherLoadError(f"{path}: no model.safetensors or model.pt in this VGGT directory")
    if not path.exists():
        raise TeacherLoadError(f"{path}: VGGT checkpoint not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:  # read only the aggregator of a full model
                names = list(f.keys())
                if any(k.startswith("aggregator.") for k in names):
                    names = [k for k in names if k.startswith("aggregator.")]
                sd = {k: f.get_tensor(k) for k in names}
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any reader failure is the user's file
        msg = f"{path}: cannot read VGGT checkpoint ({type(e).__name__}: {e})".split("\n")[0]
        raise TeacherLoadError(msg) from None
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise TeacherLoadError(f"{path}: not a state dict of tensors")
    if any(k.startswith("aggregator.") for k in sd):  # full VGGT model: keep the aggregator only
        sd = {k[len("aggregator."):]: v for k, v in sd.items() if k.startswith("aggregator.")}
    return sd


def config_from_state_dict(sd: dict[str, torch.Tensor]) -> VGGTConfig:
    """Infer the architecture from tensor shapes (heads from the q-norm width; DINOv2 heads = width / 64)."""
    C = sd["camera_token"].shape[-1]
    count = lambda prefix: len({k.split(".")[prefix.count(".")] for k in sd if k.startswith(prefix)})  # noqa: E731
    patch = sd["patch_embed.patch_embed.proj.weight"].shape[-1]
    n_pos = sd["patch_embed.pos_embed"].shape[1] - 1
    qn = sd.get("frame_blocks.0.attn.q_norm.weight")
    dino_dim = sd["patch_embed.cls_token"].shape[-1]
    return VGGTConfig(
        img_size=int(round(math.sqrt(n_pos))) * patch, patch_size=patch, embed_dim=C,
        depth=count("frame_blocks."), num_heads=C // qn.shape[0] if qn is not None else max(1, C // 64),
        mlp_ratio=sd["frame_blocks.0.mlp.fc1.weight"].shape[0] / C,
        num_register_tokens=sd["register_token"].shape[2], qk_norm=qn is not None,
        dino_dim=dino_dim, dino_depth=count("patch_embed.blocks."), dino_heads=max(1, dino_dim // 64),
    )


def load_aggregator(path: str | Path, config: VGGTConfig | None = None) -> Aggregator:
    """Load an aggregator (or a full VGGT model, keeping ``aggregator.*``) with strict key matching."""
    path = Path(path)
    sd = _read_state_dict(path)
    try:
        cfg = config or config_from_state_dict(sd)
        model = Aggregator(cfg)
    except (KeyError, ValueError, ZeroDivisionError) as e:
        raise TeacherLoadError(f"{path}: not a VGGT aggregator checkpoint (cannot read its shape: {e})") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    if missing or unexpected:
        raise TeacherLoadError(f"{path}: VGGT keys do not match ({len(missing)} missing, e.g. {missing[:3]}; "
                               f"{len(unexpected)} unexpected, e.g. {unexpected[:3]})")
    bad = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise TeacherLoadError(f"{path}: VGGT shape mismatch at {bad[0]}: checkpoint {tuple(sd[bad[0]].shape)}, "
                               f"model {tuple(own[bad[0]].shape)}")
    model.load_state_dict(sd, strict=True)
    return model.eval()


# ----------------------------------------------------------------------------- the teacher


class VGGTTeacher:
    """Frozen VGGT features: ``canonical`` (three views, one sequence) and ``frames`` (each frame alone)."""

    def __init__(self, model: Aggregator, layers: Sequence[int] = (4, 11, 17, 23), device: str = "cpu",
                 batch_size: int = 8):
        if any(not 0 <= j < model.cfg.depth for j in layers):
            raise UserError(f"VGGT teacher layers {list(layers)} must lie in [0, {model.cfg.depth})")
        self.model = model.to(device).eval().requires_grad_(False)
        self.layers = tuple(layers)
        self.device = device
        self.batch_size = batch_size
        self.dim = 2 * model.cfg.embed_dim

    @torch.no_grad()
    def pooled(self, images: torch.Tensor) -> torch.Tensor:
        """[B, S, 3, H, W] in [0, 1] -> [B, J, 2C]: patch-mean per view, then mean over the S views."""
        outs = self.model(images.to(self.device), self.layers)
        start = self.model.cfg.patch_start_idx
        per_view = torch.stack([o[:, :, start:].mean(dim=2) for o in outs], dim=1)  # [B, J, S, 2C]
        return per_view.mean(dim=2).float().cpu()

    def _prep(self, rgb: np.ndarray, mask: np.ndarray | None) -> torch.Tensor:
        return preprocess(rgb, self.model.cfg.img_size, self.model.cfg.patch_size, mask)

    def canonical(self, rgb: np.ndarray, depth: np.ndarray | None = None, mask: np.ndarray | None = None) -> np.ndarray:
        """Three canonical views [3, S, S, 3] uint8 (mask [3, S, S]: background -> white) -> g [J, 2C] float32.

        VGGT sees RGB only; ``depth`` is accepted for the interface shared with the embedded default.
        """
        images = self._prep(rgb, mask)[None]  # [1, 3, 3, H, W]: the three views form one sequence
        return self.pooled(images)[0].numpy().astype(np.float32)

    def frames(self, frames: np.ndarray | list[np.ndarray], depth: np.ndarray | None = None,
               mask: np.ndarray | list[np.ndarray] | None = None) -> np.ndarray:
        """[N, H, W, 3] uint8 (or a list of crops of any size) -> [N, J, 2C] float32; each frame is its own
        sequence (S=1). ``depth`` is accepted for the interface shared with the embedded default."""
        from tqdm import tqdm

        same = len({np.shape(f) for f in frames}) <= 1
        step = self.batch_size if same else 1  # crops of different sizes go one at a time
        out = []
        for i in tqdm(range(0, len(frames), step), desc="vggt frames", disable=None, leave=False):
            m = None if mask is None else np.stack(mask[i:i + step])
            images = self._prep(np.stack(frames[i:i + step]), m)[:, None]  # [b, 1, 3, H, W]
            out.append(self.pooled(images))
        if not out:
            return np.zeros((0, len(self.layers), self.dim), np.float32)
        return torch.cat(out).numpy().astype(np.float32)


def load_vggt(path: str | Path, layers: Sequence[int] = (4, 11, 17, 23), device: str = "cpu") -> VGGTTeacher:
    """The VGGT teacher from a local checkpoint (file or directory holding model.safetensors / model.pt)."""
    return VGGTTeacher(load_aggregator(path), layers, device)


