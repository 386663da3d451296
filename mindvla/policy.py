"""The policy API evaluation uses: a trained run directory behind ``reset`` and ``act``.

    policy = load_policy("runs/tiny_a6", device="cpu")
    policy.reset(batch_size=len(envs))
    actions = policy.act([env_obs_0, env_obs_1, ...])   # [B, action_dim], raw units

Each observation dict is a simulator observation (``mindvla/sims/base.py``): ``agentview_rgb`` and
``eye_in_hand_rgb`` ``[H, W, 3]`` uint8 upright at any size (resized exactly as the demos were),
``state`` float ``[S]`` raw (normalised here with the run's ``stats.json``) and ``language``. Every
environment keeps its own history window (padded before its episode start, as in training). Without
temporal ensembling the policy predicts a chunk and executes it, re-planning when it is used up (or when
the instruction changes, as in a CALVIN-style chain); with ``model.temporal_ensemble`` it predicts a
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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mindvla import config as C
from mindvla import runs
from mindvla.data.dataset import resize_images
from mindvla.data.normalize import Stats, load_stats
from mindvla.errors import UserError
from mindvla.runs import RunError

ENSEMBLE_K = 0.01  # temporal-ensembling weight decay (ACT's default)


class PolicyError(UserError, ValueError):
    """An observation the policy cannot use; one line naming the environment and the key."""


class Policy:
    """A trained model, its statistics and tokenizer, with one history window per environment."""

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
        self.batch_size = 0

    # --- episode bookkeeping
    def reset(self, batch_size: int) -> None:
        """Start ``batch_size`` new episodes: empty histories and action queues, slot i's sampler seeded
        with (``seed``, i) until ``reset_env`` gives it its episode's seed."""
        self.batch_size = batch_size
        self._gens = [torch.Generator().manual_seed(self.seed * 1_000_003 + i) for i in range(batch_size)]
        self._hist: list[deque] = [deque(maxlen=self.config.model.history) for _ in range(batch_size)]
        self._queue: list[list[np.ndarray]] = [[] for _ in range(batch_size)]
        self._chunks: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(batch_size)]
        self._lang: list[str | None] = [None] * batch_size
        self._t = [0] * batch_size

    def reset_env(self, i: int, seed: int | None = None) -> None:
        """Start a new episode in environment ``i`` only; ``seed`` reseeds its sampler."""
        if seed is not None:
            self._gens[i] = torch.Generator().manual_seed(int(seed))
        self._hist[i].clear()
        self._queue[i] = []
        self._chunks[i] = []
        self._lang[i] = None
        self._t[i] = 0

    def _text(self, language: str) -> tuple[torch.Tensor, torch.Tensor]:
        if language not in self._text_cache:
            ids, mask = self.tokenizer.encode([language], self.config.model.max_text_tokens)
            self._text_cache[language] = (ids[0], mask[0])
        return self._text_cache[language]

    def _observe(self, i: int, obs: dict[str, Any]) -> None:
        m = self.config.model
        cams = []
        for cam in m.cameras:
            if cam not in obs:
                raise PolicyError(f"observation of env {i} has no {cam!r} (model.cameras: {', '.join(m.cameras)})")
            img = np.asarray(obs[cam])
            if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                raise PolicyError(f"observation of env {i}: {cam} must be [H, W, 3] uint8, got "
                                  f"{list(img.shape)} {img.dtype}")
            cams.append(resize_images(img[None], m.image_size)[0])
        if "state" not in obs:
            raise PolicyError(f"observation of env {i} has no 'state'")
        state = np.asarray(obs["state"], np.float32).reshape(-1)
        if state.shape[0] != self.state_dim:
            raise PolicyError(f"observation of env {i}: state has {state.shape[0]} dims, the run was trained on "
                              f"{self.state_dim}")
        lang = str(obs.get("language", ""))
        if self._lang[i] is not None and lang != self._lang[i]:
            self._queue[i] = []  # a new instruction (CALVIN-style chain): re-plan now
            self._chunks[i] = []
        self._lang[i] = lang
        imgs = torch.from_numpy(np.stack(cams)).permute(0, 3, 1, 2).float().div_(255.0)  # [n_cams, 3, s, s]
        self._hist[i].append((imgs, torch.from_numpy(self.stats.state.normalize(state))))

    def _window(self, envs: list[int]) -> dict[str, torch.Tensor]:
        T = self.config.model.history
        images, states, valid, text, tmask = [], [], [], [], []
        for i in envs:
            h = list(self._hist[i])
            pad = T - len(h)
            h = [h[0]] * pad + h  # padding repeats the first frame, as in training
            images.append(torch.stack([x[0] for x in h]))
            states.append(torch.stack([x[1] for x in h]))
            valid.append(torch.arange(T) >= pad)
            ids, mask = self._text(self._lang[i])
            text.append(ids)
            tmask.append(mask)
        batch = {"images": torch.stack(images), "state": torch.stack(states), "valid": torch.stack(valid),
                 "text": torch.stack(text), "text_mask": torch.stack(tmask)}
        return {k: v.to(self.device) for k, v in batch.items()}

    # --- acting
    @torch.no_grad()
    def act(self, obs_batch: list[dict[str, Any]]) -> np.ndarray:
        """One action per environment, ``[B, action_dim]`` float32 in raw (unnormalised) units."""
        if self.batch_size == 0:
            self.reset(len(obs_batch))
        if len(obs_batch) != self.batch_size:
            raise PolicyError(f"act got {len(obs_batch)} observations, reset was for {self.batch_size}")
        for i, obs in enumerate(obs_batch):
            self._observe(i, obs)
        ensemble = self.config.model.temporal_ensemble
        plan = list(range(self.batch_size)) if ensemble else [i for i in range(self.batch_size) if not self._queue[i]]
        if plan:
            head = self.model.action_head
            noise = torch.stack([torch.randn(head.chunk, head.action_dim, generator=self._gens[i]) for i in plan])
            groups = [[j] for j in range(len(plan))] if self.row_invariant else [list(range(len(plan)))]
            chunk = np.concatenate([  # [b, chunk, A]
                self.model.sample_actions(self._window([plan[j] for j in g]), noise=noise[g]).float().cpu().numpy()
                for g in groups])
            for j, i in enumerate(plan):
                if ensemble:
                    self._chunks[i].append((self._t[i], chunk[j]))
                else:
                    self._queue[i] = list(chunk[j])
        out = np.empty((self.batch_size, self.action_dim), np.float32)
        for i in range(self.batch_size):
            if ensemble:
                t = self._t[i]
                live = [(s, c) for s, c in self._chunks[i] if s <= t < s + len(c)]
                self._chunks[i] = live
                w = np.exp(-ENSEMBLE_K * np.arange(len(live)))
                a = sum(wk * c[t - s] for wk, (s, c) in zip(w, live)) / w.sum()
            else:
                a = self._queue[i].pop(0)
            self._t[i] += 1
            # the head is trained on [-1, 1]; clip before unnormalising so no action leaves the demos' range
            out[i] = self.stats.action_for(self._lang[i]).unnormalize(np.clip(a, -1.0, 1.0))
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
    from mindvla.train import _load_tokenizer, build_model

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run directory")
    cfg_file = run_dir / "config.json"
    if not cfg_file.exists():
        raise RunError(f"{cfg_file}: missing (not a mindvla run directory)")
    cfg = C.load_config(cfg_file)
    stats = load_stats(run_dir / "stats.json")
    tokenizer = _load_tokenizer(cfg, run_dir)
    ckpt = resolve_checkpoint(run_dir, checkpoint)
    tensors, _, _ = runs.load_checkpoint(ckpt)
    from mindvla.model.text import WordTokenizer

    vocab = tokenizer.vocab_size if isinstance(tokenizer, WordTokenizer) else None
    model = build_model(cfg, stats.action_dim, stats.state_dim, vocab)
    model.load_trainable_state_dict(tensors, source=str(ckpt / "model.safetensors"))
    model.to(device)
    return Policy(model, cfg, stats, tokenizer, run_dir, ckpt, device=device, seed=seed)
