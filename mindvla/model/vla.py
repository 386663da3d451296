"""Mind-VLA: a DreamVLA-style VLA (GPT-2 backbone, dream queries, DiT action head) plus object queries.

Token layout of one timestep t (S tokens; the window holds T <= model.history steps, t = 0 oldest):

    [text] [state] [cam_0 latents x n_lat] ... [cam_{C-1} latents] [cls_0] ... [cls_{C-1}]   observation
    [dream x n_dream] [object x n_object] [action x n_action]                                queries

Every token gets the learned embedding of its window step; observation tokens also a slot embedding;
queries are learned vectors per group. The 2-D attention mask (``attention_mask``) is

- observation tokens of step t see every observation token of steps <= t (block-causal over time;
  bidirectional inside a step) and never any query;
- dream and object queries of step t see the observation tokens of steps <= t and their own group at
  step t (queries inside a group see each other), never the other query group and never any query of a
  past step (DreamVLA: queries read observations only);
- action queries of step t see the observation tokens of steps <= t, the dream and object queries of
  step t and the other action queries of step t;
- no token sees a padded step (``valid`` False; padding precedes the episode start); a padded token
  sees only itself, so its output is defined but is never read by a valid token.

``object_queries=False`` gives the DreamVLA base model: no object-query tokens, parameters or head.
Layer j of ``align_layers`` is the output of block j (0-indexed), i.e. ``hidden_states[j + 1]``; its
"visual tokens" are every camera's resampler latents and CLS token of the step (mean-pooled for phi_j).
Frozen encoders (CLIP text, ViTMAE) load from their local paths and are left out of
:meth:`MindVLA.trainable_state_dict`.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import torch
import torch.nn as nn

from mindvla.config import InferConfig, ModelConfig
from mindvla.errors import UserError
from mindvla.model.dit import DiTActionHead
from mindvla.model.gpt import GPTBackbone, load_hf_gpt2
from mindvla.model.heads import DreamDecoder, GeoProjector, LatentHead
from mindvla.model.text import ClipTextEncoder, SmallTextEncoder
from mindvla.model.vision import VisionTokenizer

OBS, DREAM, OBJECT, ACTION = 0, 1, 2, 3  # token groups
HEADS = ("future", "latent", "geo")  # training-only heads (L_pred/L_dyn, L_tri, L_geo)


class BatchError(UserError):
    """A batch whose tensors do not match the model config."""


class WeightsError(UserError):
    """A state dict that does not fit the model."""


@dataclass
class VLAOutput:
    tokens: torch.Tensor  # [B, T, S, E] final (ln_f) outputs of every token
    hidden_states: list[torch.Tensor]  # n_layer + 1 of [B, T*S, E]; [j + 1] = block j output
    action_cond: torch.Tensor  # [B, T, n_action, E] action-query outputs (the DiT condition)
    latent_pred: torch.Tensor | None  # [B, T, 3, C, h, w] from the object queries (None without them or heads)
    geo_proj: list[torch.Tensor]  # J of [B, T, teacher_dim]: phi_j(mean visual tokens of layer j); [] if heads=False
    future_pred: torch.Tensor | None  # [B, T, n_cams, 3, H, W] frame t + future_offset (None if heads=False)


def step_layout(cfg: ModelConfig) -> tuple[list[int], dict[str, slice]]:
    """Group id of each of the S tokens of one step, and named slices into them."""
    n_cams, nl = len(cfg.cameras), cfg.n_resampler_latents
    n_obs = 2 + n_cams * (nl + 1)
    n_obj = cfg.n_object_queries if cfg.object_queries else 0
    groups = [OBS] * n_obs + [DREAM] * cfg.n_dream_queries + [OBJECT] * n_obj + [ACTION] * cfg.n_action_queries
    a, b, c = n_obs, n_obs + cfg.n_dream_queries, n_obs + cfg.n_dream_queries + n_obj
    slices = {
        "obs": slice(0, n_obs), "visual": slice(2, n_obs), "dream": slice(a, b), "object": slice(b, c),
        "action": slice(c, len(groups)),
    }
    return groups, slices


def attention_mask(cfg: ModelConfig, T: int, valid: torch.Tensor | None = None) -> torch.Tensor:
    """bool [B|1, 1, T*S, T*S], True where query token i may attend to key token j (see module doc)."""
    groups, _ = step_layout(cfg)
    S = len(groups)
    g = torch.tensor(groups).repeat(T)  # [N]
    t = torch.arange(T).repeat_interleave(S)  # [N]
    gi, gj = g[:, None], g[None, :]
    ti, tj = t[:, None], t[None, :]
    sees_obs = (gj == OBS) & (tj <= ti)
    same_step = ti == tj
    own_group = same_step & (gi == gj) & (gi != OBS)
    act_reads = same_step & (gi == ACTION) & ((gj == DREAM) | (gj == OBJECT))
    mask = (sees_obs | own_group | act_reads)[None]  # [1, N, N]
    if valid is not None:
        key_ok = valid.bool().repeat_interleave(S, dim=1)  # [B, N]
        mask = mask & key_ok[:, None, :]
    mask = mask | torch.eye(T * S, dtype=torch.bool)[None]
    return mask.unsqueeze(1)


class MindVLA(nn.Module):
    """The VLA over a window of observations; see the module docstring for tokens and mask."""

    def __init__(self, cfg: ModelConfig, action_dim: int, state_dim: int, vocab_size: int | None, *,
                 pretrained: bool = True, infer: InferConfig | None = None):
        """``pretrained=False`` skips the GPT-2 init from ``model.gpt2_path`` (weights come from a checkpoint);
        ``infer``: how actions are sampled (DDIM steps, guidance), default ``InferConfig()``."""
        infer = infer or InferConfig()
        super().__init__()
        self.cfg, self.action_dim, self.state_dim = cfg, action_dim, state_dim
        E = cfg.n_embd
        hidden = cfg.head_hidden or E
        groups, self.slices = step_layout(cfg)
        self.tokens_per_step = len(groups)
        n_obs = self.slices["obs"].stop
        # --- observation encoders ---
        if cfg.text == "clip":
            if not cfg.text_path:
                raise UserError("model.text='clip' needs model.text_path (a local CLIPTextModel dir)")
            self.text_encoder: nn.Module = ClipTextEncoder(cfg.text_path, E)
        else:
            if not vocab_size:
                raise UserError("model.text='small' needs the vocabulary size of the instruction tokenizer")
            self.text_encoder = SmallTextEncoder(vocab_size, E, cfg.max_text_tokens, n_head=cfg.n_head)
        self.state_proj = nn.Linear(state_dim, E)
        self.vision = VisionTokenizer(cfg.vision, cfg.vision_path, cfg.image_size, cfg.vision_width, E,
                                      cfg.n_resampler_latents, cfg.resampler_depth, cfg.n_head,
                                      cfg.vision_readout, cfg.vision_norm)
        # --- token embeddings and query groups ---
        self.step_emb = nn.Parameter(torch.randn(cfg.history, E) * 0.02)
        self.slot_emb = nn.Parameter(torch.randn(n_obs, E) * 0.02)
        self.dream_queries = nn.Parameter(torch.randn(cfg.n_dream_queries, E) * 0.02)
        self.object_queries = nn.Parameter(torch.randn(cfg.n_object_queries, E) * 0.02) if cfg.object_queries else None
        self.action_queries = nn.Parameter(torch.randn(cfg.n_action_queries, E) * 0.02)
        # --- backbone ---
        self.backbone = GPTBackbone(cfg.n_layer, cfg.n_head, E, cfg.dropout)
        if cfg.gpt2_path and pretrained:
            load_hf_gpt2(self.backbone, cfg.gpt2_path)
        # --- heads ---
        self.latent_head = LatentHead(cfg.n_object_queries, E, cfg.latent_shape, hidden) if cfg.object_queries else None
        self.geo_heads = nn.ModuleList(GeoProjector(E, hidden, cfg.teacher_dim) for _ in cfg.align_layers)
        self.dream_decoder = DreamDecoder(E, len(cfg.cameras), cfg.image_size, cfg.dream_patch, cfg.dream_dec_width,
                                          cfg.dream_dec_depth, n_head=max(1, cfg.dream_dec_width // 32))
        self.action_head = DiTActionHead(
            action_dim, cfg.chunk, E, cfg.n_action_queries, cfg.dit_width, cfg.dit_layers, n_head=cfg.dit_heads,
            train_steps=cfg.diffusion_train_steps, infer_steps=infer.ddim_steps,
            cond_dropout=cfg.cond_dropout, cfg_scale=infer.cfg_scale, prediction=cfg.diffusion_prediction,
            cond_norm=cfg.dit_cond_norm, t_bias=cfg.diffusion_t_bias, cond_skip=cfg.dit_cond_skip,
        )

    # ------------------------------------------------------------ tokens

    def _check(self, batch: dict[str, torch.Tensor]) -> None:
        c = self.cfg
        for key in ("images", "state", "text", "text_mask", "valid"):
            if key not in batch:
                raise BatchError(f"batch has no {key!r}")
        im = batch["images"]
        want = (len(c.cameras), 3, c.image_size, c.image_size)
        if im.dim() != 6 or tuple(im.shape[2:]) != want:
            raise BatchError(f"batch images have shape {list(im.shape)}, expected [B, T, {', '.join(map(str, want))}]")
        if im.shape[1] > c.history:
            raise BatchError(f"batch window has {im.shape[1]} steps, model.history is {c.history}")
        if batch["state"].shape[-1] != self.state_dim:
            raise BatchError(f"batch state has {batch['state'].shape[-1]} dims, the model was built for "
                             f"{self.state_dim}")

    def embed(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Input tokens [B, T, S, E] of a window (observations encoded, queries appended)."""
        self._check(batch)
        im = batch["images"]
        B, T, C = im.shape[:3]
        E = self.cfg.n_embd
        text = self.text_encoder(batch["text"], batch["text_mask"].bool())  # [B, E]
        lat, cls = self.vision(im.flatten(0, 2))  # [B*T*C, nl, E], [B*T*C, E]
        lat = lat.view(B, T, C * lat.shape[1], E)
        cls = cls.view(B, T, C, E)
        st = batch["state"].to(lat.dtype)
        state = self.state_proj(st)  # [B, T, E]
        obs = torch.cat([text[:, None, None].expand(B, T, 1, E), state[:, :, None], lat, cls], dim=2)
        obs = obs + self.slot_emb
        groups = [self.dream_queries] + ([self.object_queries] if self.object_queries is not None else [])
        queries = torch.cat(groups + [self.action_queries], dim=0).expand(B, T, -1, -1)
        return torch.cat([obs, queries], dim=2) + self.step_emb[:T, None]

    # ------------------------------------------------------------ forward

    def forward(self, batch: dict[str, torch.Tensor], heads: bool | Collection[str] = True) -> VLAOutput:
        """One pass over the window; ``heads=False`` (inference) skips the training-only heads: the future-frame
        decoder (``"future"``), the object queries' latent head (``"latent"``) and the L_geo projectors
        (``"geo"``); a collection of those names runs only the named ones (the objectives that are on)."""
        want = set(HEADS if heads is True else () if heads is False else heads)
        if want - set(HEADS):
            raise ValueError(f"unknown heads {sorted(want - set(HEADS))}; known: {', '.join(HEADS)}")
        x = self.embed(batch)
        B, T, S, E = x.shape
        valid = batch["valid"].bool()
        mask = attention_mask(self.cfg, T, valid).to(x.device)
        final, hidden = self.backbone(x.flatten(1, 2), mask)
        tokens = final.view(B, T, S, E)
        sl = self.slices
        latent, geo, future = None, [], None  # training-only heads; at inference only the queries' tokens remain
        if "latent" in want and self.latent_head is not None:
            latent = self.latent_head(tokens[:, :, sl["object"]])
        if "geo" in want:
            geo = [head(hidden[j + 1].view(B, T, S, E)[:, :, sl["visual"]])
                   for head, j in zip(self.geo_heads, self.cfg.align_layers)]
        if "future" in want:
            future = self.dream_decoder(tokens[:, :, sl["dream"]].flatten(0, 1)).unflatten(0, (B, T))
        return VLAOutput(tokens=tokens, hidden_states=hidden, action_cond=tokens[:, :, sl["action"]],
                         latent_pred=latent, geo_proj=geo, future_pred=future)

    def last_action_cond(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B, n_action, E] action-query outputs of the window's last step, computing no query of a past
        step: observation tokens never attend to queries and queries never to a past step's queries, so
        no token the result depends on reads them. Equals ``forward(batch).action_cond[:, -1]``."""
        x = self.embed(batch)
        B, T, S, E = x.shape
        n_obs = self.slices["obs"].stop
        idx = torch.arange(T * S).view(T, S)
        keep = torch.cat([idx[:, :n_obs].flatten(), idx[-1, n_obs:]]).to(x.device)
        mask = attention_mask(self.cfg, T, batch["valid"].bool()).to(x.device)
        mask = mask[:, :, keep][:, :, :, keep]
        final, _ = self.backbone(x.flatten(1, 2)[:, keep], mask)
        return final[:, -self.cfg.n_action_queries:]

    @torch.no_grad()
    def sample_actions(self, batch_obs: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                       cfg_scale: float | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised action chunk [B, chunk, A] for the last valid step of each window (DDIM + CFG);
        ``noise`` [B, chunk, A] is the diffusion's starting sample (else drawn from ``generator``)."""
        was_training = self.training
        self.eval()
        try:
            valid = batch_obs["valid"].bool()
            if not valid.any(1).all():
                raise BatchError("sample_actions: a window has no valid step")
            if valid[:, -1].all():  # the policy's windows: padding precedes the episode start
                cond = self.last_action_cond(batch_obs)
            else:
                out = self(batch_obs, heads=False)
                last = valid.shape[1] - 1 - valid.flip(1).long().argmax(1)  # [B]
                cond = out.action_cond[torch.arange(valid.shape[0]), last]  # [B, n_action, E]
            return self.action_head.sample(cond, generator=generator, cfg_scale=cfg_scale, noise=noise)
        finally:
            self.train(was_training)

    # ------------------------------------------------------------ weights

    def frozen_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes of the frozen encoders (loaded from their paths, never saved)."""
        out = []
        if isinstance(self.text_encoder, ClipTextEncoder):
            out.append("text_encoder.clip.")
        if self.cfg.vision == "mae":
            out.append("vision.encoder.mae.")
        return tuple(out)

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the state dict except the frozen encoders'."""
        skip = self.frozen_prefixes()
        return {k: v for k, v in self.state_dict().items() if not (skip and k.startswith(skip))}

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
        """Inverse of :meth:`trainable_state_dict`; missing, unexpected or mis-shaped keys are an error."""
        own = self.trainable_state_dict()
        missing = sorted(set(own) - set(state))
        extra = sorted(set(state) - set(own))
        if missing or extra:
            raise WeightsError(f"{source}: weights do not fit the model (missing {missing[:3]}, "
                               f"unexpected {extra[:3]})")
        bad = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
        if bad:
            raise WeightsError(f"{source}: {bad[0]} has shape {list(state[bad[0]].shape)}, the model needs "
                               f"{list(own[bad[0]].shape)}")
        self.load_state_dict(state, strict=False)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]
