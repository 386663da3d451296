"""SAM 3 text-prompted instance candidates (``transformers.Sam3Model``, from a local directory).

``Sam3Processor`` needs torchvision, so the image is prepared by hand as ``Sam3ImageProcessor`` does:
bilinear resize to ``image_size`` square (1008 for facebook/sam3), [0, 1], mean/std 0.5; text is
tokenised to ``max_position_embeddings`` tokens (32). Scores are ``sigmoid(pred_logits) *
sigmoid(presence_logit)`` and masks ``sigmoid(pred_masks)`` resized (bilinear) to the frame and
thresholded at 0.5, as ``post_process_instance_segmentation``. The vision features are computed once
per frame and reused for every prompt. Each phrase is also prompted by its generic category (the head
noun, ``category_prompt``) with a low score threshold, so candidates are over- rather than under-found;
ranking happens downstream (CLIP, geometry).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mindvla.teachers.vggt import TeacherLoadError, load_failure

_ARTICLES = {"the", "a", "an", "this", "that", "some"}


def category_prompt(phrase: str) -> str:
    """The generic category of a target phrase: its last word ("the black bowl" -> "bowl")."""
    words = [w for w in phrase.lower().replace("_", " ").split() if w not in _ARTICLES]
    return words[-1] if words else phrase


class Sam3Segmenter:
    """``segment(frame [H, W, 3] uint8, prompts) -> [(mask [H, W] bool, score, prompt), ...]`` by score."""

    def __init__(self, model, tokenizer, device: str = "cpu"):
        self.model = model.to(device).eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.device = device
        self.image_size = int(model.config.vision_config.backbone_config.image_size)
        self.max_len = int(model.config.text_config.max_position_embeddings)

    def _pixels(self, frame: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(frame, dtype=np.uint8)).permute(2, 0, 1)[None].float() / 255.0
        x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False,
                          antialias=True)
        return ((x - 0.5) / 0.5).to(self.device, self.model.dtype)

    @torch.no_grad()
    def segment(self, frame: np.ndarray, prompts: list[str], threshold: float = 0.1, mask_threshold: float = 0.5,
                generic: bool = True) -> list[tuple[np.ndarray, float, str]]:
        H, W = frame.shape[:2]
        texts = list(dict.fromkeys(list(prompts) + ([category_prompt(p) for p in prompts] if generic else [])))
        vision = self.model.get_vision_features(pixel_values=self._pixels(frame))
        found: list[tuple[np.ndarray, float, str]] = []
        for text in texts:
            tok = self.tokenizer([text], padding="max_length", truncation=True, max_length=self.max_len,
                                 return_tensors="pt").to(self.device)
            out = self.model(vision_embeds=vision, input_ids=tok["input_ids"], attention_mask=tok["attention_mask"])
            scores = out.pred_logits[0].float().sigmoid()
            if out.presence_logits is not None:
                scores = scores * out.presence_logits[0].float().sigmoid()
            keep = torch.nonzero(scores > threshold).flatten()
            if len(keep) == 0:
                continue
            masks = F.interpolate(out.pred_masks[0, keep][None].float().sigmoid(), size=(H, W), mode="bilinear",
                                  align_corners=False)[0] > mask_threshold
            for m, s in zip(masks.cpu().numpy(), scores[keep].cpu().tolist()):
                found.append((m, float(s), text))
        return sorted(found, key=lambda t: -t[1])


def load_sam3(path: str | Path, device: str = "cpu") -> Sam3Segmenter:
    from transformers import AutoTokenizer, Sam3Model

    path = Path(path)
    if not path.is_dir():
        raise TeacherLoadError(f"{path}: SAM 3 directory not found")
    try:
        model = Sam3Model.from_pretrained(str(path), local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except Exception as e:  # noqa: BLE001 - whatever transformers raises, it is the user's directory
        raise load_failure(path, "Sam3Model directory with a tokenizer", e) from None
    return Sam3Segmenter(model, tokenizer, device)
