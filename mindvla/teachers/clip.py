"""CLIP crop <-> phrase similarity (``transformers.CLIPModel`` + its tokenizer, from a local directory).

Used to rank candidate instances of a parsed target phrase. Images are preprocessed by hand with torch,
as ``CLIPImageProcessor`` does: shortest side resized to ``vision_config.image_size`` (bicubic,
antialiased), centre crop, [0, 1], CLIP mean/std. Phrases are wrapped in ``template``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mindvla.teachers.vggt import TeacherLoadError, load_failure

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _features(out) -> torch.Tensor:
    # transformers 5 returns a ModelOutput whose pooler_output is the projected embedding
    return out.pooler_output if hasattr(out, "pooler_output") else out


def clip_preprocess(crops: list[np.ndarray], size: int) -> torch.Tensor:
    """HxWx3 uint8 crops -> [N, 3, size, size] normalised pixel values."""
    out = []
    for c in crops:
        x = torch.from_numpy(np.ascontiguousarray(c, dtype=np.uint8)).permute(2, 0, 1)[None].float() / 255.0
        h, w = x.shape[-2:]
        s = size / min(h, w)
        nh, nw = max(size, round(h * s)), max(size, round(w * s))
        x = F.interpolate(x, size=(nh, nw), mode="bicubic", antialias=True, align_corners=False).clamp(0, 1)
        top, left = (nh - size) // 2, (nw - size) // 2
        out.append(x[0, :, top:top + size, left:left + size])
    x = torch.stack(out)
    return (x - torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD).view(1, 3, 1, 1)


class ClipRanker:
    """``similarity(crops, phrases) -> [N, P]`` cosine similarities of image and text embeddings."""

    def __init__(self, model, tokenizer, device: str = "cpu", template: str = "a photo of {}."):
        self.model = model.to(device).eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.device = device
        self.template = template
        self.image_size = int(model.config.vision_config.image_size)
        self.max_len = int(model.config.text_config.max_position_embeddings)

    @torch.no_grad()
    def similarity(self, crops: list[np.ndarray], phrases: list[str]) -> np.ndarray:
        """Cosine similarity [N, P] float32; an empty (zero-area) crop scores -1 against every phrase."""
        if not crops or not phrases:
            return np.zeros((len(crops), len(phrases)), np.float32)
        empty = np.array([np.asarray(c).size == 0 for c in crops])
        crops = [np.zeros((1, 1, 3), np.uint8) if e else c for c, e in zip(crops, empty)]
        pix = clip_preprocess(crops, self.image_size).to(self.device, self.model.dtype)
        img = _features(self.model.get_image_features(pixel_values=pix))
        tok = self.tokenizer([self.template.format(p) for p in phrases], padding=True, truncation=True,
                             max_length=self.max_len, return_tensors="pt").to(self.device)
        txt = _features(self.model.get_text_features(input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]))
        sim = (F.normalize(img.float(), dim=-1) @ F.normalize(txt.float(), dim=-1).T).cpu().numpy()
        sim[empty] = -1.0
        return sim


def load_clip(path: str | Path, device: str = "cpu") -> ClipRanker:
    from transformers import AutoTokenizer, CLIPModel

    path = Path(path)
    if not path.is_dir():
        raise TeacherLoadError(f"{path}: CLIP directory not found")
    try:
        model = CLIPModel.from_pretrained(str(path), local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except Exception as e:  # noqa: BLE001 - whatever transformers raises, it is the user's directory
        raise load_failure(path, "CLIPModel directory with a tokenizer", e) from None
    return ClipRanker(model, tokenizer, device)
