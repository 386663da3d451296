"""The policy API evaluation uses: a trained run directory behind ``reset`` and ``act``.

    policy = load_policy("runs/tiny_a6", device="cpu")
    policy.reset(batch_size=len(envs))
    actions = policy.act([env_obs_0, env_obs_1, ...])   # [B, action_dim], raw units

Each observation dict is a simulator observation (``mindvla/sims/base.py``): ``agentview_rgb`` and
``eye_in_hand_rgb`` ``[H, W, 3]`` uint8 upright at any size (resized exactly as the demos were),
``state`` float ``[S]`` raw (normalised here with the run's ``stats.json``) and ``language``. Every
environment keeps its own history window (padded before its episode start, as in training). Without
temporal ensembling the policy predicts a chunk and executes it, re-planning when it is used up (or when
the instruction changes, as in a CALVIN-style chain); with ``infer.temporal_ensemble`` it predicts a
chunk every step and executes the exponentially weighted mean of every chunk covering the step
(ACT: weight exp(-ENSEMBLE_K * i), i = 0 for the oldest chunk). Normalised actions are clipped to
[-1, 1] (the training range) before they are unnormalised.

Randomness is per episode: each environment slot has its own ``torch.Generator``, reseeded by
``reset_env(i, seed)`` at the start of every episode (the harness passes a seed derived from the plan
entry), and each slot's diffusion noise is drawn from its own generator. An episode's actions therefore
depend on its plan entry alone, not on which episodes ran before or beside it (worker count, shards,
resume). For the same reason ``row_invariant`` (default on CPU) runs the network on one environment's
window at a time: CPU kernels round a batch of one differently from a larger batch (measured: 4e-7 in
the action condition), which after a few hundred closed-loop steps is a different episode. On a GPU
the default batches all environments into one forward pass (faster; layout-invariance is then not
promised).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mindvla import config as C
from mindvla import runs
from mindvla.data.dataset import resize_images
from mindvla.data.normalize import Stats, load_stats
from mindvla.errors import UserError
from mindvla.model.text import WordTokenizer, load_tokenizer
from mindvla.runs import RunError
from mindvla.train import build_model

ENSEMBLE_K = 0.01  # temporal-ensembling weight decay (ACT's default)


class PolicyError(UserError, ValueError):
    """An observation the policy cannot use; one line naming the environment and the key."""


@dataclass
class Slot:
    """One environment's episode: its history window, planned actions and sampler."""

    hist: deque  # (images [n_cams, 3, s, s], normalised state) per step, at most model.history
    gen: torch.Generator  # the diffusion noise of this episode
    queue: list[np.ndarray] = field(default_factory=list)  # normalised actions still to execute
    chunks: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (start step, chunk) for ensembling
    lang: str | None = None  # the instruction seen last
    t: int = 0  # steps acted in this episode


class Policy:
    """A trained model, its statistics and tokenizer, with one ``Slot`` (history window, sampler) per
    environment. ``act`` serves a batch of environments step by step; ``observe`` + ``plan`` serve callers
    that execute whole chunks themselves (the policy server)."""

    def __init__(self, model: torch.nn.Module, cfg: C.Config, stats: Stats, tokenizer: Any, run_dir: Path,
                 checkpoint: Path, device: str = "cpu", seed: int = 0, row_invariant: bool | None = None):
        self.model = model.eval()
        self.config = cfg
        self.stats = stats
        self.tokenizer = tokenizer
        self.run_dir = run_dir
        self.checkpoint = checkpoint
        self.checkpoint_hash = runs.file_sha256(checkpoint / "model.safetensors")
        self.device = torch.device(device)
        self.seed = seed
        self.row_invariant = self.device.type == "cpu" if row_invariant is None else row_invariant
        self.action_dim = stats.action_dim
        self.state_dim = stats.state_dim
        self._text_cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self.slots: list[Slot] = []
        self.batch_size = 0

    # --- episode bookkeeping
    def new_slot(self, seed: int) -> Slot:
        """A fresh episode whose diffusion noise is drawn from ``seed``."""
        return Slot(hist=deque(maxlen=self.config.model.history), gen=torch.Generator().manual_seed(int(seed)))

    def reset(self, batch_size: int) -> None:
        """Start ``batch_size`` new episodes: empty histories and action queues, slot i's sampler seeded
        with (``seed``, i) until ``reset_env`` gives it its episode's seed."""
        self.batch_size = batch_size
        self.slots = [self.new_slot(self.seed * 1_000_003 + i) for i in range(batch_size)]

    def reset_env(self, i: int, seed: int | None = None) -> None:
        """Start a new episode in environment ``i`` only; ``seed`` reseeds its sampler."""
        if seed is not None:
            self.slots[i] = self.new_slot(seed)
        else:
            self.slots[i] = Slot(hist=deque(maxlen=self.config.model.history), gen=self.slots[i].gen)

    def _text(self, language: str) -> tuple[torch.Tensor, torch.Tensor]:
        if language not in self._text_cache:
            ids, mask = self.tokenizer.encode([language], self.config.model.max_text_tokens)
            self._text_cache[language] = (ids[0], mask[0])
        return self._text_cache[language]

    def _images(self, obs: dict[str, Any], who: str) -> torch.Tensor:
        """The observation's cameras as ``[n_cams, 3, s, s]`` in [0, 1], resized as the demos were."""
        m = self.config.model
        cams = []
        for cam in m.cameras:
            if cam not in obs:
                raise PolicyError(f"observation of {who} has no {cam!r} (model.cameras: {', '.join(m.cameras)})")
            img = np.asarray(obs[cam])
            if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                raise PolicyError(f"observation of {who}: {cam} must be [H, W, 3] uint8, got "
                                  f"{list(img.shape)} {img.dtype}")
            cams.append(resize_images(img[None], m.image_size)[0])
        return torch.from_numpy(np.stack(cams)).permute(0, 3, 1, 2).float().div_(255.0)

    def observe(self, slot: Slot, obs: dict[str, Any], who: str = "env 0") -> None:
        """Append one observation to ``slot``'s history (a new instruction drops its planned actions). An
        observation without camera images (a frame ``needs_frame`` said is not read) keeps the last images."""
        unrendered = not any(cam in obs for cam in self.config.model.cameras)
        if unrendered and slot.hist and not self._reads_every_frame():
            imgs = slot.hist[-1][0]
        else:
            imgs = self._images(obs, who)
        if "state" not in obs:
            raise PolicyError(f"observation of {who} has no 'state'")
        state = np.asarray(obs["state"], np.float32).reshape(-1)
        if state.shape[0] != self.state_dim:
            raise PolicyError(f"observation of {who}: state has {state.shape[0]} dims, the run was trained on "
                              f"{self.state_dim}")
        if not np.isfinite(state).all():
            raise PolicyError(f"observation of {who}: state has non-finite values")
        lang = str(obs.get("language", ""))
        if slot.lang is not None and lang != slot.lang:
            slot.queue, slot.chunks = [], []  # a new instruction (CALVIN-style chain): re-plan now
        slot.lang = lang
        slot.hist.append((imgs, torch.from_numpy(self.stats.state.normalize(state))))

    def _reads_every_frame(self) -> bool:
        return self.config.model.history > 1 or self.config.infer.temporal_ensemble

    def needs_frame(self, i: int) -> bool:
        """Whether environment ``i``'s next observation is read: with a one-step history and a chunk still
        executing it is not (the next plan reads a later frame), so the harness may skip rendering it."""
        return self._reads_every_frame() or not self.slots[i].queue

    def _window(self, slots: list[Slot]) -> dict[str, torch.Tensor]:
        T = self.config.model.history
        images, states, valid, text, tmask = [], [], [], [], []
        for slot in slots:
            h = list(slot.hist)
            pad = T - len(h)
            h = [h[0]] * pad + h  # padding repeats the first frame, as in training
            images.append(torch.stack([x[0] for x in h]))
            states.append(torch.stack([x[1] for x in h]))
            valid.append(torch.arange(T) >= pad)
            ids, mask = self._text(slot.lang)
            text.append(ids)
            tmask.append(mask)
        batch = {"images": torch.stack(images), "state": torch.stack(states), "valid": torch.stack(valid),
                 "text": torch.stack(text), "text_mask": torch.stack(tmask)}
        return {k: v.to(self.device) for k, v in batch.items()}

    @torch.no_grad()
    def plan(self, slots: list[Slot]) -> np.ndarray:
        """Normalised action chunks ``[len(slots), chunk, A]`` for the slots' current windows: each slot's noise
        from its own generator; one forward pass per slot when ``row_invariant``, else one for all."""
        head = self.model.action_head
        noise = torch.stack([torch.randn(head.chunk, head.action_dim, generator=s.gen) for s in slots])
        groups = [[j] for j in range(len(slots))] if self.row_invariant else [list(range(len(slots)))]
        return np.concatenate([
            self.model.sample_actions(self._window([slots[j] for j in g]), noise=noise[g]).float().cpu().numpy()
            for g in groups])

    def unnormalize(self, slot: Slot, actions: np.ndarray) -> np.ndarray:
        """Normalised actions ``[..., A]`` -> raw units (clipped to [-1, 1], the training range, first)."""
        return self.stats.action_for(slot.lang).unnormalize(np.clip(actions, -1.0, 1.0)).astype(np.float32)

    # --- acting
    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        """One action per environment, ``[B, action_dim]`` float32 in raw (unnormalised) units."""
        if self.batch_size == 0:
            self.reset(len(obs_batch))
        if len(obs_batch) != self.batch_size:
            raise PolicyError(f"act got {len(obs_batch)} observations, reset was for {self.batch_size}")
        for i, obs in enumerate(obs_batch):
            self.observe(self.slots[i], obs, f"env {i}")
        ensemble = self.config.infer.temporal_ensemble
        todo = [s for s in self.slots if ensemble or not s.queue]
        if todo:
            for slot, chunk in zip(todo, self.plan(todo)):
                if ensemble:
                    slot.chunks.append((slot.t, chunk))
                else:
                    slot.queue = list(chunk)
        out = np.empty((self.batch_size, self.action_dim), np.float32)
        for i, slot in enumerate(self.slots):
            if ensemble:
                t = slot.t
                slot.chunks = [(s, c) for s, c in slot.chunks if s <= t < s + len(c)]
                w = np.exp(-ENSEMBLE_K * np.arange(len(slot.chunks)))
                a = sum(wk * c[t - s] for wk, (s, c) in zip(w, slot.chunks)) / w.sum()
            else:
                a = slot.queue.pop(0)
            slot.t += 1
            # the head is trained on [-1, 1]; clip before unnormalising so no action leaves the demos' range
            out[i] = self.unnormalize(slot, a)
        return out


def resolve_checkpoint(run_dir: Path, checkpoint: str | Path | None) -> Path:
    """``None`` = the run's ``last``; a name like ``step_500``; or a checkpoint directory path."""
    if checkpoint is None:
        ckpt = runs.latest_checkpoint(run_dir)
        if ckpt is None:
            raise RunError(f"{run_dir}: no checkpoint yet (no 'last' file)")
        return ckpt
    p = Path(checkpoint)
    if not p.is_dir() and (run_dir / "checkpoints" / str(checkpoint)).is_dir():
        p = run_dir / "checkpoints" / str(checkpoint)
    if not p.is_dir():
        raise RunError(f"{p}: no such checkpoint directory")
    return p


def load_policy(run_dir: str | Path, device: str = "cpu", checkpoint: str | Path | None = None,
                seed: int = 0) -> Policy:
    """The policy of a run directory (its ``last`` checkpoint unless ``checkpoint`` is given).

    Missing or corrupt config, statistics, tokenizer or weights raise a one-line RunError/UserError;
    normalisation statistics are never skipped. ``seed`` seeds each slot's sampler at ``reset`` (the harness
reseeds it per episode with ``reset_env``).
    """

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    cfg_file = run_dir / "config.json"
    if not cfg_file.exists():
        raise RunError(f"{cfg_file}: missing (not a mindvla run directory)")
    cfg = C.load_config(cfg_file)
    stats = load_stats(run_dir / "stats.json")
    tokenizer = load_tokenizer(cfg.model, run_dir)
    ckpt = resolve_checkpoint(run_dir, checkpoint)
    tensors, _, _ = runs.load_checkpoint(ckpt)

    vocab = tokenizer.vocab_size if isinstance(tokenizer, WordTokenizer) else None
    model = build_model(cfg, stats.action_dim, stats.state_dim, vocab)
    model.load_trainable_state_dict(tensors, source=str(ckpt / "model.safetensors"))
    model.to(device)
    return Policy(model, cfg, stats, tokenizer, run_dir, ckpt, device=device, seed=seed)
