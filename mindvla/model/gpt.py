"""GPT-2 style transformer backbone that takes token embeddings and a custom 2-D attention mask.

Module names mirror Hugging Face ``GPT2Model`` (``h.{i}.ln_1``, ``attn.c_attn``, ``attn.c_proj``,
``ln_2``, ``mlp.c_fc``, ``mlp.c_proj``, ``ln_f``) so that :func:`load_hf_gpt2` can copy a local
GPT-2 checkpoint block by block (HF stores ``Conv1D`` weights as ``[in, out]``; they are transposed).
Token and position embeddings are not part of the backbone: the VLA builds its own tokens.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from mindvla.errors import UserError


class GPT2LoadError(UserError):
    """A local GPT-2 directory that cannot initialise this backbone."""


class SelfAttention(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.c_attn = nn.Linear(n_embd, 3 * n_embd)
        self.c_proj = nn.Linear(n_embd, n_embd)
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        B, N, E = x.shape  # mask: bool [B or 1, 1, N, N], True = may attend
        q, k, v = self.c_attn(x).split(E, dim=2)
        q, k, v = (z.view(B, N, self.n_head, E // self.n_head).transpose(1, 2) for z in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, N, E)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, n_embd: int, dropout: float):
        super().__init__()
        self.c_fc = nn.Linear(n_embd, 4 * n_embd)
        self.c_proj = nn.Linear(4 * n_embd, n_embd)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x), approximate="tanh")))


class Block(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, dropout)
        self.ln_2 = nn.LayerNorm(n_embd)
        self.mlp = MLP(n_embd, dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        return x + self.mlp(self.ln_2(x))


class GPTBackbone(nn.Module):
    """Pre-LN GPT-2 blocks over given embeddings; returns every layer's hidden states."""

    def __init__(self, n_layer: int, n_head: int, n_embd: int, dropout: float = 0.0):
        super().__init__()
        self.n_layer, self.n_head, self.n_embd = n_layer, n_head, n_embd
        self.drop = nn.Dropout(dropout)
        self.h = nn.ModuleList(Block(n_embd, n_head, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(n_embd)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * n_layer))

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x [B, N, E], mask bool [B|1, 1, N, N] -> (ln_f(last) [B, N, E], hidden [n_layer + 1] of [B, N, E]).

        ``hidden[0]`` is the input, ``hidden[j + 1]`` the output of block j (0-indexed), before ln_f.
        """
        x = self.drop(x)
        hidden = [x]
        for block in self.h:
            x = block(x, mask)
            hidden.append(x)
        return self.ln_f(x), hidden


def load_hf_gpt2(backbone: GPTBackbone, path: str | Path) -> None:
    """Copy the blocks and ln_f of a local HF ``GPT2Model`` dir into ``backbone`` (shapes must match)."""
    path = Path(path)
    if not path.is_dir():
        raise GPT2LoadError(f"{path}: model.gpt2_path is not a directory")
    from transformers import GPT2Model

    try:
        hf = GPT2Model.from_pretrained(str(path))
    except (OSError, ValueError) as e:
        raise GPT2LoadError(f"{path}: cannot load a GPT2Model ({str(e).splitlines()[0]})") from None
    c = hf.config
    if (c.n_layer, c.n_embd, c.n_head) != (backbone.n_layer, backbone.n_embd, backbone.n_head):
        raise GPT2LoadError(
            f"{path}: GPT-2 has {c.n_layer} layers x {c.n_embd} ({c.n_head} heads), the config asks for "
            f"{backbone.n_layer} x {backbone.n_embd} ({backbone.n_head} heads)"
        )
    src = hf.state_dict()
    dst = {}
    for name in backbone.state_dict():
        w = src[name]
        if name.endswith(".weight") and any(k in name for k in ("c_attn", "c_proj", "c_fc")):
            w = w.t()  # HF Conv1D stores [in, out]
        dst[name] = w
    backbone.load_state_dict(dst)
