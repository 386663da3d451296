"""Instruction tokenizers and text encoders: one pooled text embedding per instruction.

- ``text="small"`` (tiny preset): :class:`WordTokenizer` (vocabulary built from the data's
  instructions, saved as JSON in the run dir) + :class:`SmallTextEncoder` (trainable embedding,
  one transformer layer, masked mean pool).
- ``text="clip"`` (paper preset, DreamVLA): a frozen ``transformers.CLIPTextModel`` and its
  tokenizer from a local dir (``model.text_path``); the pooled (EOS) output is projected.
  Hub weights are not available here; tests use a tiny random CLIP saved with ``save_pretrained``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from mindvla.errors import UserError
from mindvla.runs import atomic_write_text


class TextModelError(UserError):
    """A tokenizer file or text-model directory that cannot be used."""


_WORD = re.compile(r"[a-z0-9]+")


class WordTokenizer:
    """Lower-cased alphanumeric words; id 0 = <pad>, 1 = <unk>. Saved/loaded as JSON."""

    PAD, UNK = 0, 1

    def __init__(self, words: list[str]):
        self.words = ["<pad>", "<unk>"] + [w for w in words if w not in ("<pad>", "<unk>")]
        self.index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def build(cls, texts: Iterable[str]) -> WordTokenizer:
        """A vocabulary of every word in ``texts``, sorted (deterministic)."""
        return cls(sorted({w for t in texts for w in _WORD.findall(t.lower())}))

    @property
    def vocab_size(self) -> int:
        return len(self.words)

    def encode(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """texts -> (ids long [B, max_len], mask bool [B, max_len]); longer texts are truncated."""
        ids = torch.zeros(len(texts), max_len, dtype=torch.long)
        for b, t in enumerate(texts):
            toks = [self.index.get(w, self.UNK) for w in _WORD.findall(t.lower())][:max_len]
            ids[b, : len(toks)] = torch.tensor(toks, dtype=torch.long)
        return ids, ids != self.PAD

    def to_json(self) -> str:
        return json.dumps({"type": "word", "words": self.words[2:]}, indent=1)

    @classmethod
    def from_json(cls, text: str, source: str = "tokenizer") -> WordTokenizer:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise TextModelError(f"{source}: not valid JSON ({e.msg})") from None
        if not isinstance(data, dict) or data.get("type") != "word" or not isinstance(data.get("words"), list):
            raise TextModelError(f"{source}: not a word-tokenizer file (needs type='word' and a words list)")
        return cls([str(w) for w in data["words"]])

    def save(self, path: str | Path) -> None:

        atomic_write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> WordTokenizer:
        path = Path(path)
        if not path.is_file():
            raise TextModelError(f"{path}: tokenizer file not found")
        return cls.from_json(path.read_text(), source=str(path))


class ClipTokenizer:
    """The CLIP tokenizer from a local dir, with the same ``encode`` as :class:`WordTokenizer`."""

    def __init__(self, path: str | Path):
        from transformers import CLIPTokenizer

        path = Path(path)
        if not path.is_dir():
            raise TextModelError(f"{path}: model.text_path is not a directory")
        try:
            self.tok = CLIPTokenizer.from_pretrained(str(path))
        except (OSError, ValueError) as e:
            raise TextModelError(f"{path}: cannot load a CLIPTokenizer ({str(e).splitlines()[0]})") from None

    @property
    def vocab_size(self) -> int:
        return len(self.tok)

    def encode(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        enc = self.tok(texts, padding="max_length", truncation=True, max_length=max_len, return_tensors="pt")
        return enc["input_ids"].long(), enc["attention_mask"].bool()


def make_tokenizer(text: str, text_path: str | None, instructions: Iterable[str]) -> WordTokenizer | ClipTokenizer:
    """``text="small"``: build a vocabulary from ``instructions``; ``"clip"``: load from ``text_path``."""
    if text == "clip":
        if not text_path:
            raise TextModelError("model.text='clip' needs model.text_path (a local CLIPTextModel dir)")
        return ClipTokenizer(text_path)
    return WordTokenizer.build(instructions)


def load_tokenizer(cfg: Any, run_dir: str | Path) -> WordTokenizer | ClipTokenizer:
    """The tokenizer a run trained with: CLIP's from ``cfg.text_path``, else the run's ``tokenizer.json``
    (``cfg``: the run's ModelConfig)."""
    if cfg.text == "clip":
        return make_tokenizer("clip", cfg.text_path, [])
    return WordTokenizer.load(Path(run_dir) / "tokenizer.json")


class SmallTextEncoder(nn.Module):
    """Trainable: embedding + learned positions + one transformer layer + masked mean -> [B, E]."""

    def __init__(self, vocab_size: int, n_embd: int, max_len: int, n_head: int = 4):
        super().__init__()
        self.tok = nn.Embedding(vocab_size, n_embd)
        self.pos = nn.Parameter(torch.zeros(max_len, n_embd))
        self.layer = nn.TransformerEncoderLayer(n_embd, n_head, 2 * n_embd, dropout=0.0, batch_first=True,
                                                norm_first=True)
        self.ln = nn.LayerNorm(n_embd)

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        L = ids.shape[1]  # ids/mask [B, L]
        x = self.tok(ids) + self.pos[:L]
        m = mask.clone()
        m[:, 0] |= ~mask.any(1)  # an empty instruction still attends to one (pad) token
        x = self.layer(x, src_key_padding_mask=~m)
        w = m.float().unsqueeze(-1)
        return self.ln((x * w).sum(1) / w.sum(1))  # [B, E]


class ClipTextEncoder(nn.Module):
    """Frozen ``CLIPTextModel`` from a local dir; pooled output -> linear -> [B, E]."""

    def __init__(self, path: str | Path, n_embd: int):
        super().__init__()
        from transformers import CLIPTextModel

        path = Path(path)
        if not path.is_dir():
            raise TextModelError(f"{path}: model.text_path is not a directory")
        try:
            self.clip = CLIPTextModel.from_pretrained(str(path))
        except (OSError, ValueError) as e:
            raise TextModelError(f"{path}: cannot load a CLIPTextModel ({str(e).splitlines()[0]})") from None
        self.clip.requires_grad_(False).eval()
        self.proj = nn.Linear(self.clip.config.hidden_size, n_embd)

    def train(self, mode: bool = True) -> ClipTextEncoder:
        super().train(mode)
        self.clip.eval()  # frozen: never dropout
        return self

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            pooled = self.clip(input_ids=ids, attention_mask=mask.long()).pooler_output  # [B, Dc]
        return self.proj(pooled)
